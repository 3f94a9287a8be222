"""ScanNet / ScanNet200 / COCO evaluation that reproduces the official scripts' numbers.

Attributes load lazily so that ``odinseg --help`` (which imports the ``eval`` CLI module
inside this package) does not import numpy.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "Benchmark": "benchmarks", "get_benchmark": "benchmarks", "scannet_benchmark": "benchmarks",
    "scannet200_benchmark": "benchmarks", "benchmark_from_tsv": "benchmarks",
    "InstanceEvaluator": "instance", "evaluate_instances": "instance", "OVERLAPS": "instance",
    "SemanticEvaluator": "semantic", "evaluate_semantic": "semantic",
    "evaluate_coco": "coco", "masks_to_coco_results": "coco", "write_coco_results": "coco",
    "write_instance_predictions": "scannet_format", "read_instance_predictions": "scannet_format",
    "write_semantic_predictions": "scannet_format", "read_int_file": "scannet_format",
    "write_int_file": "scannet_format", "vertex_predictions": "scannet_format",
    "write_results_json": "report",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"odinseg.evaluation.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'odinseg.evaluation' has no attribute {name!r}")

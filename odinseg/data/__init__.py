"""Scenes, label spaces, and readers/writers for posed RGB-D data.

Names resolve lazily (``odinseg.data.Scene`` imports torch on first access only), so that
``import odinseg.data.classes`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS: dict[str, str] = {
    "Scene": "odinseg.data.scene",
    "ClassList": "odinseg.data.classes",
    "scannet20": "odinseg.data.classes",
    "read_scannet_scene": "odinseg.data.scannet",
    "write_scannet_scene": "odinseg.data.scannet",
    "read_label_tsv": "odinseg.data.scannet",
    "write_label_tsv": "odinseg.data.scannet",
    "write_benchmark_gt": "odinseg.data.scannet",
    "iter_sens_frames": "odinseg.data.sens",
    "read_sens": "odinseg.data.sens",
    "write_sens": "odinseg.data.sens",
    "inpaint_depth": "odinseg.data.depth",
    "read_scene": "odinseg.data.formats",
    "iter_frames": "odinseg.data.formats",
    "detect_format": "odinseg.data.formats",
    "align_up": "odinseg.data.gravity",
    "scene_floor": "odinseg.data.gravity",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'odinseg.data' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

"""The built-in synthetic benchmark: procedural rooms rendered as posed RGB-D scans.

``generate_scene(index, seed, config)`` returns an ``odinseg.data.Scene`` (views with exact
per-pixel labels, a ScanNet-like target cloud with labels and superpoints);
``write_dataset`` writes many in the ScanNet export layout (``odinseg synth``).

Names resolve lazily, so that importing the ``odinseg synth`` command module stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS: dict[str, str] = {
    "GeneratedScene": "generator",
    "SynthConfig": "generator",
    "generate": "generator",
    "generate_scene": "generator",
    "scannet_intrinsics": "generator",
    "scene_name": "generator",
    "split_segments": "generator",
    "Layout": "layout",
    "LayoutConfig": "layout",
    "generate_layout": "layout",
    "SensorConfig": "sensor",
    "TrajectoryConfig": "trajectory",
    "write_dataset": "dataset",
    "scene_statistics": "stats",
    "class_guessing_accuracy": "stats",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"odinseg.data.synthetic.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'odinseg.data.synthetic' has no attribute {name!r}")

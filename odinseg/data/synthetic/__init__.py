"""The built-in synthetic benchmark: procedural rooms rendered as posed RGB-D scans.

``generate_scene(index, seed, config)`` returns an ``odinseg.data.Scene`` (views with exact
per-pixel labels, a ScanNet-like target cloud with labels and superpoints);
``write_dataset`` writes many in the ScanNet export layout (``odinseg synth``).
"""

from __future__ import annotations

from odinseg.data.synthetic.generate import (
    GeneratedScene,
    SynthConfig,
    generate,
    generate_scene,
    scannet_intrinsics,
    scene_name,
    split_segments,
)
from odinseg.data.synthetic.layout import Layout, LayoutConfig, generate_layout
from odinseg.data.synthetic.sensor import SensorConfig
from odinseg.data.synthetic.trajectory import TrajectoryConfig

__all__ = [
    "GeneratedScene",
    "Layout",
    "LayoutConfig",
    "SensorConfig",
    "SynthConfig",
    "TrajectoryConfig",
    "generate",
    "generate_layout",
    "generate_scene",
    "scannet_intrinsics",
    "scene_name",
    "split_segments",
]

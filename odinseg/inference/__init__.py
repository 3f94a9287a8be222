"""Segment your own data: the Python API (``Segmenter``), streaming, outputs people can look
at and the viewer. Checkpoint folders are read and written by :mod:`odinseg.checkpoint`; the
commands live in :mod:`odinseg.cli`.

Names resolve lazily so that importing this package (e.g. for the CLI's ``--help``) stays
light: ``from odinseg.inference import Segmenter`` imports torch then.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "load_model": "odinseg.inference.api", "Segmenter": "odinseg.inference.api",
    "SegmenterConfig": "odinseg.inference.api", "export_checkpoint": "odinseg.inference.api",
    "save_model": "odinseg.checkpoint",
    "SceneInstances": "odinseg.inference.results", "ImageInstances": "odinseg.inference.results",
    "StreamingSegmenter": "odinseg.inference.streaming", "StreamingConfig": "odinseg.inference.streaming",
    "stream_scene": "odinseg.inference.streaming",
    "stream_frames": "odinseg.inference.streaming",
    "OutputConfig": "odinseg.inference.outputs", "write_scene_outputs": "odinseg.inference.outputs",
    "write_image_outputs": "odinseg.inference.outputs", "write_viewer": "odinseg.inference.viewer",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'odinseg.inference' has no attribute {name!r}")

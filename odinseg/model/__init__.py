"""odinseg.model: ODIN (backbones, 3D cross-view fusion, pixel decoder, mask decoder).

Names are re-exported lazily, so importing one submodule (e.g. ``odinseg.model.batch``)
does not build the whole model code.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "ODIN": "odinseg.model.odin",
    "ODINConfig": "odinseg.model.odin",
    "ODINOutput": "odinseg.model.odin",
    "ODINFeatures": "odinseg.model.odin",
    "ImageBatch": "odinseg.model.batch",
    "SceneBatch": "odinseg.model.batch",
    "instances_from_logits": "odinseg.model.postprocess",
    "semantic_from_logits": "odinseg.model.postprocess",
    "odin_tiny": "odinseg.model.presets",
    "odin_r50": "odinseg.model.presets",
    "odin_swin_b": "odinseg.model.presets",
    "ClassHead": "odinseg.model.mask_decoder",
    "LinearClassHead": "odinseg.model.mask_decoder",
    "TextTokens": "odinseg.model.mask_decoder",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'odinseg.model' has no attribute {name!r}")

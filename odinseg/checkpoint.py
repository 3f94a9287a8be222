"""The checkpoint folder writer (docs/design.md#checkpoints), shared by training tools, weight
conversion and export: ``model.safetensors`` + ``config.yaml`` + ``classes.json``.

It sits at the package root, below both ``odinseg.model`` and ``odinseg.inference``, so
neither imports the other to write one; reading and building the model from a folder is
``odinseg.inference.api.build_model`` / ``load_model``.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from odinseg.data.classes import ClassList


def save_model(model: torch.nn.Module, config, classes: ClassList, folder: str | Path, *,
               half: bool = False) -> Path:
    """Write a checkpoint folder: model.safetensors (fp16 with ``half``), config.yaml (the
    model's ODINConfig), classes.json."""
    from safetensors.torch import save_file

    from odinseg.config import save_config

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: (v.half() if half and v.is_floating_point() else v).detach().cpu().contiguous()
             for k, v in model.state_dict().items()}
    save_file(state, str(folder / "model.safetensors"))
    save_config(config, folder / "config.yaml")
    (folder / "classes.json").write_text(json.dumps(classes.to_json(), indent=1) + "\n", encoding="utf-8")
    return folder


__all__ = ["save_model"]

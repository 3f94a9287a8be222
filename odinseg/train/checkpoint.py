"""Training checkpoints: written atomically, verified on load, resumable bit-exactly.

Layout (docs/design.md#checkpoints): ``RUN/checkpoints/step_<N>/`` holds

- ``model.safetensors``, ``config.yaml`` (the model config), ``classes.json``: the inference
  checkpoint that ``odinseg.load_model`` reads;
- ``state.pt``: optimiser state and the torch RNG states, tensors and plain containers only
  (loads with ``torch.load(weights_only=True)``);
- ``state.json``: step, sampler positions, scheduler, AMP scaler, python / numpy RNG states,
  the resolved training config;
- ``manifest.json`` (written last): format tag, step, size and SHA-256 of every file.

A checkpoint is written into a hidden temporary folder and renamed into place, so a crash
(even ``kill -9``) mid-write leaves either the previous checkpoints or a partial temporary
folder that resume ignores and the next run removes.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from odinseg.errors import InputError

FORMAT = "odinseg-train-checkpoint/1"
_STEP_DIR = re.compile(r"^step_(\d+)$")
_TMP_PREFIX = ".tmp-step_"
MANIFEST = "manifest.json"


@dataclass
class Checkpoint:
    """A loaded training checkpoint (everything needed to resume)."""

    path: Path
    step: int
    model_state: dict[str, torch.Tensor]
    model_config: dict
    classes: dict
    tensors: dict[str, Any]  # optimizer state, torch RNG states
    state: dict[str, Any]  # JSON: sampler, scheduler, scaler, python/numpy RNG, config


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _fsync_file(path: Path) -> None:
    with open(path, "rb+") as handle:
        handle.flush()
        os.fsync(handle.fileno())


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # platforms without directory handles
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=1, sort_keys=True, allow_nan=True), encoding="utf-8")


def _write_files(folder: Path, *, model_state: dict[str, torch.Tensor], model_config: dict,
                 classes: dict, tensors: dict[str, Any], state: dict[str, Any]) -> None:
    """Write every checkpoint file except the manifest into ``folder``."""
    import yaml
    from safetensors.torch import save_file

    weights = {name: tensor.detach().to("cpu").contiguous() for name, tensor in model_state.items()}
    save_file(weights, str(folder / "model.safetensors"), metadata={"format": "pt"})
    (folder / "config.yaml").write_text(yaml.safe_dump(model_config, sort_keys=False), encoding="utf-8")
    _write_json(folder / "classes.json", classes)
    torch.save(tensors, folder / "state.pt")
    _write_json(folder / "state.json", state)


def save_checkpoint(run_dir: str | Path, step: int, *, model_state: dict[str, torch.Tensor],
                    model_config: dict, classes: dict, tensors: dict[str, Any],
                    state: dict[str, Any], keep_last: int = 3) -> Path:
    """Write ``RUN/checkpoints/step_<step>/`` atomically; keep the newest ``keep_last`` (0 = all)."""
    root = checkpoint_dir(run_dir)
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step_{step}"
    tmp = root / f"{_TMP_PREFIX}{step}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    _write_files(tmp, model_state=model_state, model_config=model_config, classes=classes,
                 tensors=tensors, state=state)
    files = {}
    for path in sorted(tmp.iterdir()):
        _fsync_file(path)
        files[path.name] = {"bytes": path.stat().st_size, "sha256": _sha256(path)}
    _write_json(tmp / MANIFEST, {"format": FORMAT, "step": step, "files": files})
    _fsync_file(tmp / MANIFEST)
    _fsync_dir(tmp)
    if final.exists():  # the same step written again (e.g. after a resume): replace it
        old = root / f"{_TMP_PREFIX}{step}-old-{os.getpid()}"
        final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old)
    else:
        tmp.rename(final)
    _fsync_dir(root)
    if keep_last > 0:
        for _, path in list_checkpoints(run_dir)[:-keep_last]:
            shutil.rmtree(path, ignore_errors=True)
    return final


def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """Complete checkpoints (renamed into place, with a manifest), oldest first."""
    root = checkpoint_dir(run_dir)
    if not root.is_dir():
        return []
    found = []
    for path in root.iterdir():
        match = _STEP_DIR.match(path.name)
        if match and path.is_dir() and (path / MANIFEST).is_file():
            found.append((int(match.group(1)), path))
    return sorted(found)


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The newest complete checkpoint of a run, or None; partial writes are ignored."""
    found = list_checkpoints(run_dir)
    return found[-1][1] if found else None


def remove_partial(run_dir: str | Path) -> list[Path]:
    """Delete temporary folders left by interrupted checkpoint writes; returns them."""
    root = checkpoint_dir(run_dir)
    removed = []
    if root.is_dir():
        for path in root.iterdir():
            if path.name.startswith(_TMP_PREFIX):
                shutil.rmtree(path, ignore_errors=True)
                removed.append(path)
    return removed


def verify_checkpoint(path: str | Path) -> dict:
    """Check a checkpoint folder against its manifest; returns the manifest.

    Raises InputError naming the folder for a foreign folder (no odinseg manifest) or a
    missing, truncated or altered file.
    """
    path = Path(path)
    manifest_path = path / MANIFEST
    if not path.is_dir():
        raise InputError(f"checkpoint {path}: not a folder")
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"checkpoint {path}: not an odinseg training checkpoint (no {MANIFEST})") from None
    except (OSError, ValueError):
        raise InputError(f"checkpoint {path}: {MANIFEST} is unreadable or truncated") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else None
        raise InputError(f"checkpoint {path}: not an odinseg training checkpoint "
                         f"(format {found!r}, expected {FORMAT!r})")
    for name, info in manifest.get("files", {}).items():
        file = path / name
        if not file.is_file():
            raise InputError(f"checkpoint {path}: {name} is missing")
        size = file.stat().st_size
        if size != info.get("bytes"):
            raise InputError(f"checkpoint {path}: {name} is truncated or altered "
                             f"({size} bytes, expected {info.get('bytes')})")
        if _sha256(file) != info.get("sha256"):
            raise InputError(f"checkpoint {path}: {name} is corrupt (SHA-256 differs from the manifest)")
    return manifest


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Verify and load a training checkpoint folder (nothing is unpickled)."""
    import yaml
    from safetensors.torch import load_file

    path = Path(path)
    manifest = verify_checkpoint(path)
    required = ("model.safetensors", "config.yaml", "classes.json", "state.pt", "state.json")
    missing = [name for name in required if name not in manifest.get("files", {})]
    if missing:
        raise InputError(f"checkpoint {path}: manifest lacks {missing}")
    model_state = load_file(str(path / "model.safetensors"), device=str(map_location))
    model_config = yaml.safe_load((path / "config.yaml").read_text(encoding="utf-8"))
    classes = json.loads((path / "classes.json").read_text(encoding="utf-8"))
    tensors = torch.load(path / "state.pt", map_location=map_location, weights_only=True)
    state = json.loads((path / "state.json").read_text(encoding="utf-8"))
    return Checkpoint(path=path, step=int(manifest["step"]), model_state=model_state,
                      model_config=model_config, classes=classes, tensors=tensors, state=state)


def check_model_state(path: Path, model_state: dict[str, torch.Tensor], model: torch.nn.Module) -> None:
    """A checkpoint's weights must fit ``model`` exactly (names and shapes)."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(model_state))
    unexpected = sorted(set(model_state) - set(expected))
    if missing or unexpected:
        raise InputError(f"checkpoint {path}: weights do not fit this model "
                         f"(missing {missing[:3]}{'...' if len(missing) > 3 else ''}, "
                         f"unexpected {unexpected[:3]}{'...' if len(unexpected) > 3 else ''})")
    for name, tensor in expected.items():
        if tuple(model_state[name].shape) != tuple(tensor.shape):
            raise InputError(f"checkpoint {path}: weight {name} has shape {list(model_state[name].shape)}, "
                             f"the model expects {list(tensor.shape)}")

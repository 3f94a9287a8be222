"""Scene folders of a dataset split: a listing file (``ROOT/<split>.txt`` or
``ROOT/splits/<split>.txt``), a sub-folder ``ROOT/<split>/``, or every scene folder of ROOT."""

from __future__ import annotations

from pathlib import Path

from odinseg.errors import InputError


def _is_scene_folder(path: Path) -> bool:
    return path.is_dir() and (path / "color").is_dir() and (path / "pose").is_dir()


def list_scenes(root: str | Path, split: str) -> list[Path]:
    """Scene folders of ``split`` under ``root`` (see the module docstring); every scene of
    ``root`` for an empty ``split``."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"data root {root}: not a folder")
    listings = [root / f"{split}.txt", root / "splits" / f"{split}.txt"] if split else []
    listing = next((path for path in listings if path.is_file()), None)
    if listing is not None:
        names = [line.strip() for line in listing.read_text().splitlines() if line.strip()]
        folders = [root / name for name in names]
        missing = [f for f in folders if not _is_scene_folder(f)]
        if missing:
            raise InputError(f"{listing}: scene {missing[0].name!r} is not a scene folder under {root}")
        return folders
    base = root / split if split and (root / split).is_dir() else root
    folders = sorted(p for p in base.iterdir() if _is_scene_folder(p))
    if not folders:
        raise InputError(f"data root {base}: no scene folders (expected <scene>/color, <scene>/pose, ...)")
    return folders


def has_split(root: str | Path, split: str) -> bool:
    """Whether ``root`` defines ``split`` (a listing file or a sub-folder)."""
    root = Path(root)
    return bool(split) and any(path.exists() for path in (
        root / f"{split}.txt", root / "splits" / f"{split}.txt", root / split))

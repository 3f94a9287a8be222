"""One entry point for every capture format: :func:`read_scene`.

Each format is one module here, registered with :func:`register` together with its
detection rule (what the path holds); :func:`detect_format` tries them in registration
order and :func:`iter_frames` dispatches. Every reader returns a :class:`FrameStream`: the
capture's frames, read one at a time, in OpenCV camera-to-world axes and metres, whatever the
format's own conventions (:mod:`odinseg.geometry.cameras`); :func:`read_scene` stacks them
into a :class:`odinseg.data.Scene`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from odinseg.data.formats.common import Frame, FrameStream, ReadOptions
from odinseg.errors import InputError

if TYPE_CHECKING:
    from odinseg.data.scene import Scene

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


@dataclass(frozen=True)
class Format:
    """A registered capture format: ``detect(path) -> bool`` on an existing path, and
    ``read(path, options, **extra) -> FrameStream`` (its frames, read lazily);
    ``extra_options`` names the keyword options beyond :class:`ReadOptions` it takes."""

    name: str
    detect: Callable[[Path], bool]
    read: Callable
    description: str
    extra_options: tuple[str, ...] = ()


FORMATS: dict[str, Format] = {}
# Modules whose import registers their format, in detection order (most specific first).
_MODULES = ("scannet", "sens", "plain", "nerfstudio", "tum", "replica", "arkitscenes", "scannetpp", "record3d",
            "rosbag", "redwood")
_loaded = False


def register(name: str, *, detect: Callable[[Path], bool], description: str,
             extra_options: tuple[str, ...] = ()) -> Callable:
    """Decorator registering ``read(path, options, **extra) -> FrameStream`` as format ``name``."""
    def wrap(read: Callable) -> Callable:
        FORMATS[name] = Format(name, detect, read, description, extra_options)
        return read
    return wrap


def _load() -> None:
    global _loaded
    if not _loaded:
        for module in _MODULES:
            importlib.import_module(f"odinseg.data.formats.{module}")
        _loaded = True


def formats() -> dict[str, Format]:
    """The registered formats by name, in detection order."""
    _load()
    return dict(FORMATS)


def detect_format(path: str | Path) -> str:
    """The format name of ``path`` ("image" for an image file); InputError when none fits."""
    _load()
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: not found")
    for name, entry in FORMATS.items():
        if entry.detect(path):
            return name
    if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
        return "image"
    kinds = "; ".join(entry.description for entry in FORMATS.values())
    raise InputError(f"{path}: not a recognised capture ({kinds}; or an image file)")


def iter_frames(path: str | Path, *, format: str | None = None, intrinsics=None,
                depth_scale: float | None = None, frame_stride: int = 1, max_frames: int | None = None,
                load_mesh: bool = True, **extra) -> FrameStream:
    """Read a capture at ``path`` lazily: a :class:`FrameStream` whose ``intrinsics`` [3,3]
    and ``hw`` are the first frame's and whose iteration yields one :class:`Frame` at a time
    (OpenCV camera-to-world, metres), so a long capture is never held whole (``--stream``).
    Options as :func:`read_scene`; bad options, a bad capture and a bad first frame raise now.
    """
    options = ReadOptions(intrinsics=intrinsics, depth_scale=depth_scale, frame_stride=frame_stride,
                          max_frames=max_frames, load_mesh=load_mesh)
    path = Path(path)
    name = detect_format(path) if format is None else format
    if name == "image":
        raise InputError(f"{path}: an image has no depth, poses or intrinsics for 3D mode; give a scene "
                         "folder or capture file, or segment the image in 2D (--mode 2d)")
    _load()
    if name not in FORMATS:
        raise InputError(f"format: expected one of {sorted(FORMATS)}, got {name!r}")
    entry = FORMATS[name]
    if not path.exists():
        raise InputError(f"{path}: not found")
    unknown = sorted(set(extra) - set(entry.extra_options))
    if unknown:
        raise InputError(f"{unknown[0]}: not an option of the {name} reader "
                         f"(it takes {', '.join(entry.extra_options) or 'no extra options'})")
    return entry.read(path, options, **extra)


def read_scene(path: str | Path, **options) -> Scene:
    """Read a capture at ``path`` into a Scene (OpenCV camera-to-world, metres): the frames of
    :func:`iter_frames` stacked, with a ScanNet folder's mesh as target points.

    format: a name from :func:`formats` (default: detected). intrinsics (fx, fy, cx, cy),
    depth_scale, frame_stride, max_frames, load_mesh: :class:`ReadOptions`. Format-specific
    keywords (e.g. a bag's topics) go in ``options`` too; one the format does not take raises
    InputError.
    """
    from odinseg.data.formats.common import stack_frames

    return stack_frames(iter_frames(path, **options))


def read_color_frames(path: str | Path, *, frame_stride: int = 1, max_frames: int | None = None,
                      **options) -> list[tuple[str, object]]:
    """2D mode: ``(frame name, [H,W,3] uint8 RGB)`` for the colour frames of a capture, needing
    only colour where the layout allows it: a folder with ``color/`` (a plain folder, with or
    without intrinsics.txt, depth/ and pose/) reads ``color/<name>.jpg|png`` alone; a TUM folder
    reads ``rgb.txt`` alone (no depth.txt or groundtruth.txt needed). Names are the files' stems
    (zeros kept). Any other capture is read whole with :func:`read_scene` (``options``)."""
    from odinseg.data.formats.common import COLOR_SUFFIXES, natural_key, read_color

    path = Path(path)
    if int(frame_stride) != frame_stride or frame_stride < 1 or (max_frames is not None and max_frames < 1):
        raise InputError("--stride / --frames: expected integers >= 1")
    files: list[Path] | None = None
    if path.is_dir() and (path / "rgb.txt").is_file():  # TUM: colour list only
        from odinseg.data.formats.tum import read_list

        rows = read_list(path / "rgb.txt", 2)
        if not rows:
            raise InputError(f"{path / 'rgb.txt'}: lists no frames")
        files = [path / row[1] for row in sorted(rows, key=lambda row: float(row[0]))]
    elif path.is_dir() and (path / "color").is_dir() and not (path / "color").is_symlink() \
            and detect_format_or_none(path) in (None, "plain", "redwood"):
        files = sorted((p for p in (path / "color").iterdir() if p.suffix.lower() in COLOR_SUFFIXES),
                       key=lambda p: natural_key(p.stem))
        if not files:
            raise InputError(f"{path / 'color'}: no colour frames (expected color/<name>.jpg or .png)")
    if files is not None:
        files = files[::frame_stride][:max_frames]
        for file in files:
            if not file.is_file():
                raise InputError(f"{file}: colour frame not found")
        return [(file.stem, read_color(file)) for file in files]
    scene = read_scene(path, load_mesh=False, frame_stride=frame_stride, max_frames=max_frames, **options)
    names = scene.frame_names or [str(i) for i in (scene.frame_ids or range(scene.num_views))]
    return [(name, scene.rgb[v].permute(1, 2, 0).numpy()) for v, name in enumerate(names)]


def detect_format_or_none(path: Path) -> str | None:
    try:
        return detect_format(path)
    except InputError:
        return None


def read_image(path: str | Path):
    """An image file -> [H,W,3] uint8 RGB (2D mode), upright as its EXIF orientation says."""
    from odinseg.data.formats.common import read_color

    return read_color(Path(path), upright=True)


__all__ = ["FORMATS", "Format", "Frame", "FrameStream", "ReadOptions", "detect_format", "formats", "iter_frames",
           "read_color_frames", "read_image", "read_scene", "register"]

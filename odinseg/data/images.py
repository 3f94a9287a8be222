"""Colour and depth image files, decoded the same way by every reader.

Colour (:func:`read_color_image`) -> [H,W,3] uint8 RGB from any PIL-readable file:

- grey, palette, CMYK and YCbCr images are converted to RGB; an alpha channel is dropped;
- 16-bit images keep their high byte (PIL already does so for 16-bit RGB; 16-bit grey would
  otherwise clip to white);
- EXIF orientation (phones write it): ``upright=False`` (3D readers) keeps the stored pixel
  grid, the one the depth frames and intrinsics of a capture are registered with, and says so
  once in a warning; ``upright=True`` (a single image in 2D mode) rotates as a viewer would;
- a missing, corrupt or truncated file, or a float image, is an InputError naming the file.

Depth (:func:`read_depth_image`) -> [H,W] float32 metres, 0 = no reading: a 16-bit PNG, TIFF
or PGM (or a 32-bit integer image), a 16-bit PPM / PNM whose three channels are equal or an integer ``.npy`` holds ``depth_scale`` units per metre
(default 1000, millimetres); a float TIFF or float ``.npy`` holds metres unless
``depth_scale`` is given (then it holds that many units per metre, e.g. 1000 for float
millimetres). OpenEXR is refused with the conversions that work (the OpenCV wheels are built
without it).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

from odinseg.errors import InputError

PNG16_MODES = ("I;16", "I;16B", "I;16L", "I;16N")
EXIF_ORIENTATION_TAG = 0x0112
# Integer depth files default to millimetres (ScanNet, TUM x5, most SDK exports).
DEFAULT_INTEGER_DEPTH_SCALE = 1000.0


def open_image(path: Path) -> Image.Image:
    """A fully decoded PIL image; InputError for a missing, unreadable or truncated file."""
    if not path.is_file():
        raise InputError(f"{path}: image not found")
    try:
        image = Image.open(path)
        image.load()
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as error:
        raise InputError(f"{path}: unreadable or truncated image ({error})") from None
    return image


def exif_orientation(image: Image.Image) -> int:
    """The EXIF orientation tag (1 = as stored, 2-8 = flipped / rotated), 1 when absent."""
    try:
        value = int(image.getexif().get(EXIF_ORIENTATION_TAG, 1))
    except (ValueError, TypeError, OSError):  # a damaged EXIF block: the pixels are still fine
        return 1
    return value if 1 <= value <= 8 else 1


def read_color_image(path: Path, *, upright: bool = False) -> np.ndarray:
    """Colour image file -> [H,W,3] uint8 RGB (module docstring)."""
    path = Path(path)
    image = open_image(path)
    orientation = exif_orientation(image)
    if orientation != 1:
        if upright:
            image = ImageOps.exif_transpose(image)
        else:
            warnings.warn("colour images carry an EXIF orientation: kept as stored, the orientation "
                          "their depth and intrinsics are registered with", stacklevel=2)
    if image.mode in PNG16_MODES or image.mode == "I":
        grey = np.asarray(image).astype(np.int64)
        if grey.max(initial=0) > 65535 or grey.min(initial=0) < 0:
            raise InputError(f"{path}: colour values outside 0-65535 in a {image.mode} image")
        return np.repeat((grey >> 8).astype(np.uint8)[..., None], 3, axis=2)
    if image.mode == "F":
        raise InputError(f"{path}: a float image is not a colour frame (expected 8- or 16-bit RGB/grey)")
    return np.ascontiguousarray(np.asarray(image.convert("RGB"), dtype=np.uint8))


def read_png16(path: Path, what: str = "depth") -> np.ndarray:
    """16-bit single-channel PNG -> [H,W] uint16."""
    image = open_image(path)
    if image.mode not in PNG16_MODES:
        raise InputError(f"{path}: {what} png must be 16-bit single-channel (uint16), got PIL mode {image.mode}")
    return np.asarray(image).astype(np.uint16)


def _netpbm_grey(path: Path) -> np.ndarray:
    """A 16-bit PPM / PNM depth file -> [H,W] uint16 (PIL keeps only 8 bits of a 16-bit PPM).
    A PPM holds three channels: accepted as depth only when they are equal (grey)."""
    import cv2

    if not path.is_file():
        raise InputError(f"{path}: depth file not found")
    array = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if array is None:
        raise InputError(f"{path}: unreadable PPM / PNM depth")
    if array.dtype != np.uint16:
        raise InputError(f"{path}: depth must be a 16-bit image, got {array.dtype} (an 8-bit picture of "
                         "depth holds no metres)")
    if array.ndim == 3:
        if not (np.array_equal(array[..., 0], array[..., 1]) and np.array_equal(array[..., 0], array[..., 2])):
            raise InputError(f"{path}: a colour PPM is not depth (expected three equal 16-bit channels, "
                             "or a single-channel 16-bit PGM / PNG / TIFF)")
        array = array[..., 0]
    return np.ascontiguousarray(array)


def _depth_array(path: Path) -> np.ndarray:
    """The raw [H,W] array of a depth file, integer or float."""
    suffix = path.suffix.lower()
    if suffix == ".exr":
        raise InputError(f"{path}: OpenEXR depth is not supported; save it as a 16-bit PNG "
                         "(millimetres) or a float32 .npy / TIFF (metres)")
    if suffix == ".npy":
        if not path.is_file():
            raise InputError(f"{path}: depth file not found")
        try:
            array = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as error:
            raise InputError(f"{path}: unreadable .npy depth ({error})") from None
    elif suffix in (".ppm", ".pnm"):
        array = _netpbm_grey(path)
    else:
        image = open_image(path)
        if image.mode not in (*PNG16_MODES, "I", "F"):
            raise InputError(f"{path}: depth must be a single-channel 16-bit or float image, got PIL "
                             f"mode {image.mode} (an 8-bit or colour picture of depth holds no metres)")
        array = np.asarray(image)
    if array.ndim != 2:
        raise InputError(f"{path}: expected a 2D depth array [H,W], got shape {list(array.shape)}")
    if not (np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)):
        raise InputError(f"{path}: expected integer or float depth, got dtype {array.dtype}")
    return array


def read_depth_image(path: Path, depth_scale: float | None = None) -> np.ndarray:
    """Depth file -> [H,W] float32 metres (module docstring: which files, which units)."""
    path = Path(path)
    if depth_scale is not None and not depth_scale > 0:
        raise InputError(f"--depth-scale: expected depth units per metre > 0, got {depth_scale}")
    array = _depth_array(path)
    if np.issubdtype(array.dtype, np.integer):
        scale = DEFAULT_INTEGER_DEPTH_SCALE if depth_scale is None else depth_scale
        return (array / np.float64(scale)).astype(np.float32)
    metres = array.astype(np.float64) / (1.0 if depth_scale is None else depth_scale)
    return metres.astype(np.float32)

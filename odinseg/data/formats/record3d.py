"""Record3D ``.r3d`` exports (iPhone/iPad LiDAR), read straight from the zip.

Follows the layout Record3D's exporter writes and nerfstudio's
``process_data/record3d_utils.py`` reads::

    metadata            JSON: "w", "h" (colour size), "dw", "dh" (depth size), "K" (3x3 of the
                        colour camera, 9 numbers column-major), "poses" ([qx, qy, qz, qw, tx,
                        ty, tz] per frame: camera-to-world in ARKit's OpenGL camera axes, the
                        quaternion scalar-last), "fps"
    rgbd/<i>.jpg        colour frame i
    rgbd/<i>.depth      LZFSE-compressed float32 [dh, dw] depth in metres (NaN = none)
    rgbd/<i>.conf       optional LZFSE-compressed uint8 [dh, dw] confidence 0/1/2

The LiDAR map shows the colour camera's view at a lower resolution, so K is rescaled to it
(colour is downsampled to the depth size, as for every format). Depth whose confidence is
below ``min_confidence`` (default 2, only "high", as USA-Net's Record3D loader keeps) is
dropped. Needs the ``lzfse`` package (``pip install odinseg[record3d]``).

K is rescaled with pixel centres at integer coordinates (:func:`odinseg.data.scene.resize_intrinsics`):
f' = f s and c' = (c + 0.5) s - 0.5 for a scale s = depth size / colour size per axis, exact for
the pixel grid (``cv2.resize`` maps pixel centres this way). The toolkit itself multiplies
(c' = c s); the two differ by 0.5 (1 - s) px, e.g. 0.43 px at s = 256/1920 (ScanNet++); Record3D's own viewers multiply too.
"""

from __future__ import annotations

import json
import re
import zipfile
from pathlib import Path

import numpy as np

from odinseg.data.formats import register
from odinseg.data.formats.common import (
    FrameStream,
    ReadOptions,
    check_rigid,
    depth_intrinsics,
    frame_stream,
    set_images,
    views_to_load,
)
from odinseg.errors import InputError
from odinseg.geometry.cameras import opengl_to_opencv, pose_from_translation_quaternion

DEFAULT_MIN_CONFIDENCE = 2


def detect(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() == ".r3d"


def _decompress(data: bytes, source: str) -> bytes:
    try:
        import lzfse
    except ImportError:
        raise InputError(f"{source}: Record3D depth is LZFSE-compressed; pip install lzfse "
                         "(or odinseg[record3d])") from None
    try:
        return lzfse.decompress(data)
    except Exception as error:  # the binding raises its own error types on corrupt data
        raise InputError(f"{source}: corrupt LZFSE data ({error})") from None


def _color(archive: zipfile.ZipFile, name: str, source: str) -> np.ndarray:
    """A JPEG member -> [H,W,3] uint8, through the one colour decoder."""
    import tempfile

    from odinseg.data.formats.common import read_color

    with tempfile.TemporaryDirectory() as tmp:
        file = Path(tmp) / Path(name).name
        file.write_bytes(archive.read(name))
        try:
            return read_color(file)
        except InputError as error:
            raise InputError(f"{source}: {str(error).split(': ', 1)[-1]}") from None


@register("record3d", detect=detect, description="Record3D .r3d file", extra_options=("min_confidence",))
def read(path: Path, options: ReadOptions, *, min_confidence: int = DEFAULT_MIN_CONFIDENCE) -> FrameStream:
    if min_confidence not in (0, 1, 2):
        raise InputError(f"min_confidence: expected 0, 1 or 2, got {min_confidence!r}")
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as error:
        raise InputError(f"{path}: not a Record3D .r3d zip ({error})") from None
    with archive:
        names = set(archive.namelist())
        if "metadata" not in names:
            raise InputError(f"{path}: no 'metadata' member (not a Record3D export)")
        try:
            meta = json.loads(archive.read("metadata"))
            h, w, dh, dw = (int(meta[key]) for key in ("h", "w", "dh", "dw"))
            K = np.asarray(meta["K"], dtype=np.float64).reshape(3, 3).T
            raw_poses = np.asarray(meta["poses"], dtype=np.float64).reshape(-1, 7)
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
            raise InputError(f"{path}: metadata needs w, h, dw, dh, K (9 numbers) and poses "
                             f"([qx qy qz qw tx ty tz] per frame) ({type(error).__name__}: {error})") from None
        if options.intrinsics is not None:
            K = options.intrinsics_matrix()
        frames = sorted(int(m.group(1)) for name in names if (m := re.fullmatch(r"rgbd/(\d+)\.depth", name)))
        if not frames:
            raise InputError(f"{path}: no rgbd/<i>.depth frames")
        if frames[-1] >= len(raw_poses):
            raise InputError(f"{path}: metadata has {len(raw_poses)} poses but frames go up to {frames[-1]}")
        c2w = opengl_to_opencv(pose_from_translation_quaternion(raw_poses[:, 4:], raw_poses[:, :4],
                                                                source=f"{path} metadata poses"))
        views = [{"pose": check_rigid(c2w[i], f"{path} metadata poses[{i}]"), "frame_id": i,
                  "name": f"{path} rgbd/{i}.jpg"} for i in frames][:: options.frame_stride]
        K_depth = depth_intrinsics(K, (h, w), (dh, dw), depth_source=f"{path} rgbd/*.depth",
                                   option="the metadata's K is the colour camera's only")

    def loaded():
        with zipfile.ZipFile(path) as archive:  # the stream's own handle, closed when it ends
            for view in views_to_load(views, options):
                i = view["frame_id"]
                source = f"{path} rgbd/{i}.depth"
                raw = _decompress(archive.read(f"rgbd/{i}.depth"), source)
                if len(raw) != dh * dw * 4:
                    raise InputError(f"{source}: {len(raw)} bytes, expected {dh}x{dw} float32 ({dh * dw * 4})")
                depth = np.frombuffer(raw, dtype=np.float32).reshape(dh, dw).copy()
                depth[~np.isfinite(depth)] = 0.0
                if f"rgbd/{i}.conf" in names and min_confidence > 0:
                    confidence = np.frombuffer(_decompress(archive.read(f"rgbd/{i}.conf"), source), dtype=np.uint8)
                    if confidence.size == dh * dw:
                        depth[confidence.reshape(dh, dw) < min_confidence] = 0.0
                if f"rgbd/{i}.jpg" not in names:
                    raise InputError(f"{path}: rgbd/{i}.depth has no rgbd/{i}.jpg")
                color = _color(archive, f"rgbd/{i}.jpg", f"{path} rgbd/{i}.jpg")
                if tuple(color.shape[:2]) != (h, w):
                    raise InputError(f"{path} rgbd/{i}.jpg: {color.shape[1]}x{color.shape[0]}, metadata says {w}x{h}")
                set_images(view, color=color, depth=depth, K=K_depth)
                yield view

    return frame_stream(views, loaded(), source=path, scene_id=path.stem)

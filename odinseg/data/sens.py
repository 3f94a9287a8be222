"""ScanNet's raw ``.sens`` files (SensorData version 4), read frame by frame.

Layout (little-endian; ScanNet's ``SensReader/src/sensorData.h``)::

    header: uint32 version (4) | uint64 n + n bytes sensor name
            float32[16] intrinsic_color, extrinsic_color, intrinsic_depth, extrinsic_depth
                        (4x4, row-major)
            int32 colour compression (-1 unknown, 0 raw, 1 png, 2 jpeg)
            int32 depth compression (-1 unknown, 0 raw_ushort, 1 zlib_ushort, 2 occi_ushort)
            uint32 colour width, colour height, depth width, depth height
            float32 depth_shift (depth units per metre, 1000) | uint64 number of frames
    frame:  float32[16] camera_to_world | uint64 colour timestamp, depth timestamp,
            colour byte count, depth byte count | colour bytes | depth bytes
    then:   uint64 number of IMU frames + IMU records (not read)

:func:`iter_sens_frames` holds one frame in memory at a time and seeks over frames that a
stride skips. :func:`read_sens` builds a Scene as the ScanNet-layout reader does: colour
resized to the depth size, K = the depth intrinsics, non-finite poses skipped with a warning.
A ScanNet scan has thousands of frames; ``frame_stride=20`` matches ScanNet's usual export.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from odinseg.data.scannet import assemble_scene, check_read_options, select_frames
from odinseg.data.scene import Scene, invalid_pose_views, resize_intrinsics
from odinseg.errors import InputError

SENS_VERSION = 4
COLOR_COMPRESSION = {-1: "unknown", 0: "raw", 1: "png", 2: "jpeg"}
DEPTH_COMPRESSION = {-1: "unknown", 0: "raw_ushort", 1: "zlib_ushort", 2: "occi_ushort"}
_FRAME_HEADER = struct.Struct("<16f4Q")  # camera_to_world, timestamps, byte counts


@dataclass(frozen=True)
class SensHeader:
    """The header of a .sens file; sizes as (height, width)."""

    sensor_name: str
    intrinsic_color: np.ndarray  # [4,4] float32
    extrinsic_color: np.ndarray  # [4,4]
    intrinsic_depth: np.ndarray  # [4,4]
    extrinsic_depth: np.ndarray  # [4,4]
    color_compression: str
    depth_compression: str
    color_size: tuple[int, int]
    depth_size: tuple[int, int]
    depth_shift: float
    num_frames: int


@dataclass
class SensFrame:
    """One decoded frame: ``color [Hc,Wc,3] uint8``, ``depth [Hd,Wd] uint16`` (metres =
    depth / header.depth_shift), ``camera_to_world [4,4] float32`` (may be -inf: lost tracking)."""

    index: int
    camera_to_world: np.ndarray
    timestamp_color: int
    timestamp_depth: int
    color: np.ndarray
    depth: np.ndarray


class _Reader:
    """Exact-size reads that name the file and the part when it ends early."""

    def __init__(self, file: io.BufferedReader, path: Path) -> None:
        self.file, self.path = file, path
        self.size = os.fstat(file.fileno()).st_size

    def read(self, count: int, what: str) -> bytes:
        if count > self.size - self.file.tell():
            raise InputError(f"{self.path}: truncated .sens file ({what} needs {count} bytes, "
                             f"{self.size - self.file.tell()} left)")
        return self.file.read(count)

    def unpack(self, fmt: str, what: str) -> tuple:
        return struct.unpack(fmt, self.read(struct.calcsize(fmt), what))


def _read_header(reader: _Reader) -> SensHeader:
    (version,) = reader.unpack("<I", "header")
    if version != SENS_VERSION:
        raise InputError(f"{reader.path}: .sens version {version}, expected {SENS_VERSION} "
                         "(is this a ScanNet .sens file?)")
    (name_length,) = reader.unpack("<Q", "header")
    name = reader.read(name_length, "sensor name").decode("utf-8", errors="replace")
    matrices = np.array(reader.unpack("<64f", "calibration"), dtype=np.float32).reshape(4, 4, 4)
    color_type, depth_type = reader.unpack("<2i", "header")
    color_w, color_h, depth_w, depth_h = reader.unpack("<4I", "header")
    (depth_shift,) = reader.unpack("<f", "header")
    (num_frames,) = reader.unpack("<Q", "header")
    if color_type not in COLOR_COMPRESSION or depth_type not in DEPTH_COMPRESSION:
        raise InputError(f"{reader.path}: unknown compression types (colour {color_type}, depth {depth_type})")
    if min(color_w, color_h, depth_w, depth_h) == 0 or not depth_shift > 0:
        raise InputError(f"{reader.path}: invalid header (colour {color_w}x{color_h}, depth "
                         f"{depth_w}x{depth_h}, depth_shift {depth_shift})")
    return SensHeader(name, matrices[0], matrices[1], matrices[2], matrices[3],
                      COLOR_COMPRESSION[color_type], DEPTH_COMPRESSION[depth_type],
                      (color_h, color_w), (depth_h, depth_w), float(depth_shift), int(num_frames))


def read_sens_header(path: str | Path) -> SensHeader:
    """Only the header of a .sens file."""
    path = _existing(path)
    with open(path, "rb") as file:
        return _read_header(_Reader(file, path))


def _existing(path: str | Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: .sens file not found")
    return path


def _decode_color(data: bytes, header: SensHeader, path: Path, index: int) -> np.ndarray:
    height, width = header.color_size
    if header.color_compression == "raw":
        if len(data) != height * width * 3:
            raise InputError(f"{path}: frame {index}: raw colour has {len(data)} bytes, expected {height * width * 3}")
        return np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3).copy()
    if header.color_compression not in ("jpeg", "png"):
        raise InputError(f"{path}: colour compression {header.color_compression!r} is not supported")
    try:
        image = Image.open(io.BytesIO(data))
        image.load()
    except (OSError, SyntaxError, ValueError) as error:
        raise InputError(f"{path}: frame {index}: unreadable colour image ({error})") from None
    color = np.asarray(image.convert("RGB"), dtype=np.uint8)
    if color.shape[:2] != (height, width):
        raise InputError(f"{path}: frame {index}: colour is {color.shape[1]}x{color.shape[0]}, "
                         f"header says {width}x{height}")
    return color


def _decode_depth(data: bytes, header: SensHeader, path: Path, index: int) -> np.ndarray:
    height, width = header.depth_size
    if header.depth_compression == "zlib_ushort":
        try:
            data = zlib.decompress(data)
        except zlib.error as error:
            raise InputError(f"{path}: frame {index}: corrupt zlib depth ({error})") from None
    elif header.depth_compression != "raw_ushort":
        raise InputError(f"{path}: depth compression {header.depth_compression!r} is not supported")
    if len(data) != height * width * 2:
        raise InputError(f"{path}: frame {index}: depth has {len(data)} bytes, expected {height * width * 2}")
    return np.frombuffer(data, dtype="<u2").reshape(height, width).astype(np.uint16)


def iter_sens_frames(path: str | Path, *, frame_stride: int = 1) -> Iterator[tuple[SensHeader, SensFrame]]:
    """Yield (header, frame) for frames 0, stride, 2*stride, ... reading one frame at a time."""
    path = _existing(path)
    if int(frame_stride) < 1:
        raise InputError(f"frame_stride: expected an integer >= 1, got {frame_stride}")
    with open(path, "rb") as file:
        reader = _Reader(file, path)
        header = _read_header(reader)
        for index in range(header.num_frames):
            what = f"frame {index} of {header.num_frames}"
            values = reader.unpack(_FRAME_HEADER.format, what)
            pose = np.array(values[:16], dtype=np.float32).reshape(4, 4)
            time_color, time_depth, color_bytes, depth_bytes = values[16:]
            if index % frame_stride:
                if color_bytes + depth_bytes > reader.size - file.tell():
                    raise InputError(f"{path}: truncated .sens file ({what} data)")
                file.seek(color_bytes + depth_bytes, os.SEEK_CUR)
                continue
            color = _decode_color(reader.read(color_bytes, what), header, path, index)
            depth = _decode_depth(reader.read(depth_bytes, what), header, path, index)
            yield header, SensFrame(index, pose, int(time_color), int(time_depth), color, depth)


def read_sens(path: str | Path, *, frame_stride: int = 1, max_frames: int | None = None,
              image_size: tuple[int, int] | None = None, inpaint_depth: bool = False) -> Scene:
    """A .sens file -> Scene (views only; ``frame_ids`` are frame indices in the file): the
    views of :func:`iter_sens_views`, stacked. Other options as :func:`read_scannet_scene`."""
    path = _existing(path)
    image_size = check_read_options(frame_stride, max_frames, image_size, 1.0)
    views = list(iter_sens_views(path, frame_stride=frame_stride, max_frames=max_frames))
    return assemble_scene(views, sens_depth_intrinsics(read_sens_header(path)), image_size=image_size,
                          inpaint_depth=inpaint_depth, source=str(path), scene_id=path.stem)


def sens_depth_intrinsics(header: SensHeader) -> np.ndarray:
    """K [3,3] of the depth images: the stored depth calibration, else (none stored) the
    colour camera's at the depth resolution."""
    K_depth = header.intrinsic_depth[:3, :3].astype(np.float64)
    if K_depth[0, 0] > 0 and K_depth[1, 1] > 0:
        return K_depth
    return resize_intrinsics(header.intrinsic_color[:3, :3], header.color_size, header.depth_size)


def iter_sens_views(path: str | Path, *, frame_stride: int = 1, max_frames: int | None = None) -> Iterator[dict]:
    """The kept frames of a .sens file, one at a time: ``color`` [Hc,Wc,3] uint8, ``depth``
    [Hd,Wd] float32 metres, ``pose`` [4,4], ``frame_id`` (the index in the file).

    Frames with non-finite poses are skipped (one warning when the reading ends); ``max_frames``
    counts kept frames and stops reading once reached; no frame kept is an InputError.
    """
    path = _existing(path)
    kept = 0
    poses: dict[int, np.ndarray] = {}
    for header, frame in iter_sens_frames(path, frame_stride=frame_stride):
        pose = frame.camera_to_world
        poses[frame.index] = pose
        if not np.isfinite(pose).all():
            continue
        if invalid_pose_views(torch.from_numpy(pose)[None])[0]:
            raise InputError(f"{path}: frame {frame.index}: pose is not a rigid transform "
                             "(rotation orthonormal within 1e-3, det +1, last row 0 0 0 1)")
        kept += 1
        yield {"color": frame.color, "pose": pose, "frame_id": frame.index,
               "depth": (frame.depth / np.float32(header.depth_shift)).astype(np.float32)}
        if max_frames is not None and kept >= max_frames:
            break
    if not poses:
        raise InputError(f"{path}: .sens file has no frames")
    select_frames(list(poses), poses, max_frames=None, source=str(path))  # warns; raises if none kept


def write_sens(scene: Scene, path: str | Path, *, color_format: str = "jpeg", depth_shift: float = 1000.0,
               sensor_name: str = "odinseg", lost_tracking: Sequence[int] = ()) -> Path:
    """Write ``scene``'s views as a version-4 .sens file (jpeg or png colour, zlib depth).

    One K for all views (stored as both colour and depth intrinsics, identity extrinsics);
    depth stored as ``round(depth * depth_shift)`` uint16. ``lost_tracking``: view indices
    written with ScanNet's ``-inf`` pose, as its scans have where tracking failed.
    """
    if color_format not in ("jpeg", "png"):
        raise InputError(f"color_format: expected 'jpeg' or 'png', got {color_format!r}")
    scene = scene.to("cpu")
    K = scene.intrinsics.double()
    if (K - K[:1]).abs().max() > 1e-5:
        raise InputError("intrinsics: a .sens file stores one K; views have different K")
    depth_units = np.round(scene.depth.double().numpy() * depth_shift)
    if depth_units.max() > 65535:
        raise InputError(f"depth: {depth_units.max() / depth_shift:.3f} m does not fit uint16 at depth_shift {depth_shift:g}")
    K4 = np.eye(4, dtype=np.float32)
    K4[:3, :3] = K[0].numpy()
    eye = np.eye(4, dtype=np.float32)
    name = sensor_name.encode("utf-8")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lost = set(int(v) for v in lost_tracking)
    with open(path, "wb") as file:
        file.write(struct.pack("<IQ", SENS_VERSION, len(name)) + name)
        for matrix in (K4, eye, K4, eye):
            file.write(matrix.astype("<f4").tobytes())
        color_type = 2 if color_format == "jpeg" else 1
        file.write(struct.pack("<2i4IfQ", color_type, 1, scene.width, scene.height, scene.width, scene.height,
                               depth_shift, scene.num_views))
        for v in range(scene.num_views):
            buffer = io.BytesIO()
            image = Image.fromarray(scene.rgb[v].permute(1, 2, 0).numpy())
            if color_format == "jpeg":
                image.save(buffer, format="JPEG", quality=95)
            else:
                image.save(buffer, format="PNG")
            color = buffer.getvalue()
            depth = zlib.compress(depth_units[v].astype("<u2").tobytes())
            pose = np.full((4, 4), -np.inf, np.float32) if v in lost else scene.cam_to_world[v].numpy()
            file.write(_FRAME_HEADER.pack(*pose.astype(np.float32).reshape(-1).tolist(), 33333 * v, 33333 * v,
                                          len(color), len(depth)))
            file.write(color)
            file.write(depth)
        file.write(struct.pack("<Q", 0))  # no IMU frames
    return path

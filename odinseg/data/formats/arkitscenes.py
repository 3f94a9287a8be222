"""ARKitScenes raw captures (one ``<video_id>/`` folder of the raw release).

Follows the dataset's ``DATA.md`` and its loader ``threedod/benchmark_scripts/utils/
tenFpsDataLoader.py`` (``TrajStringToMatrix``, ``st2_camera_intrinsics``)::

    <video_id>/lowres_wide/<video_id>_<ts>.png              colour, 256x192
    <video_id>/lowres_depth/<video_id>_<ts>.png             uint16 millimetres, same camera
    <video_id>/lowres_wide_intrinsics/<video_id>_<ts>.pincam    "w h fx fy cx cy"
    <video_id>/lowres_wide.traj                             "ts rx ry rz tx ty tz" per line

A ``.traj`` line is the world-to-camera transform (rotation as an axis-angle vector in
radians, translation in metres); its inverse is the OpenCV camera-to-world pose the loader
unprojects with. Poses are looked up by the frame's timestamp rounded to 1 ms, else the
nearest within 5 ms (the loader's rule); frames without one are dropped with a warning.
A missing ``.pincam`` is looked up 1 ms either side, then ``intrinsics`` is used.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from odinseg.data.formats import register
from odinseg.data.formats.common import (
    FrameStream,
    ReadOptions,
    check_depth_scale,
    frame_stream,
    read_color,
    read_depth_png,
    set_images,
    views_to_load,
)
from odinseg.errors import InputError
from odinseg.geometry.cameras import axis_angle_to_matrix, invert_rigid

DEFAULT_DEPTH_SCALE = 1000.0
POSE_MATCH_S = 0.005


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "lowres_wide.traj").is_file() and (path / "lowres_depth").is_dir()


def read_traj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps [N], camera-to-world [N,4,4]) of a ``.traj`` file."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy warns on empty files; reported below
            rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as error:
        raise InputError(f"{path}: not a numeric table ({error})") from None
    if rows.size == 0:
        raise InputError(f"{path}: has no poses")
    if rows.shape[1] != 7:
        raise InputError(f"{path}: expected 7 columns (ts rx ry rz tx ty tz), got {rows.shape[1]}")
    w2c = np.zeros((len(rows), 4, 4))
    w2c[:, :3, :3] = axis_angle_to_matrix(rows[:, 1:4])
    w2c[:, :3, 3] = rows[:, 4:7]
    w2c[:, 3, 3] = 1.0
    return rows[:, 0], invert_rigid(w2c)


def read_pincam(path: Path) -> tuple[np.ndarray, tuple[int, int]]:
    """(K [3,3], (h, w)) of a ``.pincam`` file."""
    try:
        values = np.loadtxt(path, dtype=np.float64).reshape(-1)
    except ValueError as error:
        raise InputError(f"{path}: not numeric ({error})") from None
    if values.shape != (6,):
        raise InputError(f"{path}: expected 6 numbers (w h fx fy cx cy), got {values.size}")
    w, h, fx, fy, cx, cy = values
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), (int(h), int(w))


def _pincam(path: Path, video_id: str, stamp: str) -> Path | None:
    folder = path / "lowres_wide_intrinsics"
    for offset in (0.0, -0.001, 0.001):
        candidate = folder / f"{video_id}_{float(stamp) + offset:.3f}.pincam"
        if candidate.is_file():
            return candidate
    return None


@register("arkitscenes", detect=detect,
          description="ARKitScenes raw (folder with lowres_wide/ lowres_depth/ lowres_wide.traj)")
def read(path: Path, options: ReadOptions) -> FrameStream:
    depth_scale = options.scale(DEFAULT_DEPTH_SCALE)
    stamps, poses = read_traj(path / "lowres_wide.traj")
    depth_files = {}
    for file in (path / "lowres_depth").glob("*.png"):
        video_id, _, stamp = file.stem.rpartition("_")
        try:
            depth_files[float(stamp)] = (video_id, stamp, file)
        except ValueError:
            raise InputError(f"{file}: expected <video_id>_<timestamp>.png") from None
    if not depth_files:
        raise InputError(f"{path / 'lowres_depth'}: no <video_id>_<timestamp>.png depth frames")
    views, lost = [], []
    for number, time in enumerate(sorted(depth_files)):
        video_id, stamp, depth_file = depth_files[time]
        nearest = int(np.argmin(np.abs(stamps - time)))
        pose = poses[nearest] if abs(stamps[nearest] - time) < POSE_MATCH_S else np.full((4, 4), np.nan)
        if not np.isfinite(pose).all():
            lost.append(stamp)
        views.append({"pose": pose, "frame_id": number, "name": str(depth_file), "stamp": stamp,
                      "video_id": video_id})
    if len(lost) == len(views):
        raise InputError(f"{path / 'lowres_wide.traj'}: no pose within {POSE_MATCH_S * 1000:g} ms of any depth "
                         f"frame (poses {stamps.min():.3f}-{stamps.max():.3f} s, frames "
                         f"{min(depth_files):.3f}-{max(depth_files):.3f} s)")
    views = views[:: options.frame_stride]

    def loaded():
        for number, view in enumerate(views_to_load(views, options)):
            video_id, stamp = view["video_id"], view["stamp"]
            color_file = path / "lowres_wide" / f"{video_id}_{stamp}.png"
            depth = read_depth_png(Path(view["name"]), depth_scale)
            if number == 0:
                check_depth_scale(depth, view["name"], depth_scale)
            color = read_color(color_file)
            pincam = _pincam(path, video_id, stamp)
            if pincam is not None:
                K, hw = read_pincam(pincam)
                if hw != tuple(color.shape[:2]):
                    raise InputError(f"{pincam}: intrinsics for {hw[1]}x{hw[0]} but {color_file.name} is "
                                     f"{color.shape[1]}x{color.shape[0]}")
            elif options.intrinsics is not None:
                K = options.intrinsics_matrix()
            else:
                raise InputError(f"{path / 'lowres_wide_intrinsics'}: no {video_id}_{stamp}.pincam (within 1 ms); "
                                 "pass --intrinsics fx,fy,cx,cy")
            if tuple(depth.shape) != tuple(color.shape[:2]):
                raise InputError(f"{view['name']}: depth {depth.shape[1]}x{depth.shape[0]} but lowres_wide is "
                                 f"{color.shape[1]}x{color.shape[0]} (ARKitScenes registers them at one size)")
            set_images(view, color=color, depth=depth, K=K)
            yield view

    return frame_stream(views, loaded(), source=path / "lowres_wide.traj", scene_id=path.name)

"""Replica as NICE-SLAM distributes it (``scripts/download_replica.sh``; the reader follows
``src/utils/datasets.py`` class ``Replica`` and ``configs/Replica/replica.yaml``)::

    Replica/cam_params.json          {"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}
    Replica/office0/results/frame000000.jpg, depth000000.png, ...
    Replica/office0/traj.txt         one camera-to-world 4x4 per line, row-major

Depth: 16-bit PNG at 6553.5 per metre (``png_depth_scale``; ``scale`` of cam_params.json).
``traj.txt`` holds OpenCV camera-to-world poses: NICE-SLAM flips their y and z columns to
reach its own OpenGL-style convention, so the file itself is OpenCV. Intrinsics: the
``intrinsics`` option, else cam_params.json in the scene folder or its parent (NICE-SLAM's
configs use fx = fy = 600, cx = 599.5, cy = 339.5 at 1200x680). Frame ids are the numbers in
the file names.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from odinseg.data.formats import register
from odinseg.data.formats.common import (
    FrameStream,
    ReadOptions,
    check_depth_scale,
    check_rigid,
    frame_stream,
    read_color,
    read_depth_png,
    read_json,
    set_images,
    views_to_load,
)
from odinseg.errors import InputError

DEFAULT_DEPTH_SCALE = 6553.5


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "traj.txt").is_file() and (path / "results").is_dir()


def _numbered(folder: Path, prefix: str, suffixes: tuple[str, ...]) -> dict[int, Path]:
    files = {}
    for file in folder.iterdir():
        match = re.fullmatch(rf"{prefix}(\d+)", file.stem)
        if match and file.suffix.lower() in suffixes:
            files[int(match.group(1))] = file
    return files


def _camera(path: Path, options: ReadOptions) -> tuple[np.ndarray, float | None]:
    """(K, the depth scale of cam_params.json or None)."""
    for candidate in (path / "cam_params.json", path.parent / "cam_params.json"):
        if candidate.is_file():
            camera = read_json(candidate).get("camera")
            try:
                fx, fy, cx, cy = (float(camera[key]) for key in ("fx", "fy", "cx", "cy"))
                scale = float(camera["scale"]) if "scale" in camera else None
            except (KeyError, TypeError, ValueError):
                raise InputError(f"{candidate}: expected {{\"camera\": {{\"fx\", \"fy\", \"cx\", \"cy\", "
                                 "\"scale\"}}} with numbers") from None
            K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
            return (K if options.intrinsics is None else options.intrinsics_matrix()), scale
    if options.intrinsics is None:
        raise InputError(f"{path}: Replica keeps its intrinsics in cam_params.json beside the scene folders, "
                         "not found here or in the parent; pass --intrinsics fx,fy,cx,cy "
                         "(NICE-SLAM's Replica: 600,600,599.5,339.5)")
    return options.intrinsics_matrix(), None


@register("replica", detect=detect, description="Replica, NICE-SLAM layout (folder with results/ traj.txt)")
def read(path: Path, options: ReadOptions) -> FrameStream:
    K, file_scale = _camera(path, options)
    depth_scale = options.scale(DEFAULT_DEPTH_SCALE if file_scale is None else file_scale)
    colors = _numbered(path / "results", "frame", (".jpg", ".jpeg", ".png"))
    depths = _numbered(path / "results", "depth", (".png",))
    if not colors:
        raise InputError(f"{path / 'results'}: no frame*.jpg colour images")
    if sorted(colors) != sorted(depths):
        missing = sorted(set(colors) ^ set(depths))
        raise InputError(f"{path / 'results'}: {len(colors)} frame*.jpg but {len(depths)} depth*.png; "
                         f"frames {missing[:10]} lack their pair")
    traj = path / "traj.txt"
    try:
        rows = np.loadtxt(traj, dtype=np.float64, ndmin=2)
    except ValueError as error:
        raise InputError(f"{traj}: not a numeric table ({error})") from None
    if rows.shape[1:] != (16,):
        raise InputError(f"{traj}: expected 16 numbers per line (row-major 4x4 camera-to-world), "
                         f"got {rows.shape[1] if rows.ndim == 2 else 0}")
    ids = sorted(colors)
    if ids[-1] >= len(rows):
        raise InputError(f"{traj}: {len(rows)} poses but frames go up to {ids[-1]} (one line per frame)")
    views = [{"pose": check_rigid(rows[i].reshape(4, 4), f"{traj} line {i + 1}"), "frame_id": i,
              "name": str(colors[i])} for i in ids][:: options.frame_stride]

    def loaded():
        for number, view in enumerate(views_to_load(views, options)):
            i = view["frame_id"]
            depth = read_depth_png(depths[i], depth_scale)
            if number == 0:
                check_depth_scale(depth, depths[i], depth_scale)
            set_images(view, color=read_color(colors[i]), depth=depth, K=K)
            yield view

    return frame_stream(views, loaded(), source=path, scene_id=path.name)

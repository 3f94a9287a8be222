"""TUM RGB-D benchmark sequences (``rgbd_dataset_freiburg*``).

Follows the dataset's "File Formats" page and its tools (``associate.py``,
``generate_pointcloud.py``; cvg.cit.tum.de/data/datasets/rgbd-dataset):

- ``rgb.txt`` and ``depth.txt``: lines ``timestamp filename`` (``#`` comments); colour and
  depth are paired as ``associate.py`` does: candidate pairs closer than 20 ms, taken
  greedily from the closest, each stamp used once,
- ``groundtruth.txt``: ``timestamp tx ty tz qx qy qz qw``, the colour camera's optical centre
  and orientation in the motion-capture world (camera-to-world, OpenCV optical axes, as
  ``generate_pointcloud.py`` unprojects with them); poses are interpolated to each colour
  stamp (translation linearly, rotation by slerp) between the two bracketing rows, if those
  are at most 0.1 s apart; other frames are dropped with a warning,
- depth: 16-bit PNG, 5000 per metre, registered to the colour camera,
- frame names: the colour file's stem (the benchmark's files are named by their stamps),
- intrinsics: the benchmark's calibrated values for Freiburg 1 / 2 / 3, picked from the
  folder name (``freiburg1`` ...) unless ``intrinsics`` is given; like the benchmark's own
  point-cloud tool, the small radial distortion of Freiburg 1/2 is not undone.
"""

from __future__ import annotations

import re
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
from odinseg.geometry.cameras import pose_from_translation_quaternion, quaternion_to_matrix, slerp

DEFAULT_DEPTH_SCALE = 5000.0
MAX_ASSOCIATION_S = 0.02
MAX_POSE_GAP_S = 0.1
# fx, fy, cx, cy of the benchmark's calibration ("Intrinsic Camera Calibration of the Kinect").
FREIBURG_INTRINSICS = {
    1: (517.3, 516.5, 318.6, 255.3),
    2: (520.9, 521.0, 325.1, 249.7),
    3: (535.4, 539.2, 320.1, 247.6),
}


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "rgb.txt").is_file() and (path / "depth.txt").is_file()


def read_list(path: Path, columns: int) -> list[list[str]]:
    """Non-comment lines of a TUM list file, split on whitespace/commas, ``columns`` fields."""
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    rows = []
    for number, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f for f in re.split(r"[\s,]+", line) if f]
        if len(fields) != columns:
            raise InputError(f"{path}: line {number}: expected {columns} fields, got {len(fields)}")
        try:
            float(fields[0])
        except ValueError:
            raise InputError(f"{path}: line {number}: timestamp {fields[0]!r} is not a number") from None
        rows.append(fields)
    return rows


def associate(first: np.ndarray, second: np.ndarray, max_difference: float = MAX_ASSOCIATION_S
              ) -> list[tuple[int, int]]:
    """Pairs (i, j) of stamps first[i], second[j] closer than ``max_difference``, chosen
    greedily from the closest, each stamp at most once; sorted by i (``associate.py``)."""
    first, second = np.asarray(first, np.float64), np.asarray(second, np.float64)
    pairs = []
    order = np.argsort(second)
    sorted_second = second[order]
    for i, t in enumerate(first):  # candidates: only the stamps within the window
        lo = np.searchsorted(sorted_second, t - max_difference, side="left")
        hi = np.searchsorted(sorted_second, t + max_difference, side="right")
        for j in order[lo:hi]:
            difference = abs(t - second[j])
            if difference < max_difference:
                pairs.append((difference, i, int(j)))
    pairs.sort()
    used_first, used_second, matches = set(), set(), []
    for _, i, j in pairs:
        if i not in used_first and j not in used_second:
            used_first.add(i)
            used_second.add(j)
            matches.append((i, j))
    return sorted(matches)


def interpolate_poses(times: np.ndarray, stamps: np.ndarray, translations: np.ndarray,
                      quaternions: np.ndarray, max_gap: float = MAX_POSE_GAP_S) -> np.ndarray:
    """Camera-to-world [N,4,4] at ``times`` [N] from trajectory rows (stamps [M] ascending,
    translations [M,3], unit quaternions xyzw [M,4]); NaN where a time is not bracketed by two
    rows at most ``max_gap`` apart (an exact stamp needs no bracket)."""
    out = np.full((len(times), 4, 4), np.nan)
    right = np.searchsorted(stamps, times, side="left").clip(0, len(stamps) - 1)
    exact = np.abs(stamps[right] - times) < 1e-9
    left = np.where(exact, right, (right - 1).clip(0))
    ok = exact | ((stamps[left] <= times) & (stamps[right] >= times) & (stamps[right] - stamps[left] <= max_gap)
                  & (right > 0))
    span = np.where(right > left, stamps[right] - stamps[left], 1.0)
    s = np.where(right > left, (times - stamps[left]) / span, 0.0)
    t = translations[left] + s[:, None] * (translations[right] - translations[left])
    q = slerp(quaternions[left], quaternions[right], s)
    poses = pose_from_translation_quaternion(t, q)
    out[ok] = poses[ok]
    return out


def freiburg_intrinsics(path: Path, options: ReadOptions) -> np.ndarray:
    if options.intrinsics is not None:
        return options.intrinsics_matrix()
    match = re.search(r"freiburg([123])", path.resolve().name)
    if match is None:
        raise InputError(f"{path}: TUM RGB-D folder name names no camera (freiburg1/2/3); pass the "
                         "colour camera's --intrinsics fx,fy,cx,cy")
    fx, fy, cx, cy = FREIBURG_INTRINSICS[int(match.group(1))]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


@register("tum", detect=detect, description="TUM RGB-D (folder with rgb.txt depth.txt groundtruth.txt)")
def read(path: Path, options: ReadOptions) -> FrameStream:
    K = freiburg_intrinsics(path, options)
    depth_scale = options.scale(DEFAULT_DEPTH_SCALE)
    colors = read_list(path / "rgb.txt", 2)
    depths = read_list(path / "depth.txt", 2)
    truth_path = path / "groundtruth.txt"
    if not truth_path.is_file():
        raise InputError(f"{truth_path}: not found (3D mode needs camera poses: "
                         "timestamp tx ty tz qx qy qz qw per line)")
    truth = read_list(truth_path, 8)
    if not colors or not depths:
        raise InputError(f"{path / ('rgb.txt' if not colors else 'depth.txt')}: lists no frames")
    if not truth:
        raise InputError(f"{truth_path}: has no poses")
    color_times = np.array([float(row[0]) for row in colors])
    depth_times = np.array([float(row[0]) for row in depths])
    pairs = associate(color_times, depth_times)
    if not pairs:
        raise InputError(f"{path / 'rgb.txt'}: no colour stamp is within {MAX_ASSOCIATION_S * 1000:g} ms of a "
                         f"depth stamp in depth.txt (colour {color_times.min():.3f}-{color_times.max():.3f} s, "
                         f"depth {depth_times.min():.3f}-{depth_times.max():.3f} s)")
    table = np.array([[float(x) for x in row] for row in truth])
    table = table[np.argsort(table[:, 0], kind="stable")]
    quaternion_to_matrix(table[:, 4:8], source=str(truth_path))  # refuses non-unit rows, naming them
    times = color_times[[i for i, _ in pairs]]
    poses = interpolate_poses(times, table[:, 0], table[:, 1:4], table[:, 4:8])
    have_pose = np.isfinite(poses).all((1, 2))
    if not have_pose.any():
        raise InputError(f"{truth_path}: no pose within {MAX_POSE_GAP_S:g} s around any associated colour frame "
                         f"(poses {table[0, 0]:.3f}-{table[-1, 0]:.3f} s, frames {times.min():.3f}-"
                         f"{times.max():.3f} s)")
    if not have_pose.all():
        warnings.warn(f"{truth_path}: {int((~have_pose).sum())} of {len(pairs)} frames lie outside the "
                      "ground-truth trajectory; dropped", stacklevel=3)
    # frame names: the colour files' stems (the benchmark names each image by its stamp)
    views = [{"pose": poses[k], "frame_id": k, "name": str(path / colors[i][1]), "depth_file": depths[j][1],
              "frame_name": Path(colors[i][1]).stem}
             for k, (i, j) in enumerate(pairs) if have_pose[k]][:: options.frame_stride]

    def loaded():
        for number, view in enumerate(views_to_load(views, options)):
            depth_file = path / view["depth_file"]
            depth = read_depth_png(depth_file, depth_scale)
            if number == 0:
                check_depth_scale(depth, depth_file, depth_scale)
            set_images(view, color=read_color(Path(view["name"])), depth=depth, K=K)
            yield view

    return frame_stream(views, loaded(), source=path, scene_id=path.name)

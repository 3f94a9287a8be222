"""RGB-D sequences in the Open3D / Redwood layout (Open3D's sample ``SampleRedwoodRGBDImages``,
the Redwood datasets, Open3D's reconstruction system)::

    my_capture/
      color/<name>.jpg|png      colour frames, registered to depth (same camera)
      depth/<name>.png          16-bit depth, millimetres (Open3D's default depth_scale 1000)
      trajectory.log            camera poses, one entry per frame (any other *.log: name it
                                with the ``trajectory`` option, e.g. odometry.log)
      camera_intrinsic.json     optional: Open3D's PinholeCameraIntrinsic JSON
                                ({"width", "height", "intrinsic_matrix": 9 numbers, column-major})

A ``.log`` entry is Open3D's ``ReadPinholeCameraTrajectoryFromLOG`` format: a line
``i j k`` (``i`` the frame's position in the sequence) and four lines of the 4x4
camera-to-world matrix, row by row, in OpenCV camera axes (Open3D stores its inverse as the
extrinsic). Frame ``i`` is the i-th colour/depth pair in natural order of the file names.
Intrinsics: the ``intrinsics`` option, else ``camera_intrinsic.json``, else Open3D's own
default for a trajectory without intrinsics, ``PrimeSenseDefault`` (fx = fy = 525,
cx = 319.5, cy = 239.5 at 640x480; a warning says so). Open3D unprojects pixel (u, v) as
x = (u - cx) z / fx with integer pixel centres, as odinseg does.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from odinseg.data.formats import register
from odinseg.data.formats.common import (
    COLOR_SUFFIXES,
    FrameStream,
    ReadOptions,
    check_depth_scale,
    check_rigid,
    frame_stream,
    natural_key,
    read_color,
    read_depth_png,
    read_json,
    set_images,
    views_to_load,
)
from odinseg.errors import InputError

DEFAULT_DEPTH_SCALE = 1000.0
DEFAULT_TRAJECTORY = "trajectory.log"
INTRINSIC_FILE = "camera_intrinsic.json"
# Open3D's PinholeCameraIntrinsicParameters.PrimeSenseDefault: (width, height, fx, fy, cx, cy).
PRIMESENSE_DEFAULT = (640, 480, 525.0, 525.0, 319.5, 239.5)


def detect(path: Path) -> bool:
    return (path.is_dir() and (path / "color").is_dir() and (path / "depth").is_dir()
            and any(path.glob("*.log")))


def read_log(path: Path) -> dict[int, np.ndarray]:
    """Camera-to-world [4,4] by frame position ``i`` from a ``.log`` trajectory (module docstring)."""
    if not path.is_file():
        raise InputError(f"{path}: trajectory file not found")
    lines = [line.strip() for line in path.read_text(encoding="utf-8", errors="replace").splitlines()]
    rows = [(number, line) for number, line in enumerate(lines, 1) if line and not line.startswith("#")]
    if not rows or len(rows) % 5:
        raise InputError(f"{path}: expected entries of 5 lines (\"i j k\", then a 4x4 camera-to-world row by row), "
                         f"got {len(rows)} lines")
    poses: dict[int, np.ndarray] = {}
    for start in range(0, len(rows), 5):
        number, header = rows[start]
        fields = re.split(r"\s+", header)
        try:
            index = int(fields[0])
            if len(fields) != 3:
                raise ValueError
            matrix = np.array([[float(x) for x in re.split(r"\s+", line)] for _, line in rows[start + 1:start + 5]])
        except ValueError:
            raise InputError(f"{path}: line {number}: expected \"i j k\" integers followed by 4 rows of "
                             "4 numbers") from None
        if matrix.shape != (4, 4):
            raise InputError(f"{path}: line {number + 1}: expected 4 rows of 4 numbers")
        if index in poses:
            raise InputError(f"{path}: line {number}: frame {index} appears twice")
        poses[index] = check_rigid(matrix, f"{path} line {number + 1}")
    return poses


def _intrinsics(path: Path, options: ReadOptions) -> tuple[np.ndarray, tuple[int, int] | None]:
    """(K [3,3], the (h, w) it is for or None)."""
    if options.intrinsics is not None:
        return options.intrinsics_matrix(), None
    file = path / INTRINSIC_FILE
    if file.is_file():
        data = read_json(file)
        try:
            K = np.asarray(data["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T  # column-major
            hw = (int(data["height"]), int(data["width"]))
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{file}: expected Open3D's {{\"width\", \"height\", \"intrinsic_matrix\": 9 numbers "
                             "(column-major)}") from None
        return K, hw
    width, height, fx, fy, cx, cy = PRIMESENSE_DEFAULT
    warnings.warn(f"{path}: no {INTRINSIC_FILE} or --intrinsics; using Open3D's PrimeSenseDefault "
                  f"({fx:g}, {fy:g}, {cx:g}, {cy:g} at {width}x{height})", stacklevel=3)
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), (height, width)


def _files(folder: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
    return {file.stem: file for file in folder.iterdir() if file.suffix.lower() in suffixes}


@register("redwood", detect=detect,
          description="Open3D / Redwood layout (folder with color/ depth/ and a .log trajectory)",
          extra_options=("trajectory",))
def read(path: Path, options: ReadOptions, *, trajectory: str | None = None) -> FrameStream:
    if trajectory is None:
        logs = sorted(file.name for file in path.glob("*.log"))
        if DEFAULT_TRAJECTORY not in logs and len(logs) != 1:
            raise InputError(f"{path}: several trajectories ({', '.join(logs)}) and no {DEFAULT_TRAJECTORY}; "
                             "name one with --reader-option trajectory=NAME.log")
        trajectory = DEFAULT_TRAJECTORY if DEFAULT_TRAJECTORY in logs else logs[0]
    log = path / trajectory
    poses = read_log(log)
    K, calibrated_hw = _intrinsics(path, options)
    depth_scale = options.scale(DEFAULT_DEPTH_SCALE)
    colors = _files(path / "color", COLOR_SUFFIXES)
    depths = _files(path / "depth", (".png",))
    names = sorted(colors, key=natural_key)
    if not names:
        raise InputError(f"{path / 'color'}: no colour frames (expected color/<name>.jpg or .png)")
    for name in names:
        if name not in depths:
            raise InputError(f"{colors[name]}: no depth/{name}.png (16-bit millimetres)")
    unposed = [i for i in range(len(names)) if i not in poses]
    if len(unposed) == len(names):
        raise InputError(f"{log}: no entry for any of the {len(names)} frames (entries number frames "
                         f"0..{len(names) - 1} in file-name order)")
    if unposed:
        warnings.warn(f"{log}: no pose for {len(unposed)} of {len(names)} frames ({names[unposed[0]]} ...); "
                      "skipped", stacklevel=3)
    numeric = all(name.isdigit() for name in names)
    views = [{"pose": poses[i], "frame_id": int(name) if numeric else i, "name": str(colors[name]),
              "frame_name": name} for i, name in enumerate(names) if i in poses][:: options.frame_stride]

    def loaded():
        for number, view in enumerate(views_to_load(views, options)):
            name = view["frame_name"]
            depth = read_depth_png(depths[name], depth_scale)
            if number == 0:
                check_depth_scale(depth, depths[name], depth_scale)
            if calibrated_hw is not None and tuple(depth.shape) != calibrated_hw:
                raise InputError(f"{depths[name]}: {depth.shape[1]}x{depth.shape[0]} but the intrinsics are for "
                                 f"{calibrated_hw[1]}x{calibrated_hw[0]}; pass --intrinsics fx,fy,cx,cy")
            set_images(view, color=read_color(colors[name]), depth=depth, K=K)
            yield view

    return frame_stream(views, loaded(), source=log, scene_id=path.name)

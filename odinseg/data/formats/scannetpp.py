"""ScanNet++ iPhone captures (``data/<scene>/iphone/``), after the toolkit extracted the frames.

Follows the ScanNet++ toolkit (github.com/scannetpp/scannetpp): ``iphone/prepare_iphone_data.py``
extracts ``rgb.mkv`` to ``rgb/frame_%06d.jpg`` and ``depth.bin`` to ``depth/frame_%06d.png``
(uint16 millimetres, 256x192 LiDAR); ``iphone/arkit_pcl.py`` back-projects them with
``pose_intrinsic_imu.json``: per frame id, ``aligned_pose`` (4x4 camera-to-world in the laser
scan's frame, OpenCV pinhole axes as the script unprojects) and ``intrinsic`` (3x3 of the RGB
frames, 1920x1440), rescaled to the depth size. INPUT is the scene folder or its ``iphone/``.

K is rescaled with pixel centres at integer coordinates (:func:`odinseg.data.scene.resize_intrinsics`):
f' = f s and c' = (c + 0.5) s - 0.5 for a scale s = depth size / colour size per axis, exact for
the pixel grid (``cv2.resize`` maps pixel centres this way). The toolkit itself multiplies
(c' = c s); the two differ by 0.5 (1 - s) px, e.g. 0.43 px at s = 256/1920 (ScanNet++).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from odinseg.data.formats import register
from odinseg.data.formats.common import (
    FrameStream,
    ReadOptions,
    check_depth_scale,
    check_rigid,
    depth_intrinsics,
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
POSES_FILE = "pose_intrinsic_imu.json"


def _iphone(path: Path) -> Path:
    return path / "iphone" if (path / "iphone" / POSES_FILE).is_file() else path


def detect(path: Path) -> bool:
    return path.is_dir() and (_iphone(path) / POSES_FILE).is_file()


@register("scannetpp", detect=detect,
          description="ScanNet++ iPhone (folder with iphone/pose_intrinsic_imu.json, rgb/, depth/)")
def read(path: Path, options: ReadOptions) -> FrameStream:
    folder = _iphone(path)
    for sub in ("rgb", "depth"):
        if not (folder / sub).is_dir():
            raise InputError(f"{folder / sub}: not found; extract the frames from rgb.mkv and depth.bin with "
                             "the ScanNet++ toolkit's iphone/prepare_iphone_data.py")
    frames = read_json(folder / POSES_FILE)
    depth_scale = options.scale(DEFAULT_DEPTH_SCALE)
    names = sorted((file.stem for file in (folder / "rgb").glob("frame_*.jpg")), key=natural_key)
    if not names:
        raise InputError(f"{folder / 'rgb'}: no frame_*.jpg")
    views = []
    for name in names[:: options.frame_stride]:
        source = f"{folder / POSES_FILE} {name}"
        entry = frames.get(name)
        if not isinstance(entry, dict) or "aligned_pose" not in entry or "intrinsic" not in entry:
            raise InputError(f"{source}: no aligned_pose and intrinsic for this frame")
        try:
            pose = np.asarray(entry["aligned_pose"], dtype=np.float64).reshape(4, 4)
            K = np.asarray(entry["intrinsic"], dtype=np.float64).reshape(3, 3)
        except (TypeError, ValueError):
            raise InputError(f"{source}: aligned_pose must be 4x4 and intrinsic 3x3 numbers") from None
        views.append({"pose": check_rigid(pose, source), "frame_id": int(name.rsplit("_", 1)[-1]),
                      "name": str(folder / "rgb" / f"{name}.jpg"), "K_color": K})

    def loaded():
        for number, view in enumerate(views_to_load(views, options)):
            color = read_color(Path(view["name"]))
            depth_file = folder / "depth" / f"{Path(view['name']).stem}.png"
            depth = read_depth_png(depth_file, depth_scale)
            if number == 0:
                check_depth_scale(depth, depth_file, depth_scale)
            K = options.intrinsics_matrix() if options.intrinsics is not None else view["K_color"]
            set_images(view, color=color, depth=depth, K=depth_intrinsics(
                K, color.shape[:2], depth.shape, depth_source=depth_file,
                option="pose_intrinsic_imu.json holds the RGB camera's intrinsics only"))
            yield view

    return frame_stream(views, loaded(), source=folder / POSES_FILE,
                        scene_id=path.name if folder != path else path.parent.name)

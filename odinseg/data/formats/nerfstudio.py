"""nerfstudio ``transforms.json`` (what Polycam, Record3D, KIRI and ``ns-process-data`` export).

Follows nerfstudio's own parser (``nerfstudio/data/dataparsers/nerfstudio_dataparser.py``
and ``nerfstudio/cameras/camera_utils.py``; docs.nerf.studio "Data conventions"):

- ``frames[i].transform_matrix``: 4x4 (or 3x4) camera-to-world in the OpenGL camera
  convention (x right, y up, z backward, looking along -z), converted with
  :func:`odinseg.geometry.cameras.opengl_to_opencv`; ``applied_transform`` only records how
  the exporter moved the world and is not re-applied,
- intrinsics ``fl_x fl_y cx cy w h`` at the top level or per frame (a frame's own values win);
  nerfstudio's pixel centres sit at +0.5 (``Cameras.get_image_coords(pixel_offset=0.5)``),
  so cx, cy move by -0.5 to odinseg's integer pixel centres,
- ``camera_model`` ``OPENCV`` (default; also ``PINHOLE``/``SIMPLE_PINHOLE``/``PERSPECTIVE``):
  radial ``1 + k1 r^2 + k2 r^4 + k3 r^6 + k4 r^8`` and tangential ``p1 p2`` as in OpenCV;
  ``OPENCV_FISHEYE``: OpenCV's fisheye ``theta (1 + k1 theta^2 + ... + k4 theta^8)``; images
  (and depth, nearest) are undistorted onto the same K; pixels that map outside the
  distorted image get no depth,
- ``depth_file_path``: a 16-bit PNG of z-depth, ``depth_unit_scale_factor`` = 1e-3 by default
  (millimetres, ``depth_scale`` 1000); it may be smaller than the image (LiDAR): the same view
  at another resolution, so K is rescaled. Paths are relative to the JSON's folder.
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath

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
from odinseg.geometry.cameras import opengl_to_opencv

DEFAULT_DEPTH_SCALE = 1000.0
PINHOLE_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "PERSPECTIVE")
DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


def _json_path(path: Path) -> Path:
    return path if path.is_file() else path / "transforms.json"


def detect(path: Path) -> bool:
    if path.is_file():
        return path.suffix.lower() == ".json" and path.name.startswith("transforms")
    return (path / "transforms.json").is_file()


def distort(x: np.ndarray, y: np.ndarray, coefficients: dict[str, float], model: str
            ) -> tuple[np.ndarray, np.ndarray]:
    """Normalised undistorted image coordinates -> distorted ones (module docstring)."""
    k1, k2, k3, k4, p1, p2 = (coefficients[key] for key in DISTORTION_KEYS)
    if model == "OPENCV_FISHEYE":
        r = np.sqrt(x * x + y * y)
        theta = np.arctan(r)
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        scale = np.where(r > 1e-12, theta_d / np.where(r > 1e-12, r, 1.0), 1.0)
        return x * scale, y * scale
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4)))
    return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def undistort_image(image: np.ndarray, K: np.ndarray, coefficients: dict[str, float], model: str,
                    *, nearest: bool) -> tuple[np.ndarray, np.ndarray]:
    """image [H,W(,C)] of a distorted camera -> (the pinhole image with the same K, valid
    mask [H,W]: the pixel's ray lands inside the distorted image)."""
    import cv2

    height, width = image.shape[:2]
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    xd, yd = distort((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], coefficients, model)
    map_u, map_v = xd * K[0, 0] + K[0, 2], yd * K[1, 1] + K[1, 2]
    valid = (map_u >= -0.5) & (map_u < width - 0.5) & (map_v >= -0.5) & (map_v < height - 0.5)
    out = cv2.remap(np.ascontiguousarray(image), map_u.astype(np.float32), map_v.astype(np.float32),
                    interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    out[~valid] = 0
    return out, valid


def _camera(meta: dict, frame: dict, source: str, options: ReadOptions
            ) -> tuple[np.ndarray, tuple[int, int] | None, dict[str, float], str]:
    """(K [3,3], (h, w) or None, distortion coefficients, camera model) of one frame;
    ``options.intrinsics`` (odinseg's integer pixel centres) replaces fl_x fl_y cx cy."""
    def value(key):
        return frame.get(key, meta.get(key))

    if options.intrinsics is not None:
        fx, fy, cx, cy = options.intrinsics
        frame = {**frame, "fl_x": fx, "fl_y": fy, "cx": cx + 0.5, "cy": cy + 0.5}
    missing = [key for key in ("fl_x", "fl_y", "cx", "cy") if value(key) is None]
    if missing:
        raise InputError(f"{source}: no {', '.join(missing)} at the top level or in the frame "
                         "(nerfstudio intrinsics in pixels); or pass --intrinsics fx,fy,cx,cy")
    try:
        fx, fy, cx, cy = (float(value(key)) for key in ("fl_x", "fl_y", "cx", "cy"))
        coefficients = {key: float(value(key) or 0.0) for key in DISTORTION_KEYS}
        hw = (int(value("h")), int(value("w"))) if value("h") is not None and value("w") is not None else None
    except (TypeError, ValueError):
        raise InputError(f"{source}: intrinsics and distortion must be numbers") from None
    model = str(value("camera_model") or "OPENCV")
    if model not in (*PINHOLE_MODELS, "OPENCV_FISHEYE"):
        raise InputError(f"{source}: camera_model {model!r} is not a perspective camera "
                         f"(expected one of {', '.join((*PINHOLE_MODELS, 'OPENCV_FISHEYE'))})")
    # nerfstudio puts pixel centres at +0.5 (get_image_coords' pixel_offset): shift to integers
    return np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]]), hw, coefficients, model


@register("nerfstudio", detect=detect, description="nerfstudio transforms.json")
def read(path: Path, options: ReadOptions) -> FrameStream:
    json_path = _json_path(path)
    meta = read_json(json_path)
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise InputError(f"{json_path}: no 'frames' list")
    base = json_path.parent
    depth_scale = options.scale(DEFAULT_DEPTH_SCALE)
    for number, frame in enumerate(frames):
        if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
            raise InputError(f"{json_path}: frames[{number}] needs file_path and transform_matrix")
    order = sorted(range(len(frames)), key=lambda i: natural_key(str(frames[i]["file_path"])))
    views = []
    for position, index in list(enumerate(order))[:: options.frame_stride]:
        frame = frames[index]
        source = f"{json_path} frames[{index}] ({frame['file_path']})"
        if "depth_file_path" not in frame:
            raise InputError(f"{source}: no depth_file_path (3D mode needs depth for every frame; "
                             "export depth with the capture app, or use --mode 2d)")
        try:
            matrix = np.asarray(frame["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{source}: transform_matrix is not a numeric matrix") from None
        if matrix.shape == (3, 4):
            matrix = np.vstack([matrix, [0, 0, 0, 1.0]])
        views.append({"pose": opengl_to_opencv(check_rigid(matrix, source)), "frame_id": position,
                      "name": source, "frame": frame})

    def loaded():
        for number, view in enumerate(views_to_load(views, options)):
            yield _load_view(view, number, meta, base, depth_scale, options)

    return frame_stream(views, loaded(), source=json_path, scene_id=base.name)


def _load_view(view: dict, number: int, meta: dict, base: Path, depth_scale: float, options: ReadOptions) -> dict:
    """Read one frame's images into ``view`` (undistorted; depth K rescaled to its size)."""
    frame, source = view["frame"], view["name"]
    K, hw, coefficients, model = _camera(meta, frame, source, options)
    color_path = base / PurePosixPath(str(frame["file_path"]))
    depth_path = base / PurePosixPath(str(frame["depth_file_path"]))
    if depth_path.suffix.lower() != ".png":
        raise InputError(f"{depth_path}: expected a 16-bit PNG depth map (depth_unit_scale_factor "
                         "units, millimetres by default)")
    color = read_color(color_path)
    depth = read_depth_png(depth_path, depth_scale)
    if hw is not None and tuple(color.shape[:2]) != hw:
        raise InputError(f"{color_path}: image is {color.shape[1]}x{color.shape[0]} but transforms.json "
                         f"says w={hw[1]} h={hw[0]}")
    if number == 0:
        check_depth_scale(depth, depth_path, depth_scale)
    K_depth = depth_intrinsics(K, color.shape[:2], depth.shape, depth_source=depth_path,
                               option="transforms.json holds the image's intrinsics only; export "
                                      "depth at the image's aspect ratio")
    if any(coefficients.values()) or model == "OPENCV_FISHEYE":
        color, _ = undistort_image(color, K, coefficients, model, nearest=False)
        depth, valid = undistort_image(depth, K_depth, coefficients, model, nearest=True)
        depth = np.where(valid, depth, 0.0).astype(np.float32)
    set_images(view, color=color, depth=depth, K=K_depth)
    return view

"""What every capture reader shares: the options, image reading, the lazy frame stream
(:class:`Frame`, :class:`FrameStream`) and stacking it into a Scene.

Every colour and depth file a reader opens goes through :func:`read_color` and
:func:`read_depth_png` / :func:`read_depth_file`, so image decoding lives in one place.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from odinseg.data.scene import Scene, resize_image, resize_intrinsics
from odinseg.errors import InputError

# Median depth outside this range (metres) means the depth scale is wrong.
PLAUSIBLE_DEPTH_M = (0.1, 20.0)
# Colour and depth of one camera at two resolutions keep their aspect ratio within this.
ASPECT_TOLERANCE = 0.01
COLOR_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class ReadOptions:
    """Options shared by every reader.

    intrinsics: (fx, fy, cx, cy) pixels of the depth-registered colour images, for formats
    that keep intrinsics outside their folder (TUM, Replica; overrides a format's own);
    depth_scale: depth-image units per metre (None = the format's own: 1000 ScanNet / plain /
    nerfstudio / ARKitScenes, 5000 TUM, 6553.5 Replica); frame_stride: every n-th frame in
    time order; max_frames: at most this many of those (with a valid pose); load_mesh:
    ScanNet layout only, the mesh as target points.
    """

    intrinsics: tuple[float, float, float, float] | None = None
    depth_scale: float | None = None
    frame_stride: int = 1
    max_frames: int | None = None
    load_mesh: bool = True

    def __post_init__(self) -> None:
        if self.intrinsics is not None:
            values = tuple(float(x) for x in self.intrinsics)
            if len(values) != 4 or not all(np.isfinite(values)) or min(values[:2]) <= 0:
                raise InputError(f"--intrinsics: expected fx,fy,cx,cy with fx, fy > 0, got {self.intrinsics}")
            object.__setattr__(self, "intrinsics", values)
        if self.depth_scale is not None and not float(self.depth_scale) > 0:
            raise InputError(f"--depth-scale: expected depth units per metre > 0, got {self.depth_scale}")
        if int(self.frame_stride) != self.frame_stride or int(self.frame_stride) < 1:
            raise InputError(f"--stride: expected an integer >= 1, got {self.frame_stride}")
        object.__setattr__(self, "frame_stride", int(self.frame_stride))
        if self.max_frames is not None:
            if int(self.max_frames) != self.max_frames or int(self.max_frames) < 1:
                raise InputError(f"--frames: expected an integer >= 1, got {self.max_frames}")
            object.__setattr__(self, "max_frames", int(self.max_frames))

    def scale(self, default: float) -> float:
        """depth_scale, or the format's ``default`` when none was given."""
        return float(default if self.depth_scale is None else self.depth_scale)

    def intrinsics_matrix(self) -> np.ndarray | None:
        """K [3,3] from ``intrinsics``, None when not given."""
        if self.intrinsics is None:
            return None
        fx, fy, cx, cy = self.intrinsics
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def natural_key(name: str) -> list:
    """Sort key putting "2" before "10"."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def read_color(path: Path, *, upright: bool = False) -> np.ndarray:
    """A colour image file -> [H,W,3] uint8 RGB (:func:`odinseg.data.images.read_color_image`:
    any mode, EXIF orientation kept as stored unless ``upright``)."""
    from odinseg.data.images import read_color_image

    return read_color_image(Path(path), upright=upright)


def read_depth_png(path: Path, depth_scale: float) -> np.ndarray:
    """A 16-bit depth PNG (``depth_scale`` units per metre, 0 = none) -> [H,W] float32 m."""
    from odinseg.data.images import read_png16

    return (read_png16(Path(path)) / np.float64(depth_scale)).astype(np.float32)


def read_depth_file(path: Path, depth_scale: float | None) -> np.ndarray:
    """A depth file -> [H,W] float32 m (:func:`odinseg.data.images.read_depth_image`: 16-bit
    images and integer .npy in ``depth_scale`` units per metre, default 1000; float .npy /
    TIFF in metres unless ``depth_scale`` is given)."""
    from odinseg.data.images import read_depth_image

    return read_depth_image(Path(path), depth_scale)


def check_depth_scale(depth_m: np.ndarray, path: str | Path, depth_scale: float | None) -> None:
    """Raise when the median valid depth [m] of a frame is implausible for indoor RGB-D
    (depth_scale None: the file type's default)."""
    valid = depth_m[np.isfinite(depth_m) & (depth_m > 0)]
    if valid.size == 0:
        return
    median = float(np.median(valid))
    low, high = PLAUSIBLE_DEPTH_M
    if not low <= median <= high:
        scale = ("the default depth scale (integer files: millimetres, float files: metres)"
                 if depth_scale is None else f"--depth-scale {depth_scale:g}")
        raise InputError(f"{path}: median depth {median:.3g} m at {scale} (expected {low:g}-{high:g} m); "
                         "pass the depth file's units per metre with --depth-scale (1000 for millimetres)")


def check_rigid(pose: np.ndarray, source: str) -> np.ndarray:
    """pose [4,4] must be a finite rigid transform (or all non-finite: lost tracking)."""
    from odinseg.data.scannet import check_rigid_pose

    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise InputError(f"{source}: expected a 4x4 pose, got shape {list(pose.shape)}")
    if np.isfinite(pose).all():
        check_rigid_pose(pose, source)
    return pose


def depth_intrinsics(K_color: np.ndarray, color_hw: Sequence[int], depth_hw: Sequence[int], *,
                     depth_source: str | Path, option: str) -> np.ndarray:
    """K of a depth image that shows the colour camera's view at another resolution.

    Same size: K_color. Same aspect ratio: K_color resized (the depth map covers the same
    field of view, as ARKit/Record3D/Polycam LiDAR maps do) with the half-pixel rule
    f' = f s, c' = (c + 0.5) s - 0.5 (:func:`odinseg.data.scene.resize_intrinsics`; pixel
    centres at integers), not the c' = c s that ScanNet++'s and Record3D's tools use. Another aspect ratio: the depth
    camera is a different camera, and without its intrinsics (``option`` names where they
    go) its pixels cannot be placed, so raise.
    """
    color_hw, depth_hw = tuple(color_hw), tuple(depth_hw)
    if color_hw == depth_hw:
        return np.asarray(K_color, dtype=np.float64)
    ratio = (depth_hw[1] / depth_hw[0]) / (color_hw[1] / color_hw[0])
    if abs(ratio - 1.0) > ASPECT_TOLERANCE:
        raise InputError(f"{depth_source}: depth is {depth_hw[1]}x{depth_hw[0]} but colour is "
                         f"{color_hw[1]}x{color_hw[0]} (another aspect ratio) and no depth intrinsics are "
                         f"given; {option}")
    return resize_intrinsics(K_color, color_hw, depth_hw)


def views_to_load(views: list[dict], options: ReadOptions) -> list[dict]:
    """The views whose images are read: finite poses, the first ``max_frames`` of them."""
    return [view for view in views if np.isfinite(view["pose"]).all()][: options.max_frames]


def set_images(view: dict, *, color: np.ndarray, depth: np.ndarray, K: np.ndarray) -> None:
    """Store a view's images: ``color`` [h,w,3] of the depth pixels' camera (same aspect ratio,
    any size) is brought to the depth size [H,W] now, so a long capture is held at depth
    resolution; ``K`` [3,3] is the depth image's."""
    hw, color_hw = tuple(depth.shape), tuple(color.shape[:2])
    ratio = (color_hw[1] / color_hw[0]) / (hw[1] / hw[0])
    if abs(ratio - 1.0) > ASPECT_TOLERANCE:
        raise InputError(f"{view['name']}: colour {color_hw[1]}x{color_hw[0]} and depth {hw[1]}x{hw[0]} "
                         "have different aspect ratios; the colour camera needs its own intrinsics")
    view.update(color=resize_image(color, hw, nearest=False), depth=depth, K=np.asarray(K, dtype=np.float64))


@dataclass
class Frame:
    """One posed RGB-D frame as every reader yields it: ``rgb [H,W,3] uint8`` (the colour at
    the depth pixels), ``depth [H,W] float32`` metres (0 = no reading), ``intrinsics [3,3]``
    float64 pinhole K of these pixels, ``cam_to_world [4,4]`` float64 OpenCV camera-to-world
    (finite and rigid), ``frame_id`` the capture's frame number, ``frame_name`` its name as the
    capture spells it (a file stem) or None."""

    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    cam_to_world: np.ndarray
    frame_id: int
    frame_name: str | None = None


class FrameStream:
    """A capture read lazily, one frame at a time: what :func:`odinseg.data.formats.iter_frames`
    returns and :func:`odinseg.data.formats.read_scene` stacks.

    ``intrinsics`` [3,3] and ``hw`` (H, W) are the first frame's, read when the stream is
    made (so a bad capture fails before anything runs); every frame is brought to ``hw``
    (depth nearest, K with it). Iterate once for :class:`Frame`
    objects; only the frame being yielded is held. Iterating to the end checks that some frame
    had a depth reading. ``scene_id`` names the scene; ``point_fields()`` gives the target
    points a format stores beside its frames (the ScanNet layout's mesh; {} otherwise).
    """

    def __init__(self, views: Iterator[dict], *, source: str | Path, scene_id: str,
                 point_fields: Callable[[], dict] | None = None) -> None:
        self.source, self.scene_id = str(source), str(scene_id)
        self._point_fields = point_fields
        self._views = iter(views)
        first = next(self._views, None)
        if first is None:
            raise InputError(f"{source}: no frame to read")
        self._first: Frame | None = _frame_of(first)
        self.intrinsics = self._first.intrinsics
        self.hw: tuple[int, int] = tuple(self._first.depth.shape)

    def point_fields(self) -> dict:
        return {} if self._point_fields is None else self._point_fields()

    def __iter__(self) -> Iterator[Frame]:
        if self._first is None:
            raise InputError(f"{self.source}: frames already read (a FrameStream is read once)")
        frame, self._first = self._first, None
        count, any_depth = 0, False
        while frame is not None:
            hw = tuple(frame.depth.shape)
            if hw != self.hw:
                frame.rgb = resize_image(frame.rgb, self.hw, nearest=False)
                frame.depth = resize_image(frame.depth, self.hw, nearest=True)
                frame.intrinsics = resize_intrinsics(frame.intrinsics, hw, self.hw)
            count += 1
            any_depth = any_depth or bool((frame.depth > 0).any())
            yield frame
            view = next(self._views, None)
            frame = None if view is None else _frame_of(view)
        if not any_depth:
            raise InputError(f"{self.source}: no valid depth reading in any of its {count} frames (all 0); "
                             "3D mode needs depth (check the depth files and --depth-scale)")


def _frame_of(view: dict) -> Frame:
    """A view with images (:func:`set_images`) -> a Frame; the images leave the view, so a
    reader's list of views keeps only metadata."""
    return Frame(rgb=view.pop("color"), depth=view.pop("depth"), intrinsics=view.pop("K"),
                 cam_to_world=np.asarray(view["pose"], dtype=np.float64), frame_id=int(view["frame_id"]),
                 frame_name=None if view.get("frame_name") is None else str(view["frame_name"]))


def frame_stream(views: list[dict], loaded: Iterator[dict], *, source: str | Path, scene_id: str,
                 point_fields: Callable[[], dict] | None = None) -> FrameStream:
    """The stream of a reader that knows every frame's pose before reading images.

    views[i]: ``pose`` [4,4] OpenCV camera-to-world of the depth pixels, ``frame_id`` int,
    ``name`` (a file name for messages), optional ``frame_name``; frames with non-finite poses
    are dropped now (one warning). loaded: yields the views :func:`views_to_load` picks, in
    order, each with its images stored by :func:`set_images`.
    """
    lost = [view["frame_id"] for view in views if not np.isfinite(view["pose"]).all()]
    if lost:
        shown = ", ".join(map(str, lost[:20])) + (" ..." if len(lost) > 20 else "")
        warnings.warn(f"{source}: skipping {len(lost)} frames with non-finite poses: {shown}", stacklevel=3)
    if len(lost) == len(views):
        raise InputError(f"{source}: no frame with a finite camera pose left ({len(views)} skipped)")
    return FrameStream(loaded, source=source, scene_id=scene_id, point_fields=point_fields)


def stack_frames(stream: FrameStream) -> Scene:
    """Every frame of ``stream`` -> one Scene at the first frame's depth resolution, with the
    stream's ``point_fields()``."""
    frames = list(stream)
    return Scene(
        rgb=torch.from_numpy(np.stack([frame.rgb for frame in frames])).permute(0, 3, 1, 2).contiguous(),
        depth=torch.from_numpy(np.stack([frame.depth for frame in frames]).astype(np.float32, copy=False)),
        intrinsics=torch.from_numpy(np.stack([frame.intrinsics for frame in frames]).astype(np.float32)),
        cam_to_world=torch.from_numpy(np.stack([frame.cam_to_world for frame in frames]).astype(np.float32)),
        frame_ids=[frame.frame_id for frame in frames],
        frame_names=([frame.frame_name for frame in frames]
                     if all(frame.frame_name is not None for frame in frames) else None),
        scene_id=stream.scene_id,
        **stream.point_fields(),
    )


def read_json(path: Path) -> dict:
    """A JSON object file -> dict; InputError naming the file otherwise."""
    import json

    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise InputError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object")
    return data

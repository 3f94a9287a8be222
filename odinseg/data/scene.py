"""The posed RGB-D scene every reader produces and the model consumes.

A :class:`Scene` holds V views of one scene (colour, metric depth, pinhole intrinsics,
camera-to-world poses), optional per-frame 2D labels and optional target points (mesh
vertices) with their labels. It is validated at construction: every failure raises
:class:`odinseg.errors.InputError` (a ``ValueError``) naming the field and what was expected.

Accepted inputs: torch tensors or numpy arrays. Floating fields accept any floating dtype
(cast to float32), label fields any integer dtype (cast to int64); ``rgb`` and ``colors`` must
be uint8 (0-255). Repaired, with a warning counting them: non-finite and negative depth
readings become 0 (no reading).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from odinseg.data.classes import ClassList
from odinseg.errors import InputError

# Poses: rotation orthonormal within this (max |R^T R - I|), det within this of +1.
POSE_TOLERANCE = 1e-3
# A median valid depth above this many metres means millimetres were passed as metres.
MAX_MEDIAN_DEPTH_M = 20.0

_VIEW_FIELDS = ("rgb", "depth", "intrinsics", "cam_to_world", "semantic", "instance")
_POINT_FIELDS = ("points", "colors", "normals", "segments", "semantic_points", "instance_points")


def _as_tensor(name: str, value: Any, kind: str) -> torch.Tensor:
    """Convert ``value`` to a tensor of the field's dtype, or raise naming the field.

    kind: "uint8" (must already be uint8), "float" (any floating dtype -> float32),
    "coord" (float64 stays float64, so that coordinates far from the origin keep their
    precision until :class:`odinseg.inference.Segmenter` re-centres them; other floats ->
    float32), "int" (any integer dtype -> int64).
    """
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(np.ascontiguousarray(value))
    if not isinstance(value, torch.Tensor):
        raise InputError(f"{name}: expected a torch tensor or numpy array, got {type(value).__name__}")
    dtype = value.dtype
    if kind == "uint8":
        if dtype != torch.uint8:
            raise InputError(f"{name}: expected dtype uint8 (values 0-255), got {dtype}")
        return value
    if kind in ("float", "coord"):
        if not dtype.is_floating_point:
            hint = " (millimetre depth? divide by 1000 to get metres)" if name == "depth" else ""
            raise InputError(f"{name}: expected a floating dtype, got {dtype}{hint}")
        return value if kind == "coord" and dtype == torch.float64 else value.to(torch.float32)
    if dtype.is_floating_point or dtype.is_complex or dtype == torch.bool:
        raise InputError(f"{name}: expected an integer dtype, got {dtype}")
    return value.to(torch.int64)


def _check_shape(name: str, tensor: torch.Tensor, expected: Sequence[int | None], text: str) -> None:
    """Check ``tensor.shape`` against ``expected`` (None = any size); ``text`` names the dims."""
    shape = tuple(tensor.shape)
    ok = len(shape) == len(expected) and all(e is None or e == s for e, s in zip(expected, shape))
    if not ok:
        raise InputError(f"{name}: expected shape {text}, got {list(shape)}")


def check_intrinsics(intrinsics: torch.Tensor, name: str = "intrinsics") -> None:
    """Pinhole K [V,3,3]: finite, positive focal lengths, last row [0, 0, 1]."""
    if not torch.isfinite(intrinsics).all():
        raise InputError(f"{name}: expected finite values, got NaN/inf")
    bad = torch.nonzero((intrinsics[:, 0, 0] <= 0) | (intrinsics[:, 1, 1] <= 0)).flatten()
    if bad.numel():
        raise InputError(f"{name}: expected positive focal lengths fx, fy; views {bad.tolist()[:10]} are not")
    last_row = intrinsics.new_tensor([0.0, 0.0, 1.0])
    bad = torch.nonzero(((intrinsics[:, 2] - last_row).abs() > 1e-6).any(-1)
                        | (intrinsics[:, 1, 0].abs() > 1e-6)).flatten()
    if bad.numel():
        raise InputError(f"{name}: expected pinhole matrices [[fx,s,cx],[0,fy,cy],[0,0,1]]; "
                         f"views {bad.tolist()[:10]} are not")


def invalid_pose_views(poses: torch.Tensor, tolerance: float = POSE_TOLERANCE) -> torch.Tensor:
    """Indices of the poses [V,4,4] that are not finite rigid transforms (bool mask [V])."""
    poses = poses.to(torch.float64)
    finite = torch.isfinite(poses).flatten(1).all(1)
    safe = torch.where(finite[:, None, None], poses, torch.eye(4, dtype=poses.dtype, device=poses.device))
    rotation = safe[:, :3, :3]
    gram = rotation.transpose(1, 2) @ rotation
    eye = torch.eye(3, dtype=poses.dtype, device=poses.device)
    orthonormal = (gram - eye).abs().flatten(1).amax(1) <= tolerance
    proper = (torch.linalg.det(rotation) - 1.0).abs() <= tolerance
    bottom = safe.new_tensor([0.0, 0.0, 0.0, 1.0])
    affine = (safe[:, 3] - bottom).abs().amax(1) <= 1e-6
    return ~(finite & orthonormal & proper & affine)


def check_poses(poses: torch.Tensor, name: str = "cam_to_world") -> None:
    """Camera-to-world poses [V,4,4]: finite and rigid (see :func:`invalid_pose_views`)."""
    bad = torch.nonzero(invalid_pose_views(poses)).flatten().tolist()
    if bad:
        raise InputError(
            f"{name}: expected finite rigid 4x4 transforms (rotation orthonormal within "
            f"{POSE_TOLERANCE:g}, det +1, last row 0 0 0 1); views {bad[:10]} are not"
        )


def sanitize_depth(depth: torch.Tensor, name: str = "depth") -> torch.Tensor:
    """Metric depth [...,H,W]: NaN/inf/negative readings -> 0 (warned, counted); a median valid
    depth (over every 4th row and column) above 20 m is an error (millimetres passed as metres)."""
    bad = ~(depth >= 0)  # NaN compares false
    bad |= depth == float("inf")
    num_bad = int(bad.sum())
    if num_bad:
        warnings.warn(f"{name}: {num_bad} non-finite or negative depth readings set to 0 (no reading)",
                      stacklevel=3)
        depth = torch.where(bad, torch.zeros((), dtype=depth.dtype, device=depth.device), depth)
    sample = depth[..., ::4, ::4]  # every 16th pixel is plenty to tell millimetres from metres
    valid = sample[sample > 0]
    if valid.numel() == 0:
        valid = depth[depth > 0]
    if valid.numel():
        median = float(valid.median())
        if median > MAX_MEDIAN_DEPTH_M:
            raise InputError(
                f"{name}: median valid depth is {median:g}, expected metres (<= {MAX_MEDIAN_DEPTH_M:g}); "
                "divide millimetre depth by 1000 (readers: depth_scale = depth-image units per metre, 1000 for ScanNet)"
            )
    return depth


@dataclass
class Scene:
    """V posed RGB-D views of one scene plus optional target points, validated at construction.

    Views: ``rgb [V,3,H,W] uint8``, ``depth [V,H,W] float32`` metres (0 = no reading),
    ``intrinsics [V,3,3] float32`` pinhole K at this H, W (pixel centres at integer
    coordinates), ``cam_to_world [V,4,4] float32`` rigid (float64 kept as given: far from the
    origin, float32 world coordinates lose precision, 1 mm at 10 km); optional ``semantic [V,H,W] int64``
    (NYU40 ids, 0 = void) and ``instance [V,H,W] int64`` (objectId + 1, 0 = none).
    Target points (mesh vertices): ``points [M,3] float32`` (float64 kept, as poses); with them optionally
    ``colors [M,3] uint8``, ``normals [M,3] float32``, ``segments [M] int64``,
    ``semantic_points [M] int64``, ``instance_points [M] int64``.
    ``frame_ids[v]`` is the dataset frame number of view v; ``frame_names[v]`` (optional) its
    name as the capture spells it (a file stem such as ``00042``: overlays keep its zeros).
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    intrinsics: torch.Tensor
    cam_to_world: torch.Tensor
    semantic: torch.Tensor | None = None
    instance: torch.Tensor | None = None
    points: torch.Tensor | None = None
    colors: torch.Tensor | None = None
    normals: torch.Tensor | None = None
    segments: torch.Tensor | None = None
    semantic_points: torch.Tensor | None = None
    instance_points: torch.Tensor | None = None
    scene_id: str = ""
    classes: ClassList | None = None
    frame_ids: list[int] | None = None
    frame_names: list[str] | None = None

    def __post_init__(self) -> None:
        self.rgb = _as_tensor("rgb", self.rgb, "uint8")
        if self.rgb.dim() != 4 or self.rgb.shape[1] != 3:
            raise InputError(f"rgb: expected shape [V,3,H,W], got {list(self.rgb.shape)}")
        num_views, _, height, width = self.rgb.shape
        if num_views == 0 or height == 0 or width == 0:
            raise InputError(f"rgb: expected at least one view of non-zero size, got {list(self.rgb.shape)}")
        device = self.rgb.device

        view_specs = {
            "depth": ("float", (num_views, height, width), f"[V,H,W] = [{num_views},{height},{width}] (as rgb)"),
            "intrinsics": ("float", (num_views, 3, 3), f"[V,3,3] = [{num_views},3,3]"),
            "cam_to_world": ("coord", (num_views, 4, 4), f"[V,4,4] = [{num_views},4,4]"),
            "semantic": ("int", (num_views, height, width), f"[V,H,W] = [{num_views},{height},{width}] (as rgb)"),
            "instance": ("int", (num_views, height, width), f"[V,H,W] = [{num_views},{height},{width}] (as rgb)"),
        }
        for name, (kind, shape, text) in view_specs.items():
            value = getattr(self, name)
            if value is None:
                if name in ("depth", "intrinsics", "cam_to_world"):
                    raise InputError(f"{name}: required, got None")
                continue
            tensor = _as_tensor(name, value, kind)
            _check_shape(name, tensor, shape, text)
            if tensor.device != device:
                raise InputError(f"{name}: expected device {device} (as rgb), got {tensor.device}")
            setattr(self, name, tensor)

        check_intrinsics(self.intrinsics)
        check_poses(self.cam_to_world)
        self.depth = sanitize_depth(self.depth)
        for name in ("semantic", "instance"):
            tensor = getattr(self, name)
            if tensor is not None and tensor.numel() and int(tensor.min()) < 0:
                raise InputError(f"{name}: expected labels >= 0 (0 = void/none), got {int(tensor.min())}")

        self._validate_points(device)

        self.scene_id = str(self.scene_id)
        if self.classes is not None and not isinstance(self.classes, ClassList):
            raise InputError(f"classes: expected a ClassList, got {type(self.classes).__name__}")
        if self.frame_ids is not None:
            self.frame_ids = [int(i) for i in self.frame_ids]
            if len(self.frame_ids) != num_views:
                raise InputError(f"frame_ids: expected {num_views} ids (one per view), got {len(self.frame_ids)}")
        if self.frame_names is not None:
            self.frame_names = [str(name) for name in self.frame_names]
            if len(self.frame_names) != num_views:
                raise InputError(f"frame_names: expected {num_views} names (one per view), "
                                 f"got {len(self.frame_names)}")

    def _validate_points(self, device: torch.device) -> None:
        if self.points is None:
            extra = [n for n in _POINT_FIELDS[1:] if getattr(self, n) is not None]
            if extra:
                raise InputError(f"{extra[0]}: given without points; expected points [M,3] as well")
            return
        points = _as_tensor("points", self.points, "coord")
        if points.dim() != 2 or points.shape[1] != 3 or points.shape[0] == 0:
            raise InputError(f"points: expected shape [M,3] with M >= 1, got {list(points.shape)}")
        if not torch.isfinite(points).all():
            raise InputError("points: expected finite coordinates, got NaN/inf")
        self.points = points
        num_points = points.shape[0]
        specs = {
            "colors": ("uint8", (num_points, 3), f"[M,3] = [{num_points},3]"),
            "normals": ("float", (num_points, 3), f"[M,3] = [{num_points},3]"),
            "segments": ("int", (num_points,), f"[M] = [{num_points}]"),
            "semantic_points": ("int", (num_points,), f"[M] = [{num_points}]"),
            "instance_points": ("int", (num_points,), f"[M] = [{num_points}]"),
        }
        for name, (kind, shape, text) in specs.items():
            value = getattr(self, name)
            if value is None:
                continue
            tensor = _as_tensor(name, value, kind)
            _check_shape(name, tensor, shape, text)
            if tensor.device != device:
                raise InputError(f"{name}: expected device {device} (as rgb), got {tensor.device}")
            setattr(self, name, tensor)
        if self.normals is not None and not torch.isfinite(self.normals).all():
            raise InputError("normals: expected finite values, got NaN/inf")
        for name in ("semantic_points", "instance_points"):
            tensor = getattr(self, name)
            if tensor is not None and int(tensor.min()) < 0:
                raise InputError(f"{name}: expected labels >= 0 (0 = void/none), got {int(tensor.min())}")

    # ---------------------------------------------------------------- properties

    @property
    def num_views(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def height(self) -> int:
        return int(self.rgb.shape[2])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[3])

    @property
    def num_points(self) -> int:
        """M, or 0 without target points."""
        return 0 if self.points is None else int(self.points.shape[0])

    @property
    def device(self) -> torch.device:
        return self.rgb.device

    def __len__(self) -> int:
        return self.num_views

    # ---------------------------------------------------------------- derived scenes

    def _derived(self, **changes: Any) -> Scene:
        """A copy with ``changes``, skipping validation: every caller keeps the scene valid."""
        scene = object.__new__(Scene)
        for field in dataclasses.fields(Scene):
            setattr(scene, field.name, changes.get(field.name, getattr(self, field.name)))
        return scene

    def to(self, device: torch.device | str) -> Scene:
        """The scene with every tensor on ``device``."""
        moved = {f.name: getattr(self, f.name).to(device) for f in dataclasses.fields(Scene)
                 if isinstance(getattr(self, f.name), torch.Tensor)}
        return self._derived(**moved)

    def select_views(self, index: Sequence[int] | torch.Tensor) -> Scene:
        """Views ``index`` (ints, LongTensor or bool mask [V]) in that order; points untouched."""
        index = torch.as_tensor(index, device=self.device)
        if index.is_floating_point():
            raise InputError(f"view index: expected integers or a bool mask, got dtype {index.dtype}")
        if index.dtype == torch.bool:
            if index.shape != (self.num_views,):
                raise InputError(f"view mask: expected shape [{self.num_views}], got {list(index.shape)}")
            index = torch.nonzero(index).flatten()
        index = index.to(torch.int64).flatten()
        if index.numel() == 0:
            raise InputError("view index: expected at least one view, got none")
        if int(index.min()) < -self.num_views or int(index.max()) >= self.num_views:
            raise InputError(f"view index: expected indices in [0, {self.num_views}), got {index.tolist()[:10]}")
        index = index % self.num_views
        changes = {name: getattr(self, name)[index] for name in _VIEW_FIELDS if getattr(self, name) is not None}
        if self.frame_ids is not None:
            changes["frame_ids"] = [self.frame_ids[i] for i in index.tolist()]
        if self.frame_names is not None:
            changes["frame_names"] = [self.frame_names[i] for i in index.tolist()]
        return self._derived(**changes)

    def __getitem__(self, key: int | slice | Sequence[int] | torch.Tensor) -> Scene:
        """``scene[i]`` (one view), ``scene[i:j:k]``, ``scene[[...]]``: views only."""
        if isinstance(key, slice):
            return self.select_views(list(range(self.num_views))[key])
        if isinstance(key, int):
            return self.select_views([key])
        return self.select_views(key)

    def transformed(self, transform: torch.Tensor | np.ndarray) -> Scene:
        """Apply ``transform [4,4]`` = [s*R | t] (rigid or rigid * uniform scale s > 0) to the scene.

        World points move to T @ p; poses become T @ cam_to_world @ diag(1/s,1/s,1/s,1) (still
        rigid) and depth is multiplied by s, so every unprojected pixel lands on T @ p as well.
        Normals are rotated by R.
        """
        T = _as_tensor("transform", transform, "float").to(device=self.device, dtype=torch.float64)
        _check_shape("transform", T, (4, 4), "[4,4]")
        if not torch.isfinite(T).all():
            raise InputError("transform: expected finite values, got NaN/inf")
        linear = T[:3, :3]
        det = float(torch.linalg.det(linear))
        scale = det ** (1.0 / 3.0) if det > 0 else 0.0
        rigid = T.clone()
        rigid[:3, :3] = linear / max(scale, 1e-12)
        if scale <= 0 or bool(invalid_pose_views(rigid[None])[0]):
            raise InputError("transform: expected a rigid transform times a uniform scale s > 0 "
                             f"(rotation orthonormal within {POSE_TOLERANCE:g}, last row 0 0 0 1)")
        unscale = torch.diag(T.new_tensor([1.0 / scale, 1.0 / scale, 1.0 / scale, 1.0]))
        poses = T @ self.cam_to_world.to(torch.float64) @ unscale
        changes: dict[str, Any] = {"cam_to_world": poses.to(torch.float32)}
        if scale != 1.0:
            changes["depth"] = self.depth * scale
        if self.points is not None:
            points = self.points.to(torch.float64) @ linear.T + T[:3, 3]
            changes["points"] = points.to(torch.float32)
        if self.normals is not None:
            normals = self.normals.to(torch.float64) @ (linear / scale).T
            changes["normals"] = normals.to(torch.float32)
        return self._derived(**changes)

    def translated(self, offset: Sequence[float] | torch.Tensor | np.ndarray) -> Scene:
        """The scene moved by ``offset [3]`` (poses and points together)."""
        offset = torch.as_tensor(np.asarray(offset.cpu() if isinstance(offset, torch.Tensor) else offset,
                                            dtype=np.float64))
        _check_shape("offset", offset, (3,), "[3]")
        T = torch.eye(4, dtype=torch.float64)
        T[:3, 3] = offset
        return self.transformed(T)


def resize_intrinsics(intrinsics: torch.Tensor | np.ndarray, from_hw: tuple[int, int],
                      to_hw: tuple[int, int]) -> np.ndarray:
    """K [...,3,3] of an image of size ``from_hw`` -> K of the same camera resized to ``to_hw``.

    Pixel centres sit at integer coordinates, so a resize by (sx, sy) maps u -> (u + 0.5) sx - 0.5:
    fx, skew *= sx; fy *= sy; cx -> (cx + 0.5) sx - 0.5; cy -> (cy + 0.5) sy - 0.5 (what
    ``cv2.resize`` does to pixel centres).
    """
    K = np.array(intrinsics.cpu().numpy() if isinstance(intrinsics, torch.Tensor) else intrinsics,
                 dtype=np.float64)
    sy, sx = to_hw[0] / from_hw[0], to_hw[1] / from_hw[1]
    K[..., 0, :2] *= sx
    K[..., 1, 1] *= sy
    K[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K


def resize_image(image: np.ndarray, hw: tuple[int, int], *, nearest: bool) -> np.ndarray:
    """image [H,W] or [H,W,C] -> [h,w(,C)]. Nearest (pixel-centre exact) for depth and labels,
    area averaging when shrinking colour, bilinear when enlarging it."""
    if tuple(image.shape[:2]) == tuple(hw):
        return image
    if nearest:
        interpolation = cv2.INTER_NEAREST_EXACT
    elif hw[0] <= image.shape[0] and hw[1] <= image.shape[1]:
        interpolation = cv2.INTER_AREA
    else:
        interpolation = cv2.INTER_LINEAR
    return cv2.resize(image, (int(hw[1]), int(hw[0])), interpolation=interpolation)

"""The two inputs of :class:`odinseg.model.odin.ODIN`: a batch of images (2D mode) or of scenes (3D).

Several scenes with different view and point counts are concatenated along dim 0 and split
by offsets (``view_offsets [B+1]``, ``point_offsets [B+1]``: scene b owns rows
``offsets[b]:offsets[b+1]``), so nothing is padded. Both batches validate their tensors at
construction and raise :class:`odinseg.errors.InputError` naming the field.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from odinseg.data.scene import check_intrinsics, check_poses
from odinseg.errors import InputError

if TYPE_CHECKING:
    from odinseg.data.scene import Scene


def _check(name: str, tensor: object, ndim: int, trailing: tuple[int, ...], text: str) -> torch.Tensor:
    """``tensor`` must be a tensor with ``ndim`` dims ending in ``trailing``; ``text`` names them."""
    if not isinstance(tensor, torch.Tensor):
        raise InputError(f"{name}: expected a torch tensor {text}, got {type(tensor).__name__}")
    shape = tuple(tensor.shape)
    if len(shape) != ndim or (trailing and shape[ndim - len(trailing):] != trailing):
        raise InputError(f"{name}: expected shape {text}, got {list(shape)}")
    return tensor


def _check_offsets(name: str, offsets: object, total: int, num: int | None = None) -> torch.Tensor:
    """Offsets [B+1]: int64, start 0, non-decreasing, end ``total``; B == ``num`` when given."""
    offsets = _check(name, offsets, 1, (), "[B+1]")
    if offsets.dtype != torch.int64:
        raise InputError(f"{name}: expected dtype int64, got {offsets.dtype}")
    if offsets.numel() < 2:
        raise InputError(f"{name}: expected at least 2 entries [0, ..., total], got {offsets.tolist()}")
    if num is not None and offsets.numel() != num + 1:
        raise InputError(f"{name}: expected {num + 1} entries (one scene more than offsets), "
                         f"got {offsets.numel()}")
    values = offsets.tolist()
    if values[0] != 0 or values[-1] != total or any(b < a for a, b in zip(values, values[1:])):
        raise InputError(f"{name}: expected non-decreasing offsets from 0 to {total}, got {values[:10]}")
    return offsets


@dataclass
class ImageBatch:
    """B single images for 2D mode: ``rgb [B,3,H,W] uint8`` (0-255, RGB order)."""

    rgb: torch.Tensor

    def __post_init__(self) -> None:
        rgb = _check("rgb", self.rgb, 4, (), "[B,3,H,W] uint8")
        if rgb.shape[1] != 3 or rgb.dtype != torch.uint8 or 0 in rgb.shape:
            raise InputError(f"rgb: expected a non-empty [B,3,H,W] uint8 tensor, "
                             f"got {list(rgb.shape)} {rgb.dtype}")

    @property
    def num_images(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def device(self) -> torch.device:
        return self.rgb.device

    def to(self, device: torch.device | str) -> ImageBatch:
        return ImageBatch(self.rgb.to(device))


@dataclass
class SceneBatch:
    """B posed RGB-D scenes for 3D mode, views and points concatenated and split by offsets.

    ``rgb [V,3,H,W] uint8``, ``depth [V,H,W]`` metres (0 or non-finite = no reading),
    ``intrinsics [V,3,3]`` pinhole K at H, W, ``cam_to_world [V,4,4]``, ``view_offsets [B+1]``.
    Optional target points ``points [M,3]`` with ``point_offsets [B+1]`` and their segment ids
    ``segments [M] int64``. Without points the model predicts on the 2 cm voxels of the
    sensor point cloud.
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    intrinsics: torch.Tensor
    cam_to_world: torch.Tensor
    view_offsets: torch.Tensor
    points: torch.Tensor | None = None
    point_offsets: torch.Tensor | None = None
    segments: torch.Tensor | None = None

    def __post_init__(self) -> None:
        rgb = _check("rgb", self.rgb, 4, (), "[V,3,H,W] uint8")
        if rgb.shape[1] != 3 or rgb.dtype != torch.uint8 or 0 in rgb.shape:
            raise InputError(f"rgb: expected a non-empty [V,3,H,W] uint8 tensor, "
                             f"got {list(rgb.shape)} {rgb.dtype}")
        num_views, _, height, width = rgb.shape
        _check("depth", self.depth, 3, (height, width), f"[V,H,W] = [{num_views},{height},{width}]")
        _check("intrinsics", self.intrinsics, 3, (3, 3), "[V,3,3]")
        _check("cam_to_world", self.cam_to_world, 3, (4, 4), "[V,4,4]")
        for name in ("depth", "intrinsics", "cam_to_world"):
            tensor = getattr(self, name)
            if tensor.shape[0] != num_views:
                raise InputError(f"{name}: expected {num_views} views (as rgb), got {tensor.shape[0]}")
            if not tensor.dtype.is_floating_point:
                raise InputError(f"{name}: expected a floating dtype, got {tensor.dtype}")
        check_intrinsics(self.intrinsics)
        check_poses(self.cam_to_world)
        self.view_offsets = _check_offsets("view_offsets", self.view_offsets, num_views)
        if (self.view_offsets[1:] == self.view_offsets[:-1]).any():
            raise InputError(f"view_offsets: expected every scene to have at least one view, "
                             f"got {self.view_offsets.tolist()[:10]}")
        num_scenes = self.num_scenes
        if self.points is None:
            if self.point_offsets is not None or self.segments is not None:
                raise InputError("point_offsets/segments: given without points; expected points [M,3] too")
            return
        points = _check("points", self.points, 2, (3,), "[M,3]")
        if not points.dtype.is_floating_point:
            raise InputError(f"points: expected a floating dtype, got {points.dtype}")
        if not torch.isfinite(points).all():
            raise InputError("points: expected finite coordinates, got NaN/inf")
        if self.point_offsets is None:
            raise InputError("point_offsets: required with points, expected [B+1]")
        self.point_offsets = _check_offsets("point_offsets", self.point_offsets, points.shape[0], num_scenes)
        if (self.point_offsets[1:] == self.point_offsets[:-1]).any():
            raise InputError(f"point_offsets: expected every scene to have at least one point, "
                             f"got {self.point_offsets.tolist()[:10]}")
        if self.segments is not None:
            segments = _check("segments", self.segments, 1, (), f"[M] = [{points.shape[0]}]")
            if segments.shape[0] != points.shape[0] or segments.dtype != torch.int64:
                raise InputError(f"segments: expected int64 [M] = [{points.shape[0]}], "
                                 f"got {list(segments.shape)} {segments.dtype}")

    @classmethod
    def from_scenes(cls, scenes: Sequence[Scene]) -> SceneBatch:
        """Concatenate scenes (same H, W); all or none must have points, and likewise segments."""
        scenes = list(scenes)
        if not scenes:
            raise InputError("scenes: expected at least one scene, got none")
        sizes = {(s.height, s.width) for s in scenes}
        if len(sizes) != 1:
            raise InputError(f"scenes: expected one image size (H, W) for all scenes, got {sorted(sizes)}")
        with_points = [s.points is not None for s in scenes]
        if any(with_points) and not all(with_points):
            raise InputError(f"scenes: expected all or none to have points, got points for "
                             f"{sum(with_points)} of {len(scenes)}")
        with_segments = [s.segments is not None for s in scenes]
        if any(with_segments) and not all(with_segments):
            raise InputError(f"scenes: expected all or none to have segments, got segments for "
                             f"{sum(with_segments)} of {len(scenes)}")

        def offsets(counts: list[int]) -> torch.Tensor:
            return torch.tensor([0, *counts], dtype=torch.int64).cumsum(0).to(scenes[0].rgb.device)

        points = point_offsets = segments = None
        if all(with_points):
            points = torch.cat([s.points for s in scenes])
            point_offsets = offsets([s.num_points for s in scenes])
            if all(with_segments):
                segments = torch.cat([s.segments for s in scenes])
        return cls(
            rgb=torch.cat([s.rgb for s in scenes]),
            depth=torch.cat([s.depth for s in scenes]),
            intrinsics=torch.cat([s.intrinsics for s in scenes]),
            cam_to_world=torch.cat([s.cam_to_world for s in scenes]),
            view_offsets=offsets([s.num_views for s in scenes]),
            points=points,
            point_offsets=point_offsets,
            segments=segments,
        )

    @property
    def num_scenes(self) -> int:
        return int(self.view_offsets.numel() - 1)

    @property
    def num_views(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def device(self) -> torch.device:
        return self.rgb.device

    def views_of(self, b: int) -> slice:
        """Rows of scene ``b`` in the view tensors."""
        return slice(int(self.view_offsets[b]), int(self.view_offsets[b + 1]))

    def points_of(self, b: int) -> slice:
        """Rows of scene ``b`` in ``points`` / ``segments`` (requires points)."""
        if self.point_offsets is None:
            raise InputError("points: this batch has no target points")
        return slice(int(self.point_offsets[b]), int(self.point_offsets[b + 1]))

    def to(self, device: torch.device | str) -> SceneBatch:
        moved = {f.name: None if getattr(self, f.name) is None else getattr(self, f.name).to(device)
                 for f in dataclasses.fields(self)}
        return SceneBatch(**moved)

    def as_images(self) -> ImageBatch:
        """Every view as one image of a 2D batch (depth, poses and points are dropped)."""
        return ImageBatch(self.rgb)

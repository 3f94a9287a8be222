"""The floor and up axis of a Scene, and the scene turned z-up with the floor at z = 0
(:mod:`odinseg.geometry.gravity` does the estimation on points)."""

from __future__ import annotations

import numpy as np
import torch

from odinseg.data.scene import Scene
from odinseg.geometry.gravity import FloorEstimate, estimate_floor, up_alignment

# Pixels sampled for the estimate (a regular subset of every view's valid depth).
MAX_FLOOR_PIXELS = 200_000


def scene_floor(scene: Scene, *, max_pixels: int = MAX_FLOOR_PIXELS) -> FloorEstimate:
    """Estimate the floor plane of ``scene`` from its depth maps (world frame)."""
    from odinseg.geometry.normals import pixel_normals
    from odinseg.geometry.projection import unproject

    scene = scene.to("cpu")
    valid_count = int((scene.depth > 0).sum())
    step = max(1, int(np.ceil(np.sqrt(valid_count / max_pixels))))  # a regular grid, every view
    poses = scene.cam_to_world.double()
    xyz, valid = unproject(scene.depth, scene.intrinsics.double(), poses, stride=step)  # float64 samples only
    normals = pixel_normals(xyz, valid, poses)
    return estimate_floor(xyz[valid].numpy(), normals[valid].numpy(), poses.numpy(),
                          source=scene.scene_id or "scene")


def align_up(scene: Scene, floor: FloorEstimate | None = None) -> tuple[Scene, FloorEstimate, np.ndarray]:
    """(the scene rotated so the floor normal is +z and moved so the floor is at z = 0, the
    floor estimate of the input, the applied transform [4,4]: new = T @ old)."""
    floor = scene_floor(scene) if floor is None else floor
    T = up_alignment(floor)
    return scene.transformed(torch.from_numpy(T)), floor, T

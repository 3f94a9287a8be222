"""The floor and up axis of a Scene, the scene turned z-up with the floor at z = 0, and the
record of which frame a scene was segmented in (:mod:`odinseg.geometry.gravity` does the
estimation on points)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from odinseg.data.scene import Scene
from odinseg.errors import InputError
from odinseg.geometry.gravity import (
    CONFIDENT_FLOOR_SUPPORT,
    FloorEstimate,
    estimate_floor,
    up_alignment,
)

# SceneFrame.reason when alignment was not asked for (the floor is then not estimated)
SKIPPED = "alignment not requested"
# Pixels sampled for the estimate (a regular subset of every view's valid depth).
MAX_FLOOR_PIXELS = 200_000


def floor_sample_step(depth: torch.Tensor, max_pixels: int = MAX_FLOOR_PIXELS) -> int:
    """The row and column step that leaves at most about ``max_pixels`` of the valid pixels of
    ``depth [V,H,W]`` (every view sampled on the same regular grid)."""
    valid_count = int((depth > 0).sum())
    return max(1, int(np.ceil(np.sqrt(valid_count / max_pixels))))


def scene_floor(scene: Scene, *, max_pixels: int = MAX_FLOOR_PIXELS) -> FloorEstimate:
    """Estimate the floor plane of ``scene`` from its depth maps (world frame)."""
    from odinseg.geometry.normals import pixel_normals
    from odinseg.geometry.projection import unproject

    scene = scene.to("cpu")
    step = floor_sample_step(scene.depth, max_pixels)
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


@dataclass(frozen=True)
class SceneFrame:
    """The frame a scene was segmented in, relative to the input's own (predictions.json's
    ``frame``).

    transform: [4,4] float64, input -> the frame the model ran in (``model = transform @
    input``; identity when not aligned); up: [3] the up direction in the input frame that
    oriented boxes stand on (the floor normal when aligned, else the input's +z); aligned:
    whether the scene was turned; floor: the estimate (input frame), None when it was skipped
    or failed; reason: why the scene was not aligned ("" when it was).
    """

    transform: np.ndarray
    up: np.ndarray
    aligned: bool
    floor: FloorEstimate | None
    reason: str

    @property
    def rotation(self) -> np.ndarray:
        """[3,3] the rotation of ``transform`` (input -> model axes)."""
        return self.transform[:3, :3]


def identity_frame(reason: str) -> SceneFrame:
    """The input's own frame (no alignment), +z up."""
    return SceneFrame(transform=np.eye(4), up=np.array([0.0, 0.0, 1.0]), aligned=False, floor=None, reason=reason)


def camera_heading(cam_to_world: np.ndarray, up: np.ndarray) -> np.ndarray:
    """[3] the aligned frame's +x direction: the first camera's right axis (x), or its viewing
    axis (z) when that is the more horizontal one (a camera rolled onto its side).
    cam_to_world [V,4,4] OpenCV axes; up [3]."""
    first = np.asarray(cam_to_world, dtype=np.float64)[0, :3, :3]
    right, forward = first[:, 0], first[:, 2]
    return right if abs(right @ up) <= abs(forward @ up) else forward


def choose_frame(floor: FloorEstimate | None, *, align_up: bool | None, cam_to_world: np.ndarray,
                 failure: str = "") -> SceneFrame:
    """The frame to segment in, given the floor estimate (None with ``failure``, why there is
    none) and the poses [V,4,4] (the heading, :func:`camera_heading`; so the aligned frame is
    the same for any input axes).

    align_up None: align when the estimate is confident (:attr:`FloorEstimate.confident`);
    True: align, and an InputError ``align_up: ...`` when there is no confident estimate;
    False: the input frame (the estimate is not needed: pass None).
    """
    if align_up is False:
        return identity_frame(SKIPPED)
    if floor is not None and not floor.confident:
        failure = (f"the floor plane holds {floor.support:.2%} of the sampled points, below "
                   f"{CONFIDENT_FLOOR_SUPPORT:.1%}")
    if floor is None or not floor.confident:
        if align_up:
            raise InputError(f"align_up: no confident floor to align to ({failure})")
        return SceneFrame(transform=np.eye(4), up=np.array([0.0, 0.0, 1.0]), aligned=False, floor=floor,
                          reason=failure)
    up = np.asarray(floor.up, dtype=np.float64)
    return SceneFrame(transform=up_alignment(floor, heading=camera_heading(cam_to_world, up)), up=up, aligned=True,
                      floor=floor, reason="")


def scene_frame(scene: Scene, *, align_up: bool | None) -> SceneFrame:
    """:func:`choose_frame` on the floor estimate of ``scene`` (:func:`scene_floor`; not made
    when ``align_up`` is False)."""
    if align_up is False:
        return identity_frame(SKIPPED)
    try:
        floor, failure = scene_floor(scene), ""
    except InputError as error:
        floor, failure = None, str(error)
    return choose_frame(floor, align_up=align_up, cam_to_world=scene.cam_to_world.double().cpu().numpy(),
                        failure=failure)

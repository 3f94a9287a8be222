"""Segmentation of a live RGB-D stream over a sliding window of views (embodied agents).

    stream = StreamingSegmenter(window=20)        # the shipped model; or StreamingSegmenter(segmenter, ...)
    for rgb, depth, K, pose in camera:
        stream.add_frame(rgb, depth, K, pose)
        objects = stream.instances()      # SceneInstances over the last 20 views, world frame

Memory is bounded by the window: the last ``window`` frames are kept with their per-voxel
sums (unprojection, normals and voxel pooling are done once per frame when it arrives and
reused by every later window), and older frames are dropped. ``instances()`` is cached until
the next frame. The result for a window equals ``segmenter.segment_scene`` on those views.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from dataclasses import dataclass

import torch

from odinseg.data.scene import Scene
from odinseg.errors import InputError
from odinseg.inference.api import Segmenter
from odinseg.inference.results import SceneInstances
from odinseg.inference.targets import merge_voxel_sums, view_voxel_sums


@dataclass
class _Frame:
    view: Scene  # one validated view
    voxel_sums: torch.Tensor  # [N,10], see targets.view_voxel_sums
    frame_id: int


class StreamingSegmenter:
    """3D instances over the last ``window`` frames of a stream, in world coordinates
    (``segmenter``: any :class:`Segmenter`; None loads the shipped model)."""

    def __init__(self, segmenter: Segmenter | None = None, window: int = 20) -> None:
        if int(window) < 1:
            raise InputError(f"window: expected at least 1 frame, got {window}")
        if segmenter is None:
            from odinseg.inference.api import load_model

            segmenter = load_model()
        self.segmenter = segmenter
        self.window = int(window)
        self._frames: deque[_Frame] = deque(maxlen=self.window)
        self._next_id = 0
        self._cached: SceneInstances | None = None

    @property
    def num_frames(self) -> int:
        """Frames currently in the window."""
        return len(self._frames)

    @property
    def frame_ids(self) -> list[int]:
        return [f.frame_id for f in self._frames]

    def reset(self) -> None:
        self._frames.clear()
        self._cached = None

    def add_frame(self, rgb, depth, intrinsics, cam_to_world, frame_id: int | None = None) -> None:
        """Add one frame: rgb [3,H,W] uint8, depth [H,W] metres (0 = no reading),
        intrinsics [3,3], cam_to_world [4,4] (torch or numpy). All frames share H, W."""
        def batched(x):
            return x[None] if isinstance(x, torch.Tensor) else torch.as_tensor(x)[None]

        view = Scene(rgb=batched(rgb), depth=batched(depth), intrinsics=batched(intrinsics),
                     cam_to_world=batched(cam_to_world))
        if self._frames and (view.height, view.width) != (self._frames[0].view.height,
                                                           self._frames[0].view.width):
            first = self._frames[0].view
            raise InputError(f"rgb: frame size {view.width}x{view.height} differs from the stream's "
                             f"{first.width}x{first.height}")
        frame_id = self._next_id if frame_id is None else int(frame_id)
        self._next_id = frame_id + 1
        sums = view_voxel_sums(view.depth, view.intrinsics, view.cam_to_world, view.rgb,
                               self.segmenter.config.voxel_size)
        self._frames.append(_Frame(view=view, voxel_sums=sums, frame_id=frame_id))
        self._cached = None

    def window_scene(self) -> Scene:
        """The window's views as a Scene, with its sensor cloud as target points."""
        if not self._frames:
            raise InputError("stream: no frame added yet (call add_frame first)")
        views = [f.view for f in self._frames]
        points, colors, normals = merge_voxel_sums([f.voxel_sums for f in self._frames],
                                                   self.segmenter.config.voxel_size)
        scene = Scene(rgb=torch.cat([v.rgb for v in views]), depth=torch.cat([v.depth for v in views]),
                      intrinsics=torch.cat([v.intrinsics for v in views]),
                      cam_to_world=torch.cat([v.cam_to_world for v in views]),
                      frame_ids=self.frame_ids, scene_id="stream")
        return dataclasses.replace(scene, points=points, colors=colors, normals=normals)

    def instances(self) -> SceneInstances:
        """Instances over the current window (cached until the next frame)."""
        if self._cached is None:
            self._cached = self.segmenter.segment_scene(self.window_scene())
        return self._cached

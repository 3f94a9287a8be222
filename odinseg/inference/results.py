"""What the segmenter returns: 3D instances on target points and 2D instances on an image.

Instances are kept sorted by descending score; instance ``k`` is called ``id = k + 1`` in
every written file (0 = no instance), matching the project's instance-label convention.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch

from odinseg.data.classes import LABEL_DIVISOR, ClassList
from odinseg.data.gravity import SceneFrame
from odinseg.evaluation.panoptic import (
    STUFF as STUFF_IDS,  # wall, floor, ceiling; the rest are things
)


def _first_covering(masks: torch.Tensor, scores: torch.Tensor, min_score: float) -> torch.Tensor:
    """masks: [K,N] bool, scores: [K] -> [N] int64 index of the highest-scoring mask with
    score >= min_score that covers each column, -1 where none does (ties: lower index)."""
    keep = torch.nonzero(scores >= min_score).flatten()
    if keep.numel() == 0 or masks.shape[1] == 0:
        return torch.full((masks.shape[1],), -1, dtype=torch.int64, device=masks.device)
    order = keep[torch.argsort(-scores[keep], stable=True)]
    covered = masks[order]  # [K',N]
    first = covered.to(torch.uint8).argmax(0)  # argmax returns the first maximal index
    return torch.where(covered.any(0), order[first], torch.full_like(first, -1))


@dataclass
class SceneInstances:
    """3D instances on the target points of one scene (world coordinates).

    points [M,3] float32, masks [K,M] bool, label_ids [K] int64 (dataset label ids, NYU40),
    scores [K] float32 (descending), semantic [M] int64 (label id per point), colors [M,3]
    uint8 or None, pixel_points [V,H,W] int32 (the target point each pixel of view v sees,
    -1 where it sees none: the per-frame 2D masks are ``masks[:, pixel_points[v]]``),
    frame_ids [V] (dataset frame numbers), frame_names [V] or None (the capture's frame names,
    e.g. ``00042``: the overlays' file names), instance_ids [K] int64 or None (persistent ids of a
    streaming map; None = ``k + 1``, see :meth:`ids`), frame: the frame the model ran in
    relative to the points' (:class:`odinseg.data.gravity.SceneFrame`; its ``up`` is the
    boxes' height axis), None = the points' own frame, +z up.
    """

    points: torch.Tensor
    masks: torch.Tensor
    label_ids: torch.Tensor
    scores: torch.Tensor
    semantic: torch.Tensor
    classes: ClassList
    colors: torch.Tensor | None = None
    pixel_points: torch.Tensor | None = None
    frame_ids: list[int] | None = None
    frame_names: list[str] | None = None
    scene_id: str = ""
    instance_ids: torch.Tensor | None = None
    frame: SceneFrame | None = None
    _point_instance: dict[float, torch.Tensor] = field(default_factory=dict, init=False, repr=False,
                                                       compare=False)

    @property
    def num_instances(self) -> int:
        return int(self.masks.shape[0])

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_views(self) -> int:
        return 0 if self.pixel_points is None else int(self.pixel_points.shape[0])

    def label_names(self) -> list[str]:
        return [self.classes.name_of(int(i)) for i in self.label_ids]

    def point_instance(self, min_score: float = 0.0) -> torch.Tensor:
        """[M] int64: index k of the highest-scoring instance (score >= min_score) covering
        each point, -1 for points in none (memoised: results are not meant to be mutated)."""
        key = float(min_score)
        if key not in self._point_instance:
            self._point_instance[key] = _first_covering(self.masks, self.scores, key)
        return self._point_instance[key]

    def assigned_counts(self, min_score: float = 0.0) -> torch.Tensor:
        """[K] int64: the points given to each instance when every point goes to its
        highest-scoring covering instance (score >= min_score) -- the count instances.ply, the
        viewer and the terminal show; ``masks.sum(1)`` (predictions.json's ``num_points``)
        counts the whole, possibly overlapping, mask."""
        owner = self.point_instance(min_score)
        return torch.bincount(owner[owner >= 0], minlength=self.num_instances)[: self.num_instances]

    def ids(self) -> torch.Tensor:
        """[K] int64: each instance's id in written files (``instance_ids``, else k + 1)."""
        if self.instance_ids is not None:
            return self.instance_ids
        return torch.arange(1, self.num_instances + 1, dtype=torch.int64)

    def select(self, keep: torch.Tensor, masks: torch.Tensor | None = None) -> SceneInstances:
        """The instances ``keep`` ([K] bool or indices; order kept), optionally with new
        ``masks`` [K',M] for them; points and semantic unchanged, ids carried."""
        return dataclasses.replace(
            self, masks=self.masks[keep] if masks is None else masks, label_ids=self.label_ids[keep],
            scores=self.scores[keep],
            instance_ids=None if self.instance_ids is None else self.instance_ids[keep])

    def filter(self, min_score: float) -> SceneInstances:
        """The instances scoring at least ``min_score`` (points and semantic unchanged)."""
        return self.select(self.scores >= min_score)

    def in_input_frame(self, frame: SceneFrame) -> SceneInstances:
        """These instances, computed in the frame ``frame.transform @ input``, with their points
        mapped back to the input frame (float64) and ``frame`` recorded."""
        if not frame.aligned:
            return dataclasses.replace(self, frame=frame)
        inverse = torch.from_numpy(np.linalg.inv(frame.transform))
        points = self.points.to(torch.float64) @ inverse[:3, :3].T + inverse[:3, 3]
        return dataclasses.replace(self, points=points.to(torch.float32), frame=frame)

    def deployable(self, *, score_threshold: float = 0.0, min_points: int = 0,
                   non_overlapping: bool = False) -> SceneInstances:
        """Instances for a robot rather than a benchmark: drop those scoring below
        ``score_threshold``; with ``non_overlapping`` give each point only to the
        highest-scoring remaining instance covering it (ties: the earlier one); then drop
        instances with fewer than ``min_points`` points (their points stay unassigned). The
        defaults change nothing."""
        result = self.filter(score_threshold) if score_threshold > 0 else self
        if non_overlapping and result.num_instances:
            owner = result.point_instance()
            masks = owner[None, :] == torch.arange(result.num_instances)[:, None]
            result = result.select(torch.arange(result.num_instances), masks)
        if min_points > 0:
            result = result.select(result.masks.sum(1) >= min_points)
        return result

    def panoptic(self, *, min_score: float = 0.5, min_points: int = 0,
                 stuff_ids: tuple[int, ...] = STUFF_IDS) -> torch.Tensor:
        """[M] int64 panoptic value per point: things are the instances of non-stuff classes
        scoring >= ``min_score``, made non-overlapping (the higher score keeps a shared point)
        and kept with >= ``min_points`` points; the n-th of them (descending score, n from 1)
        marks its points ``label_id * 1000 + n``. Stuff: points no thing claims whose
        semantic label is in ``stuff_ids`` get ``label_id * 1000``. Everything else 0 (void)."""
        stuff = torch.tensor(stuff_ids, dtype=torch.int64)
        things = self.select(~torch.isin(self.label_ids, stuff))
        things = things.deployable(score_threshold=min_score, min_points=min_points,
                                   non_overlapping=True)
        things = things.select(things.masks.any(1)) if things.num_instances else things
        if things.num_instances >= LABEL_DIVISOR:
            raise ValueError(f"panoptic: {things.num_instances} things do not fit the label * "
                             f"{LABEL_DIVISOR} + instance encoding (raise min_score)")
        out = torch.where(torch.isin(self.semantic, stuff), self.semantic * LABEL_DIVISOR, 0)
        if things.num_instances == 0:
            return out
        owner = things.point_instance()
        value = things.label_ids[owner.clamp_min(0)] * LABEL_DIVISOR + owner + 1
        return torch.where(owner >= 0, value, out)

    def centroids(self) -> torch.Tensor:
        """[K,3] float32 mean point of each instance (NaN for an empty mask)."""
        counts = self.masks.sum(1, keepdim=True).to(torch.float64)
        sums = self.masks.to(torch.float64) @ self.points.to(torch.float64)
        return torch.where(counts > 0, sums / counts.clamp_min(1), float("nan")).to(torch.float32)

    def _up_rotation(self) -> np.ndarray | None:
        """[3,3] float64 rotation that turns the up direction into +z (None: up is already +z)."""
        return self.frame.rotation if self.frame is not None and self.frame.aligned else None

    def oriented_boxes(self) -> torch.Tensor:
        """[K,7] float32 boxes standing on the up direction (``frame.up``, else +z): the centre
        (cx, cy, cz) in the points' frame, (length, width, height) with the height measured
        along up, and yaw, the angle of the length axis about up (radians in (-pi/2, pi/2],
        from the +x axis of the model's frame ``frame.transform @ points``; :func:`odinseg.
        geometry.boxes.oriented_box` there). :meth:`box_axes` gives the axes in the points'
        frame. NaN for an empty mask."""
        from odinseg.geometry.boxes import oriented_box

        rotation = self._up_rotation()
        out = torch.full((self.num_instances, 7), float("nan"), dtype=torch.float32)
        for k in range(self.num_instances):
            inside = self.points[self.masks[k]].numpy()
            if inside.shape[0] == 0:
                continue
            if rotation is None:
                out[k] = torch.as_tensor(oriented_box(inside), dtype=torch.float32)
                continue
            box = np.array(oriented_box(inside.astype(np.float64) @ rotation.T))
            box[:3] = rotation.T @ box[:3]  # the centre back in the points' frame
            out[k] = torch.from_numpy(box).to(torch.float32)
        return out

    def box_axes(self, boxes: torch.Tensor | None = None) -> torch.Tensor:
        """[K,3,3] float32: rows are the length, width and height directions of each oriented
        box (:meth:`oriented_boxes`, or ``boxes [K,7]`` from it) in the points' frame."""
        boxes = self.oriented_boxes() if boxes is None else boxes
        yaw = boxes[:, 6].to(torch.float64)
        cos, sin, zero = torch.cos(yaw), torch.sin(yaw), torch.zeros_like(yaw)
        axes = torch.stack([torch.stack([cos, sin, zero], -1), torch.stack([-sin, cos, zero], -1),
                            torch.stack([zero, zero, torch.ones_like(yaw)], -1)], 1)  # [K,3,3] model frame
        rotation = self._up_rotation()
        if rotation is not None:
            axes = axes @ torch.from_numpy(rotation)  # row vectors: v_points = R^T v_model
        return torch.where(torch.isnan(yaw)[:, None, None], float("nan"), axes).to(torch.float32)

    def boxes(self) -> torch.Tensor:
        """[K,6] float32 axis-aligned boxes (min xyz, max xyz) of each instance's points
        (NaN for an empty mask)."""
        out = torch.full((self.num_instances, 6), float("nan"), dtype=torch.float32)
        for k in range(self.num_instances):
            inside = self.points[self.masks[k]]
            if inside.shape[0]:
                out[k, :3] = inside.amin(0)
                out[k, 3:] = inside.amax(0)
        return out

    def frame_masks(self, view: int) -> torch.Tensor:
        """[K,H,W] bool: the instance masks seen in view ``view`` (by projection)."""
        pixel = self._pixel_points(view)
        seen = pixel >= 0
        masks = self.masks[:, pixel.clamp_min(0)]  # [K,H,W]
        return masks & seen

    def frame_instance_map(self, view: int, min_score: float = 0.0) -> torch.Tensor:
        """[H,W] int64: index of the instance each pixel of view ``view`` shows, -1 none."""
        pixel = self._pixel_points(view)
        per_point = self.point_instance(min_score)
        return torch.where(pixel >= 0, per_point[pixel.clamp_min(0)], -1)

    def frame_semantic(self, view: int) -> torch.Tensor:
        """[H,W] int64: the label id each pixel of view ``view`` shows (0 = none)."""
        pixel = self._pixel_points(view)
        return torch.where(pixel >= 0, self.semantic[pixel.clamp_min(0)], 0)

    def _pixel_points(self, view: int) -> torch.Tensor:
        if self.pixel_points is None:
            raise ValueError("these scene instances carry no per-frame pixel mapping")
        return self.pixel_points[view]


@dataclass
class ImageInstances:
    """2D instances on one image: masks [K,H,W] bool, label_ids [K] int64, scores [K] float32
    (descending), semantic [H,W] int64 (label ids), rgb [3,H,W] uint8 (the input image)."""

    masks: torch.Tensor
    label_ids: torch.Tensor
    scores: torch.Tensor
    semantic: torch.Tensor
    classes: ClassList
    rgb: torch.Tensor | None = None

    @property
    def num_instances(self) -> int:
        return int(self.masks.shape[0])

    def label_names(self) -> list[str]:
        return [self.classes.name_of(int(i)) for i in self.label_ids]

    def filter(self, min_score: float) -> ImageInstances:
        keep = self.scores >= min_score
        return dataclasses.replace(self, masks=self.masks[keep], label_ids=self.label_ids[keep],
                                   scores=self.scores[keep])

    def instance_map(self, min_score: float = 0.0) -> torch.Tensor:
        """[H,W] int64: index of the highest-scoring instance covering each pixel, -1 none."""
        height, width = self.masks.shape[1:]
        flat = _first_covering(self.masks.reshape(self.num_instances, -1), self.scores, min_score)
        return flat.reshape(height, width)

    def boxes(self) -> torch.Tensor:
        """[K,4] float32 pixel boxes (x0, y0, x1, y1), inclusive extremes; NaN when empty."""
        out = torch.full((self.num_instances, 4), float("nan"), dtype=torch.float32)
        for k in range(self.num_instances):
            rows = torch.nonzero(self.masks[k].any(1)).flatten()
            cols = torch.nonzero(self.masks[k].any(0)).flatten()
            if rows.numel():
                out[k] = torch.tensor([cols[0], rows[0], cols[-1], rows[-1]], dtype=torch.float32)
        return out

"""An analytic furnished room for streaming tests: depth by exact ray casting against the room
box and axis-aligned object boxes, ground truth by point-in-box, and an oracle segmenter that
returns the ground-truth instances of whatever target points it is given (in a shuffled order,
so the map must match instances by overlap, not by position in the list)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import torch

from odinseg.data.classes import scannet20

ROOM = np.array([[0.0, 0.0, 0.0], [5.0, 4.0, 2.6]])
# (label id, min corner, max corner): a table, two touching chairs, a cabinet, a sofa
OBJECTS = [
    (7, (3.5, 2.6, 0.0), (4.3, 3.4, 0.76)),
    (5, (1.2, 1.7, 0.0), (1.7, 2.2, 0.9)),
    (5, (1.2, 2.2, 0.0), (1.7, 2.7, 0.9)),
    (3, (4.3, 0.2, 0.0), (4.9, 1.4, 1.1)),
    (6, (0.2, 0.3, 0.0), (2.0, 1.1, 0.8)),
]
BOX_MARGIN = 0.03  # a point within this of a box belongs to it


def look_at(eye, target) -> np.ndarray:
    forward = np.asarray(target, float) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, np.cross(forward, right), forward], 1)
    pose[:3, 3] = eye
    return pose


def intrinsics(hw) -> np.ndarray:
    height, width = hw
    return np.array([[width * 0.9, 0, (width - 1) / 2], [0, width * 0.9, (height - 1) / 2], [0, 0, 1]])


def render(pose: np.ndarray, hw) -> np.ndarray:
    """Depth [H,W] (camera z) seen from pose: nearest hit of the room's inside or an object."""
    height, width = hw
    K = intrinsics(hw)
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((height, width))], -1)
    d = rays @ pose[:3, :3].T  # world step per unit camera depth
    eye = pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t = np.where(np.abs(d) > 1e-12, (np.where(d > 0, ROOM[1], ROOM[0]) - eye) * inv, np.inf)
        depth = t.min(-1)
        for _, low, high in OBJECTS:
            t1, t2 = (np.array(low) - eye) * inv, (np.array(high) - eye) * inv
            near = np.minimum(t1, t2).max(-1)
            far = np.maximum(t1, t2).min(-1)
            hit = (near <= far) & (near > 0)
            depth = np.where(hit & (near < depth), near, depth)
    return depth


def trajectory(num_frames: int, frames_per_loop: int = 40) -> list[np.ndarray]:
    """A loop around the room centre looking outwards-and-down, walked round repeatedly."""
    poses = []
    for i in range(num_frames):
        angle = 2 * math.pi * i / frames_per_loop
        eye = np.array([2.5 + 0.6 * math.cos(angle), 2.0 + 0.5 * math.sin(angle), 1.6])
        target = np.array([2.5 + 2.0 * math.cos(angle + 0.6), 2.0 + 1.6 * math.sin(angle + 0.6), 0.3])
        poses.append(look_at(eye, target))
    return poses


def frames(num_frames: int, hw=(60, 80), frames_per_loop: int = 40, seed: int = 0):
    """Yields (rgb [3,H,W] uint8, depth [H,W] float32, K [3,3], pose [4,4]) numpy frames."""
    rng = np.random.default_rng(seed)
    K = intrinsics(hw)
    for pose in trajectory(num_frames, frames_per_loop):
        rgb = rng.integers(0, 256, (3, *hw), dtype=np.uint8)
        yield rgb, render(pose, hw).astype(np.float32), K.astype(np.float32), pose.astype(np.float32)


def ground_truth(points) -> np.ndarray:
    """GT values (label * 1000 + instance) of points [M,3]: objects by point-in-box (margin),
    floor (z < margin) 2001, other room points wall 1002."""
    p = np.asarray(points, dtype=np.float64)
    gt = np.where(p[:, 2] < BOX_MARGIN, 2 * 1000 + 1, 1 * 1000 + 2)
    for k, (label, low, high) in enumerate(OBJECTS):
        inside = np.all((p >= np.array(low) - BOX_MARGIN) & (p <= np.array(high) + BOX_MARGIN), 1)
        gt = np.where(inside, label * 1000 + k + 3, gt)
    return gt


class OracleSegmenter:
    """Duck-types the parts of ``Segmenter`` the stream uses; every pass returns the GT objects
    on its target points (score 0.9, shuffled), semantic scores one-hot of the GT label."""

    def __init__(self, seed: int = 0, min_points: int = 1) -> None:
        self.classes = scannet20()
        self.config = SimpleNamespace(voxel_size=0.02)
        self.rng = np.random.default_rng(seed)
        self.min_points = min_points
        self.passes = []

    def prepare_targets(self, scene):
        return scene

    def _model_views(self, scene):
        return scene

    def _label_ids(self, model_classes):
        return torch.tensor(self.classes.ids, dtype=torch.int64)[model_classes]

    def _run_pass(self, scene):
        gt = ground_truth(scene.points.numpy())
        values = [v for v in np.unique(gt) if v // 1000 in self.classes.instance_ids
                  and (gt == v).sum() >= self.min_points]
        self.rng.shuffle(values)
        masks = torch.from_numpy(np.stack([gt == v for v in values]) if values
                                 else np.zeros((0, gt.shape[0]), bool))
        classes = torch.tensor([self.classes.ids.index(v // 1000) for v in values], dtype=torch.int64)
        scores = torch.full((len(values),), 0.9)
        semantic = torch.zeros(len(self.classes), gt.shape[0])
        semantic[torch.tensor([self.classes.ids.index(v // 1000) for v in gt]), torch.arange(gt.shape[0])] = 1
        self.passes.append(scene.num_views)
        return masks, classes, scores, semantic


class NoisyOracleSegmenter(OracleSegmenter):
    """The oracle's objects with noise, so that every branch of the map's bookkeeping runs: each
    mask loses a random share of its points, an object is sometimes missed, a spurious blob of
    nearby points sometimes appears, and scores are random in [0.05, 1)."""

    def _run_pass(self, scene):
        masks, classes, scores, semantic = super()._run_pass(scene)
        rng = self.rng
        keep = rng.random(masks.shape[0]) > 0.15  # missed objects
        masks = masks[torch.from_numpy(keep)] & torch.from_numpy(rng.random((int(keep.sum()), masks.shape[1])) > 0.2)
        classes = classes[torch.from_numpy(keep)]
        if rng.random() < 0.5 and scene.points.shape[0]:
            centre = scene.points[rng.integers(scene.points.shape[0])]
            blob = (scene.points - centre).norm(dim=1) < 0.4
            masks = torch.cat([masks, blob[None]])
            classes = torch.cat([classes, torch.tensor([int(rng.integers(2, len(self.classes)))])])
        scores = torch.from_numpy(rng.uniform(0.05, 1.0, masks.shape[0])).float()
        return masks, classes, scores, semantic * torch.from_numpy(rng.random(semantic.shape)).float()

"""Test scaffolding for the training tests: a tiny analytic scene and a stand-in model.

The scene is a 2 m x 2 m floor (z = 0) split into labelled rectangles, seen by cameras looking
straight down from 1.5 m, so depth, labels and mesh ground truth are exact. The stand-in model
is a small nn.Module with the ODINOutput interface (class_logits, mask_logits, point_to_token)
that exercises the training machinery without the real ODIN.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from odinseg.data.classes import scannet20
from odinseg.data.scene import Scene

HEIGHT_M = 1.5
FX = 30.0
# (x0, x1, y0, y1, nyu40 id) of the floor's labelled rectangles; the rest is floor (id 2)
REGIONS = ((0.2, 0.8, 0.2, 0.7, 5), (1.0, 1.6, 0.3, 0.9, 7), (0.3, 0.9, 1.1, 1.7, 5), (1.2, 1.8, 1.2, 1.8, 3))


def region_labels(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(semantic, instance) of floor points [N,2]: regions are instances 2.., the floor is 1."""
    semantic = np.full(len(xy), 2, dtype=np.int64)
    instance = np.ones(len(xy), dtype=np.int64)
    inside = (xy[:, 0] >= 0) & (xy[:, 0] <= 2) & (xy[:, 1] >= 0) & (xy[:, 1] <= 2)
    for k, (x0, x1, y0, y1, label) in enumerate(REGIONS):
        hit = (xy[:, 0] >= x0) & (xy[:, 0] < x1) & (xy[:, 1] >= y0) & (xy[:, 1] < y1)
        semantic[hit] = label
        instance[hit] = k + 2
    semantic[~inside] = 0
    instance[~inside] = 0
    return semantic, instance


def region_colors(semantic: np.ndarray, instance: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(7)
    palette = rng.integers(30, 225, size=(64, 3))
    return palette[(semantic * 7 + instance) % 64].astype(np.uint8)


def top_down_pose(x: float, y: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera x -> +x, y -> -y, z (forward) -> -z
    pose[:3, 3] = (x, y, HEIGHT_M)
    return pose


def make_floor_scene(seed: int = 0, num_views: int = 8, hw: tuple[int, int] = (32, 40)) -> Scene:
    rng = np.random.default_rng(seed)
    height, width = hw
    K = np.array([[FX, 0, (width - 1) / 2], [0, FX, (height - 1) / 2], [0, 0, 1]])
    poses, rgb, semantic, instance = [], [], [], []
    v, u = np.mgrid[0:height, 0:width]
    for i in range(num_views):
        t = i / max(num_views - 1, 1)
        cx, cy = 0.5 + t + rng.uniform(-0.05, 0.05), 0.6 + 0.8 * t
        pose = top_down_pose(cx, cy)
        world_x = cx + (u - K[0, 2]) * HEIGHT_M / FX
        world_y = cy - (v - K[1, 2]) * HEIGHT_M / FX
        sem, inst = region_labels(np.stack([world_x.ravel(), world_y.ravel()], 1))
        rgb.append(region_colors(sem, inst).reshape(height, width, 3))
        semantic.append(sem.reshape(height, width))
        instance.append(inst.reshape(height, width))
        poses.append(pose)
    grid = np.arange(0.0, 2.0, 0.04) + 0.02
    xs, ys = np.meshgrid(grid, grid, indexing="ij")
    points = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], 1)
    sem_points, inst_points = region_labels(points[:, :2])
    cells = np.floor(points[:, 0] / 0.2) * 10 + np.floor(points[:, 1] / 0.2)
    segments = (cells * 100 + inst_points).astype(np.int64)  # 20 cm cells split by instance
    return Scene(
        rgb=torch.from_numpy(np.stack(rgb)).permute(0, 3, 1, 2).contiguous(),
        depth=torch.full((num_views, height, width), HEIGHT_M),
        intrinsics=torch.from_numpy(np.repeat(K[None], num_views, 0)).float(),
        cam_to_world=torch.from_numpy(np.stack(poses)).float(),
        semantic=torch.from_numpy(np.stack(semantic)),
        instance=torch.from_numpy(np.stack(instance)),
        points=torch.from_numpy(points).float(),
        colors=torch.from_numpy(region_colors(sem_points, inst_points)),
        normals=torch.tensor([[0.0, 0.0, 1.0]]).repeat(len(points), 1),
        segments=torch.from_numpy(segments),
        semantic_points=torch.from_numpy(sem_points),
        instance_points=torch.from_numpy(inst_points),
        scene_id=f"floor{seed:02d}",
        classes=scannet20(),
        frame_ids=list(range(num_views)),
    )


def write_dataset(root: Path, num_train: int = 2, num_val: int = 1, **scene_kwargs) -> Path:
    from odinseg.data.scannet import write_label_tsv, write_scannet_scene

    root.mkdir(parents=True, exist_ok=True)
    write_label_tsv(root / "scannetv2-labels.combined.tsv", scannet20())
    names = {"train": [], "val": []}
    for i in range(num_train + num_val):
        split = "train" if i < num_train else "val"
        scene = make_floor_scene(seed=i, **scene_kwargs)
        write_scannet_scene(scene, root / scene.scene_id)
        names[split].append(scene.scene_id)
    for split, scenes in names.items():
        (root / f"{split}.txt").write_text("".join(f"{n}\n" for n in scenes))
    return root


@dataclass
class StandInOutput:
    class_logits: torch.Tensor
    mask_logits: object
    point_to_token: list | None = None
    padded_hw: tuple[int, int] | None = None


class StandIn(nn.Module):
    """A tiny model with ODIN's output interface: queries read a global image feature (the
    "backbone") and score segment tokens from Fourier features of their points."""

    def __init__(self, num_classes: int = 20, queries: int = 6, dim: int = 16, layers: int = 2):
        super().__init__()
        self.backbone = nn.Sequential(nn.Conv2d(3, dim, 3, stride=4, padding=1), nn.GroupNorm(4, dim), nn.ReLU())
        self.query_feat = nn.Embedding(queries, dim)
        self.point_mlp = nn.Sequential(nn.Linear(12, dim), nn.LayerNorm(dim), nn.ReLU(), nn.Linear(dim, dim))
        self.heads = nn.ModuleList(nn.Linear(dim, dim) for _ in range(layers))
        self.class_head = nn.Linear(dim, num_classes + 1)
        self.register_buffer("freqs", torch.tensor([1.0, 3.0]))

    def _image_feats(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.backbone(rgb.float() / 255.0 - 0.5)  # [N,d,h,w]

    def forward(self, batch):
        feats = self._image_feats(batch.rgb)
        if not hasattr(batch, "points"):  # 2D mode
            queries = self.query_feat.weight[None] + feats.mean((2, 3))[:, None]  # [B,Q,d]
            class_logits, masks = [], []
            for head in self.heads:
                queries = queries + torch.tanh(head(queries))
                class_logits.append(self.class_head(queries))
                masks.append(torch.einsum("bqd,bdhw->bqhw", queries, feats))
            return StandInOutput(torch.stack(class_logits), torch.stack(masks),
                                 padded_hw=(4 * feats.shape[2], 4 * feats.shape[3]))
        class_logits, mask_logits, point_to_token = [], [], []
        for b in range(batch.num_scenes):
            views = batch.views_of(b)
            rows = batch.points_of(b)
            xyz = batch.points[rows]
            angles = (xyz - xyz.mean(0))[:, :, None] * self.freqs  # [M,3,2]
            point_feats = self.point_mlp(torch.cat([angles.sin(), angles.cos()], -1).flatten(1))
            tokens, inverse = torch.unique(batch.segments[rows], return_inverse=True)
            token_feats = torch.zeros(len(tokens), point_feats.shape[1], device=xyz.device).index_add(
                0, inverse, point_feats) / torch.bincount(inverse).clamp_min(1)[:, None].float()
            queries = self.query_feat.weight + feats[views].mean((0, 2, 3))
            layer_classes, layer_masks = [], []
            for head in self.heads:
                queries = queries + torch.tanh(head(queries))
                layer_classes.append(self.class_head(queries))
                layer_masks.append(queries @ token_feats.T)
            class_logits.append(torch.stack(layer_classes))
            mask_logits.append(torch.stack(layer_masks))  # [L,Q,T]
            point_to_token.append(inverse)
        return StandInOutput(torch.stack(class_logits, 1), mask_logits, point_to_token)


def build_stand_in(config, classes):
    """A ModelBuilder for odinseg.train.loop.train."""
    model = StandIn(num_classes=len(classes))
    return model, {"stand_in": True, "num_classes": len(classes)}

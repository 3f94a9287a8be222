"""Sensor-to-target transfer: from the sensor feature cloud to the points masks are predicted on.

Target points (mesh vertices, or the sensor cloud itself when none are given) are voxelized at
2 cm in the internal frame; every target voxel reads, by inverse-distance kNN (k = 8):
- the final 3D pixel-decoder features (the stride-8 voxel cloud), and
- the stride-4 skip (res2 unprojected at stride 4, pooled per 2 cm sensor voxel),
which the pixel decoder's ``forward_output`` fuses into the mask features (ODIN's stride-4
level, computed directly on the targets). With segments, each target voxel takes the smallest
segment id of its vertices and the mask features are mean-pooled per segment: a scene's
tokens are then its segments, else its target voxels. ``point_to_token`` maps every target
point to its token.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from odinseg.errors import InputError
from odinseg.geometry import interpolate_idw, knn, scatter_mean, segment_mean, unproject, voxelize
from odinseg.model.batch import SceneBatch
from odinseg.model.fusion import VoxelLevel


@dataclass
class TargetConfig:
    """voxel_size: target voxel side in metres; k: IDW neighbours of the transfer."""

    voxel_size: float = 0.02
    k: int = 8


@dataclass
class TargetTokens:
    """The mask tokens of a scene batch.

    ``voxel_xyz [sum Tv_b,3]`` target-voxel centres (internal frame) with ``voxel_offsets
    [B+1]``; per scene b: ``point_to_voxel[b] [M_b]``, ``voxel_to_token[b] [Tv_b]``,
    ``point_to_token[b] [M_b]`` (scene-local indices) and ``num_tokens[b]``. ``from_sensor``:
    the targets are the stride-4 sensor voxels themselves (no points were given);
    ``segmented``: tokens are segments (else one token per target voxel).
    """

    voxel_xyz: torch.Tensor
    voxel_offsets: torch.Tensor
    point_to_voxel: list[torch.Tensor]
    voxel_to_token: list[torch.Tensor]
    point_to_token: list[torch.Tensor]
    num_tokens: list[int]
    from_sensor: bool
    segmented: bool


def voxel_segments(segments: torch.Tensor, point_to_voxel: torch.Tensor, num_voxels: int) -> torch.Tensor:
    """Segment id of each voxel: the smallest id among its points. [M], [M] -> [num_voxels]."""
    init = torch.full((num_voxels,), torch.iinfo(torch.int64).max, dtype=torch.int64, device=segments.device)
    return init.scatter_reduce(0, point_to_voxel, segments, reduce="amin", include_self=True)


def build_targets(
    sensor: VoxelLevel,
    *,
    points: torch.Tensor | None,
    point_offsets: torch.Tensor | None,
    segments: torch.Tensor | None,
    voxel_size: float,
    dtype: torch.dtype,
) -> TargetTokens:
    """Target voxels and tokens of every scene.

    sensor: the stride-4 level (used as the targets when ``points`` is None; its voxel size
    must then be ``voxel_size``); points: [M,3] internal frame with point_offsets [B+1];
    segments: [M] ids or None.
    """
    device = sensor.voxel_xyz.device
    if points is None:
        bounds = sensor.voxel_offsets.tolist()
        local = [torch.arange(end - start, device=device) for start, end in zip(bounds, bounds[1:])]
        return TargetTokens(voxel_xyz=sensor.voxel_xyz, voxel_offsets=sensor.voxel_offsets,
                            point_to_voxel=local, voxel_to_token=local, point_to_token=local,
                            num_tokens=[r.numel() for r in local], from_sensor=True, segmented=False)
    centres, counts = [], [0]
    point_to_voxel, voxel_to_token, point_to_token, num_tokens = [], [], [], []
    bounds = point_offsets.tolist()
    for start, end in zip(bounds, bounds[1:]):
        scene_points = points[start:end].to(torch.float64)
        index, num = voxelize(scene_points, voxel_size)
        centres.append(scatter_mean(scene_points, index, num).to(dtype))
        counts.append(num)
        point_to_voxel.append(index)
        if segments is None:
            to_token = torch.arange(num, device=device)
        else:
            ids = voxel_segments(segments[start:end], index, num)
            to_token = torch.unique(ids, sorted=True, return_inverse=True)[1]
        voxel_to_token.append(to_token)
        point_to_token.append(to_token[index])
        num_tokens.append(int(to_token.max()) + 1)
    return TargetTokens(voxel_xyz=torch.cat(centres),
                        voxel_offsets=torch.tensor(counts, device=device).cumsum(0),
                        point_to_voxel=point_to_voxel, voxel_to_token=voxel_to_token,
                        point_to_token=point_to_token, num_tokens=num_tokens, from_sensor=False,
                        segmented=segments is not None)


def transfer_to_targets(
    targets: TargetTokens,
    source: VoxelLevel,
    source_feats: torch.Tensor,
    k: int,
) -> torch.Tensor:
    """Features of every target voxel [sum Tv_b,C] from a voxel cloud ``source`` with
    per-voxel ``source_feats [N,C]`` by IDW kNN under the source's ``knn_rule``; identity
    when the targets are ``source``."""
    if targets.from_sensor and source.voxel_xyz is targets.voxel_xyz:
        return source_feats
    if source.num_voxels == 0:  # no reading at this stride in the whole batch: nothing to read
        return source_feats.new_zeros(targets.voxel_xyz.shape[0], source_feats.shape[1])
    return interpolate_idw(source.voxel_xyz, source_feats, targets.voxel_xyz, k,
                           src_offsets=source.voxel_offsets, dst_offsets=targets.voxel_offsets,
                           rule=source.knn_rule)


def pool_tokens(targets: TargetTokens, voxel_feats: torch.Tensor) -> list[torch.Tensor]:
    """Per-scene token features [T_b,C]: the voxel features, mean-pooled per segment."""
    # split, not slices: its backward is one concatenation, not a zero-filled copy per scene
    scenes = list(voxel_feats.split(targets.voxel_offsets.diff().tolist()))
    if not targets.segmented:
        return scenes
    return [segment_mean(scene, to_token)[0] for scene, to_token in zip(scenes, targets.voxel_to_token)]


def points_near_views(batch: SceneBatch, radius: float = 0.03, stride: int = 4) -> torch.Tensor:
    """Which target points lie within ``radius`` metres of a valid stride-``stride`` sensor
    point of their scene's views: bool [M] (ODIN trains only on these target points)."""
    if batch.points is None:
        raise InputError("points: points_near_views needs a batch with target points")
    xyz, valid = unproject(batch.depth, batch.intrinsics, batch.cam_to_world, stride=stride)
    near = []
    for b in range(batch.num_scenes):
        sensor = xyz[batch.views_of(b)][valid[batch.views_of(b)]]
        scene_points = batch.points[batch.points_of(b)]
        distances = knn(scene_points.to(sensor.dtype), sensor, 1)[0][:, 0]
        near.append(distances <= radius)
    return torch.cat(near)

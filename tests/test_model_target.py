"""Sensor-to-target transfer: target voxels, segment tokens, pooling, near-view selection."""

from __future__ import annotations

import torch

from odinseg.model.batch import SceneBatch
from odinseg.model.fusion import build_voxel_level
from odinseg.model.target import build_targets, points_near_views, pool_tokens, voxel_segments


def _sensor_level():
    gen = torch.Generator().manual_seed(0)
    xyz = torch.rand(2, 3, 3, 3, generator=gen, dtype=torch.float64) * 0.1
    return build_voxel_level(xyz, torch.ones(2, 3, 3, dtype=torch.bool), torch.tensor([0, 1, 2]),
                             stride=4, voxel_size=0.02, dtype=torch.float32)


def test_voxel_segments_take_the_smallest_id():
    segments = torch.tensor([7, 3, 9, 9, -2, 5])
    point_to_voxel = torch.tensor([0, 0, 1, 2, 2, 1])
    assert voxel_segments(segments, point_to_voxel, 3).tolist() == [3, 5, -2]


def test_targets_with_segments_match_brute_force():
    gen = torch.Generator().manual_seed(1)
    points = torch.rand(60, 3, generator=gen, dtype=torch.float64) * 0.08
    segments = torch.randint(0, 6, (60,), generator=gen)
    offsets = torch.tensor([0, 25, 60])
    targets = build_targets(_sensor_level(), points=points, point_offsets=offsets, segments=segments,
                            voxel_size=0.02, dtype=torch.float64)
    assert targets.segmented and not targets.from_sensor
    for b, (s, e) in enumerate([(0, 25), (25, 60)]):
        keys = [tuple(torch.round(p / 0.02).long().tolist()) for p in points[s:e]]
        voxel_ids = sorted(set(keys))
        smallest = {key: min(int(segments[s + i]) for i, k in enumerate(keys) if k == key) for key in voxel_ids}
        token_ids = sorted(set(smallest.values()))
        p2v, p2t = targets.point_to_voxel[b], targets.point_to_token[b]
        for i, key in enumerate(keys):
            assert int(p2v[i]) == voxel_ids.index(key)
            assert int(p2t[i]) == token_ids.index(smallest[key])
        assert targets.num_tokens[b] == len(token_ids)
        centres = targets.voxel_xyz[targets.voxel_offsets[b]:targets.voxel_offsets[b + 1]]
        for v, key in enumerate(voxel_ids):
            members = points[s:e][[k == key for k in keys]]
            torch.testing.assert_close(centres[v], members.mean(0))
    feats = torch.randn(targets.voxel_xyz.shape[0], 4, dtype=torch.float64)
    pooled = pool_tokens(targets, feats)
    for b in range(2):
        scene = feats[targets.voxel_offsets[b]:targets.voxel_offsets[b + 1]]
        for t in range(targets.num_tokens[b]):
            torch.testing.assert_close(pooled[b][t], scene[targets.voxel_to_token[b] == t].mean(0))


def test_targets_without_points_are_the_sensor_voxels():
    level = _sensor_level()
    targets = build_targets(level, points=None, point_offsets=None, segments=None, voxel_size=0.02,
                            dtype=torch.float32)
    assert targets.from_sensor and targets.voxel_xyz is level.voxel_xyz
    assert targets.num_tokens == level.voxel_offsets.diff().tolist()
    feats = torch.randn(level.num_voxels, 3)
    assert torch.equal(torch.cat(pool_tokens(targets, feats)), feats)


def test_points_near_views():
    depth = torch.ones(2, 8, 8)
    K = torch.tensor([[8.0, 0, 3.5], [0, 8.0, 3.5], [0, 0, 1]]).expand(2, 3, 3).clone()
    pose = torch.eye(4).repeat(2, 1, 1)
    pose[1, 0, 3] = 10.0  # scene 1 is far away
    points = torch.tensor([[-3.5 / 8, -3.5 / 8, 1.0], [-3.5 / 8, -3.5 / 8, 1.02], [5.0, 5.0, 1.0],
                           [10 - 3.5 / 8, -3.5 / 8, 1.0], [-3.5 / 8, -3.5 / 8, 1.0]])
    batch = SceneBatch(torch.zeros(2, 3, 8, 8, dtype=torch.uint8), depth, K, pose, torch.tensor([0, 1, 2]),
                       points, torch.tensor([0, 3, 5]))
    # the last point is near scene 0's cameras but belongs to scene 1
    assert points_near_views(batch).tolist() == [True, True, False, True, False]

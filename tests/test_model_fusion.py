"""3D cross-view fusion against plain per-token references, voxel levels, position encodings."""

from __future__ import annotations

import math

import pytest
import torch
from torch.nn import functional as F

from odinseg.errors import InputError
from odinseg.model.fusion import (
    KNN_ATTENTION,
    CrossViewAttention,
    CrossViewFusion,
    build_voxel_level,
    frame_origins,
    knn_attention_factorized,
    knn_attention_gathered,
    knn_attention_reference,
)
from odinseg.model.position import XYZPositionEncoding, sine_position_2d


def _random_attention_inputs(n=37, d=16, k=5, seed=0, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    query = torch.randn(n, d, generator=gen, dtype=dtype)
    feats = torch.randn(n, d, generator=gen, dtype=dtype)
    neighbors = torch.randint(0, n, (n, k), generator=gen)
    neighbors[:, 0] = torch.arange(n)
    neighbors[::3, -2:] = -1  # missing neighbours
    pos = [torch.randn(n, k, d, generator=gen, dtype=dtype), torch.randn(d, d, generator=gen, dtype=dtype) * 0.3,
           torch.randn(d, generator=gen, dtype=dtype)]
    weights = [torch.randn(3 * d, d, generator=gen, dtype=dtype) * 0.3, torch.randn(3 * d, generator=gen, dtype=dtype),
               torch.randn(d, d, generator=gen, dtype=dtype) * 0.3, torch.randn(d, generator=gen, dtype=dtype)]
    return query, feats, neighbors, pos, weights


def test_factorized_knn_attention_matches_reference():
    query, feats, neighbors, pos, weights = _random_attention_inputs()
    ref = knn_attention_reference(query, feats, neighbors, *pos, *weights, heads=4)
    for chunk in (7, 1000):
        fast = knn_attention_factorized(query, feats, neighbors, *pos, *weights, heads=4, chunk=chunk)
        torch.testing.assert_close(fast, ref, atol=1e-10, rtol=1e-10)
    assert set(KNN_ATTENTION) == {"gathered", "factorized", "reference"}


def test_gathered_knn_attention_matches_reference_with_gradients():
    inputs = _random_attention_inputs()
    query, feats, neighbors, pos, weights = inputs
    leaves = [t.clone().requires_grad_() for t in (query, feats, *pos, *weights)]
    results = []
    for impl in (knn_attention_reference, knn_attention_gathered):
        for leaf in leaves:
            leaf.grad = None
        out = impl(leaves[0], leaves[1], neighbors, *leaves[2:5], *leaves[5:], heads=4)
        out.backward(torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out))
        results.append([out.detach()] + [torch.zeros_like(t) if t.grad is None else t.grad.clone()
                                         for t in leaves])
    for fast, ref in zip(*results[::-1]):
        torch.testing.assert_close(fast, ref, atol=1e-10, rtol=1e-10)


def _plain_layer(layer, x, neighbors, key_pos, query_pos, heads):
    """One CrossViewLayer, token by token, in plain tensor arithmetic."""
    d = x.shape[1]
    hd = d // heads
    attn = layer.attn
    wq, wk, wv = attn.in_proj_weight.chunk(3)
    bq, bk, bv = attn.in_proj_bias.chunk(3)

    def ln(v, norm):
        return (v - v.mean()) / torch.sqrt(v.var(unbiased=False) + norm.eps) * norm.weight + norm.bias

    out = []
    for i in range(x.shape[0]):
        q = wq @ (ln(x[i], layer.norm) + query_pos) + bq
        js = [j for j in neighbors[i].tolist() if j >= 0]
        slots = [s for s, j in enumerate(neighbors[i].tolist()) if j >= 0]
        heads_out = []
        for h in range(heads):
            sl = slice(h * hd, (h + 1) * hd)
            scores = torch.stack([(q[sl] * (wk @ (x[j] + key_pos[i, s]) + bk)[sl]).sum() / math.sqrt(hd)
                                  for j, s in zip(js, slots)])
            p = torch.exp(scores - scores.max())
            p = p / p.sum()
            heads_out.append(sum(p[t] * (wv @ x[j] + bv)[sl] for t, j in enumerate(js)))
        y = x[i] + attn.out_proj.weight @ torch.cat(heads_out) + attn.out_proj.bias
        ffn = layer.ffn
        y = y + ffn.linear2.weight @ torch.relu(ffn.linear1.weight @ ln(y, ffn.norm) + ffn.linear1.bias) + ffn.linear2.bias
        out.append(ln(y, layer.norm_out))
    return torch.stack(out)


def test_cross_view_attention_matches_per_token_reference():
    torch.manual_seed(0)
    block = CrossViewAttention(16, 2, heads=4, ffn_dim=32, k=4).double()
    for p in block.parameters():  # non-trivial norms and biases
        p.data.add_(0.1 * torch.randn_like(p))
    gen = torch.Generator().manual_seed(1)
    xyz = torch.rand(23, 3, generator=gen, dtype=torch.float64)
    tokens = torch.randn(23, 16, generator=gen, dtype=torch.float64)
    # neighbours by brute force: the 4 nearest, itself first
    dist = torch.cdist(xyz, xyz)
    neighbors = dist.argsort(1)[:, :4]
    got = block.forward_tokens(tokens, xyz, neighbors)

    def mlp(v):  # Linear - LayerNorm - ReLU - Linear, written out
        lin1, norm, _, lin2 = block.pe_layer
        h = v @ lin1.weight.T + lin1.bias
        h = (h - h.mean(-1, keepdim=True)) / torch.sqrt(h.var(-1, unbiased=False, keepdim=True) + norm.eps)
        return torch.relu(h * norm.weight + norm.bias) @ lin2.weight.T + lin2.bias

    key_pos = mlp(xyz[neighbors] - xyz[:, None])
    query_pos = mlp(torch.zeros(3, dtype=torch.float64))
    expected = tokens
    for layer in block.layers:
        expected = _plain_layer(layer, expected, neighbors, key_pos, query_pos, heads=4)
    torch.testing.assert_close(got, expected, atol=1e-9, rtol=1e-9)


def _level(xyz_views, valid, view_offsets, voxel=0.1, stride=8):
    return build_voxel_level(xyz_views, valid, view_offsets, stride=stride, voxel_size=voxel, dtype=torch.float64)


def test_voxel_level_pools_per_scene_and_keeps_invalid_pixels():
    gen = torch.Generator().manual_seed(0)
    xyz = torch.rand(3, 2, 4, 3, generator=gen, dtype=torch.float64) * 0.3
    valid = torch.rand(3, 2, 4, generator=gen) > 0.3
    offsets = torch.tensor([0, 2, 3])
    level = _level(xyz, valid, offsets)
    rows, valid_rows = xyz.reshape(-1, 3), valid.reshape(-1)
    # brute force: scene-major voxels keyed by round(xyz / 0.1), sorted within a scene
    expected_keys = []
    for b, (s, e) in enumerate([(0, 16), (16, 24)]):
        keys = sorted({tuple(torch.round(rows[i] / 0.1).long().tolist()) for i in range(s, e) if valid_rows[i]})
        expected_keys += [(b, key) for key in keys]
    assert level.num_voxels == len(expected_keys)
    assert level.voxel_offsets.tolist() == [0, sum(1 for b, _ in expected_keys if b == 0), len(expected_keys)]
    for i in range(24):
        if not valid_rows[i]:
            assert level.pixel_to_voxel[i] == -1
            continue
        b = 0 if i < 16 else 1
        key = tuple(torch.round(rows[i] / 0.1).long().tolist())
        assert level.pixel_to_voxel[i] == expected_keys.index((b, key))
    for v in range(level.num_voxels):
        members = rows[level.pixel_to_voxel == v]
        torch.testing.assert_close(level.voxel_xyz[v], members.mean(0))
    # neighbours stay inside the scene and start with the voxel itself
    nbr = level.neighbors(3)
    assert torch.equal(nbr[:, 0], torch.arange(level.num_voxels))
    scene = (torch.arange(level.num_voxels) >= level.voxel_offsets[1]).long()
    assert ((nbr < 0) | (scene[nbr.clamp(min=0)] == scene[:, None])).all()
    feats = torch.randn(24, 5, dtype=torch.float64)
    back = level.scatter_back(level.pool(feats), feats)
    assert torch.equal(back[~valid_rows], feats[~valid_rows])


def test_frame_origins_snap_down_to_16cm():
    xyz = torch.tensor([[[[0.33, -0.01, 1.6], [5.0, 5.0, 5.0]]], [[[-0.5, 0.2, 0.17], [1.0, 1.0, 1.0]]]],
                       dtype=torch.float64)  # [2 views,1,2,3]
    valid = torch.tensor([[[True, False]], [[True, True]]])
    origins = frame_origins(xyz, valid, torch.tensor([0, 1, 2]))
    torch.testing.assert_close(origins, torch.tensor([[0.32, -0.16, 1.6], [-0.64, 0.16, 0.16]], dtype=torch.float64))
    with pytest.raises(InputError, match="no valid depth"):
        frame_origins(xyz, torch.zeros_like(valid), torch.tensor([0, 1, 2]))


def test_fusion_block_leaves_pixels_without_depth_unchanged():
    torch.manual_seed(0)
    block = CrossViewFusion(32, 16, 1, heads=4, k=4).double()
    gen = torch.Generator().manual_seed(2)
    xyz = torch.rand(2, 3, 4, 3, generator=gen, dtype=torch.float64)
    valid = torch.rand(2, 3, 4, generator=gen) > 0.4
    valid[1] = False  # a view without depth
    level = _level(xyz, valid, torch.tensor([0, 2]), voxel=0.2)
    maps = torch.randn(2, 32, 3, 4, dtype=torch.float64)
    out = block(maps, level)
    keep = ~valid[:, None].expand_as(maps)
    assert torch.equal(out[keep], maps[keep])
    assert not torch.allclose(out[~keep], maps[~keep])


def test_xyz_position_encoding_normalises_each_scene_alone():
    torch.manual_seed(0)
    pe = XYZPositionEncoding(8).double()
    xyz = torch.randn(30, 3, dtype=torch.float64)
    offsets = torch.tensor([0, 12, 12, 30])  # the middle scene is empty
    got = pe(xyz, offsets)
    conv1, norm, _, conv2 = pe.position_embedding_head
    for s, e in ((0, 12), (12, 30)):
        h = xyz[s:e] @ conv1.weight[:, :, 0].T + conv1.bias  # [n,d]
        h = (h - h.mean()) / torch.sqrt(h.var(unbiased=False) + norm.eps) * norm.weight + norm.bias
        expected = torch.relu(h) @ conv2.weight[:, :, 0].T + conv2.bias
        torch.testing.assert_close(got[s:e], expected)


def test_sine_position_matches_the_formula():
    pos = sine_position_2d(1, 3, 5, 8)[0]  # [8,3,5]
    for c in range(4):
        freq = 10000 ** (2 * (c // 2) / 4)
        for i in range(3):
            for j in range(5):
                y, x = (i + 1) / (3 + 1e-6) * 2 * math.pi, (j + 1) / (5 + 1e-6) * 2 * math.pi
                fy, fx = (math.sin, math.cos)[c % 2](y / freq), (math.sin, math.cos)[c % 2](x / freq)
                assert pos[c, i, j] == pytest.approx(fy, abs=1e-6)
                assert pos[4 + c, i, j] == pytest.approx(fx, abs=1e-6)


def test_knn_attention_ignores_missing_neighbours():
    query, feats, neighbors, pos, weights = _random_attention_inputs(n=6, d=8, k=3)
    neighbors[:, 1:] = -1
    out = knn_attention_factorized(query, feats, neighbors, *pos, *weights, heads=2)
    # only itself: the output is the projected value of the token itself
    value = F.linear(feats, weights[0].chunk(3)[2], weights[1].chunk(3)[2])
    torch.testing.assert_close(out, F.linear(value, weights[2], weights[3]))


def _reference_mlp(block, v):
    lin1, norm, _, lin2 = block.pe_layer
    h = v @ lin1.weight.T + lin1.bias
    h = (h - h.mean(-1, keepdim=True)) / torch.sqrt(h.var(-1, unbiased=False, keepdim=True) + norm.eps)
    return torch.relu(h * norm.weight + norm.bias) @ lin2.weight.T + lin2.bias


@pytest.mark.parametrize("knn_rule", ["knnquery", "exact"])
def test_short_neighbour_lists_official_fill_and_our_mask(knn_rule):
    """Two scenes of 6 and 5 voxels, k=8. "knnquery" (official knnquery: every heap slot starts as
    (1e10, the scene's first point), so the k-n slots no point displaces hold the scene's first
    voxel, the lexicographically smallest voxel key, and each copy is one more softmax term with
    key x_0 + pos(p_0 - p_i)); "exact": only the n real neighbours. Reference per pixel (each
    pixel its own voxel), lists by brute force, fill chosen from the keys."""
    torch.manual_seed(0)
    k, d = 8, 16
    block = CrossViewAttention(d, 2, heads=4, ffn_dim=32, k=k).double()
    for p in block.parameters():
        p.data.add_(0.1 * torch.randn_like(p))
    gen = torch.Generator().manual_seed(3)
    cells = torch.randperm(27, generator=gen)[:12]  # distinct cells of a 3x3x3 grid of pitch 0.3
    grid = torch.stack([cells // 9, cells // 3 % 3, cells % 3], 1).double() * 0.3
    xyz = (grid + 0.02 * torch.rand(12, 3, generator=gen, dtype=torch.float64)).view(2, 2, 3, 3)
    valid = torch.ones(2, 2, 3, dtype=torch.bool)
    valid[1, 1, 2] = False  # scene 1: 5 voxels
    level = build_voxel_level(xyz, valid, torch.tensor([0, 1, 2]), stride=8, voxel_size=0.1, dtype=torch.float64,
                              knn_rule=knn_rule)
    assert level.num_voxels == 11
    maps = torch.randn(2, d, 2, 3, generator=gen, dtype=torch.float64)
    got = block(maps, level).permute(0, 2, 3, 1).reshape(2, 6, d)
    for scene in range(2):
        rows = valid[scene].reshape(-1)
        points = xyz[scene].reshape(-1, 3)[rows]
        tokens = maps[scene].permute(1, 2, 0).reshape(6, d)[rows]
        n = len(points)
        keys = torch.round(points / 0.1).long().tolist()
        first = min(range(n), key=lambda i: keys[i])  # the smallest key (x, then y, then z)
        assert first != 0  # the fill is the first voxel, not the first pixel
        order = torch.cdist(points, points).argsort(1)  # all n, nearest first
        fill = torch.full((n, k - n), first if knn_rule == "knnquery" else -1)
        neighbors = torch.cat([order, fill], 1)
        key_pos = _reference_mlp(block, points[neighbors.clamp(min=0)] - points[:, None])
        query_pos = _reference_mlp(block, torch.zeros(3, dtype=torch.float64))
        expected = tokens
        for layer in block.layers:
            expected = _plain_layer(layer, expected, neighbors, key_pos, query_pos, heads=4)
        torch.testing.assert_close(got[scene][rows], expected, atol=1e-9, rtol=1e-9)
        torch.testing.assert_close(got[scene][~rows], maps[scene].permute(1, 2, 0).reshape(6, d)[~rows])
    if knn_rule == "knnquery":  # the two semantics differ here (and agree with k or more voxels)
        masked = build_voxel_level(xyz, valid, torch.tensor([0, 1, 2]), stride=8, voxel_size=0.1,
                                   dtype=torch.float64)
        assert (block(maps, masked) - block(maps, level)).abs().max() > 1e-2
        small = CrossViewAttention(d, 2, heads=4, ffn_dim=32, k=5).double()
        small.load_state_dict(block.state_dict())
        torch.testing.assert_close(small(maps, masked), small(maps, level), atol=0, rtol=0)
    with pytest.raises(InputError, match="knn_rule: expected one of"):
        build_voxel_level(xyz, valid, torch.tensor([0, 1, 2]), stride=8, voxel_size=0.1, dtype=torch.float64,
                          knn_rule="first")

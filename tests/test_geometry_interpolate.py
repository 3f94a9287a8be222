"""Inverse-distance interpolation and segment pooling against explicit loops."""

from __future__ import annotations

import math

import pytest
import torch

from odinseg.errors import InputError
from odinseg.geometry import interpolate_idw, knn, segment_broadcast, segment_mean


def loop_idw(src_xyz, src_feats, dst_xyz, k, src_offsets=None, dst_offsets=None):
    """Reference: per destination, sort all sources of its scene, weight 1/(d+1e-8)."""
    so = [0, src_xyz.shape[0]] if src_offsets is None else src_offsets.tolist()
    do = [0, dst_xyz.shape[0]] if dst_offsets is None else dst_offsets.tolist()
    out = torch.zeros(dst_xyz.shape[0], src_feats.shape[1], dtype=torch.float64)
    for b in range(len(so) - 1):
        for i in range(do[b], do[b + 1]):
            pairs = sorted((math.dist(dst_xyz[i].tolist(), src_xyz[j].tolist()), j)
                           for j in range(so[b], so[b + 1]))[:k]
            weights = [1.0 / (d + 1e-8) for d, _ in pairs]
            for w, (_, j) in zip(weights, pairs):
                out[i] += w / sum(weights) * src_feats[j].double()
    return out


def random_case(seed, n=40, m=25, c=4):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=g, dtype=torch.float64),
            torch.randn(n, c, generator=g, dtype=torch.float64),
            torch.rand(m, 3, generator=g, dtype=torch.float64))


@pytest.mark.parametrize("k", [1, 3, 8])
def test_idw_matches_loop(k):
    src, feats, dst = random_case(k)
    torch.testing.assert_close(interpolate_idw(src, feats, dst, k), loop_idw(src, feats, dst, k))


def test_idw_with_offsets_k_beyond_scene_and_empty_scene():
    src, feats, dst = random_case(10)
    so, do = torch.tensor([0, 5, 40, 40]), torch.tensor([0, 10, 20, 25])
    out = interpolate_idw(src, feats, dst, 8, src_offsets=so, dst_offsets=do)
    expected = loop_idw(src, feats, dst, 8, so, do)  # scene 0 has 5 sources < k
    torch.testing.assert_close(out, expected)
    assert out[20:].abs().sum() == 0  # scene 2 has no sources


def test_idw_reproduces_values_at_source_points_and_constants():
    src, feats, _ = random_case(11)
    torch.testing.assert_close(interpolate_idw(src, feats, src, 8), feats, rtol=1e-6, atol=1e-6)
    ones = torch.ones(src.shape[0], 2, dtype=torch.float64)
    torch.testing.assert_close(interpolate_idw(src, ones, src + 0.01, 8), torch.ones(40, 2,
                               dtype=torch.float64))


def test_idw_translation_invariance():
    src, feats, dst = random_case(12)
    shift = torch.tensor([12.5, -7.0, 3.0], dtype=torch.float64)
    torch.testing.assert_close(interpolate_idw(src + shift, feats, dst + shift, 8),
                               interpolate_idw(src, feats, dst, 8), rtol=1e-9, atol=1e-9)


def test_idw_gradcheck_and_errors():
    src, feats, dst = random_case(13, n=10, m=6, c=2)
    feats.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda f: interpolate_idw(src, f, dst, 4), (feats,))
    with pytest.raises(InputError, match="src_feats"):
        interpolate_idw(src, feats[:5], dst, 4)
    bad = dst.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(InputError, match="dst_xyz"):
        interpolate_idw(src, feats, bad, 4)
    with pytest.raises(InputError, match="src_offsets"):
        interpolate_idw(src, feats, dst, 4, src_offsets=torch.tensor([0, 3]),
                        dst_offsets=torch.tensor([0, 6]))


def test_gather_with_knn_indices_gradcheck():
    # the attention's neighbour gather: feats[indices] with knn indices carries gradient
    src, feats, _ = random_case(14, n=12, c=3)
    _, indices = knn(src, src, 4)
    feats.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda f: f[indices].sum(1) * f, (feats,))


def test_segment_mean_matches_loop_and_broadcast():
    g = torch.Generator().manual_seed(15)
    feats = torch.randn(50, 3, generator=g, dtype=torch.float64)
    ids = torch.randint(-2, 30, (50,), generator=g) * 7
    pooled, inverse = segment_mean(feats, ids)
    distinct = sorted(set(ids.tolist()))
    assert pooled.shape == (len(distinct), 3)
    for s, segment_id in enumerate(distinct):
        rows = [i for i in range(50) if int(ids[i]) == segment_id]
        torch.testing.assert_close(pooled[s], feats[rows].mean(0))
        assert all(int(inverse[i]) == s for i in rows)
    logits = torch.randn(4, len(distinct), generator=g, dtype=torch.float64)  # [Q,S]
    back = segment_broadcast(logits, inverse)
    assert back.shape == (4, 50)
    for i in range(50):
        assert torch.equal(back[:, i], logits[:, distinct.index(int(ids[i]))])


def test_segment_gradcheck_and_errors():
    g = torch.Generator().manual_seed(16)
    feats = torch.randn(9, 2, generator=g, dtype=torch.float64, requires_grad=True)
    ids = torch.tensor([3, 3, 1, 8, 8, 8, 1, 0, 3])
    assert torch.autograd.gradcheck(lambda f: segment_mean(f, ids)[0], (feats,))
    pooled = torch.randn(2, 4, dtype=torch.float64, requires_grad=True)
    inverse = segment_mean(feats, ids)[1]
    assert torch.autograd.gradcheck(lambda p: segment_broadcast(p, inverse), (pooled,))
    with pytest.raises(InputError, match="segment_ids"):
        segment_mean(feats, ids.double())
    with pytest.raises(InputError, match="feats"):
        segment_mean(feats[:4], ids)
    with pytest.raises(InputError, match="inverse"):
        segment_broadcast(pooled[:, :2], inverse)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    src, feats, dst = random_case(17, n=500, m=300, c=16)
    so, do = torch.tensor([0, 200, 500]), torch.tensor([0, 100, 300])
    cpu = interpolate_idw(src, feats, dst, 8, src_offsets=so, dst_offsets=do)
    cuda = interpolate_idw(src.cuda(), feats.cuda(), dst.cuda(), 8, src_offsets=so.cuda(),
                           dst_offsets=do.cuda())
    torch.testing.assert_close(cuda.cpu(), cpu)
    ids = torch.randint(0, 40, (500,), generator=torch.Generator().manual_seed(18))
    pooled, inverse = segment_mean(feats, ids)
    pooled_cuda, inverse_cuda = segment_mean(feats.cuda(), ids.cuda())
    assert torch.equal(inverse, inverse_cuda.cpu())
    torch.testing.assert_close(pooled_cuda.cpu(), pooled)

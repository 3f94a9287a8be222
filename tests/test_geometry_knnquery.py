"""The official kNN rule (odinseg.geometry.knnquery) against a plain re-statement of the
pointops2 kernel: the harness's stand-in for it (tests/fixtures/official_harness/shims/
pointops2_cuda.py, written from libs/pointops2/src/knnquery/knnquery_cuda_kernel.cu: every
query scans every point of its scene through its heap), which made the official fixtures."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

import odinseg.geometry.knnquery as knnquery_module
from odinseg.errors import InputError
from odinseg.geometry import interpolate_idw, knn
from odinseg.geometry.knnquery import knn_with_rule, knnquery

_spec = importlib.util.spec_from_file_location(
    "pointops2_cuda", Path(__file__).parent / "fixtures" / "official_harness" / "shims" / "pointops2_cuda.py")
kernel = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(kernel)


def kernel_knn(query, reference, k, query_offsets, reference_offsets):
    """(distances [M,k], indices [M,k]) of the kernel re-statement, as pointops.knnquery
    returns them (sqrt of the kernel's squared distances, in the inputs' dtype)."""
    idx = torch.zeros(len(query), k, dtype=torch.int32)
    dist2 = torch.zeros(len(query), k, dtype=reference.dtype)
    kernel.knnquery_cuda(len(query), k, reference, query, reference_offsets[1:].int(),
                         query_offsets[1:].int(), idx, dist2)
    return dist2.sqrt(), idx.long()


def assert_same_lists(ours, theirs):
    """Same (index, distance) pairs in every row, in any order; distances exactly equal."""
    (d, i), (rd, ri) = ours, theirs
    for row, (a, b, c, e) in enumerate(zip(i.tolist(), d.tolist(), ri.tolist(), rd.tolist())):
        assert sorted(zip(a, b)) == sorted(zip(c, e)), row


def lattice_batch():
    """Three scenes: a shuffled 6x5x4 lattice of pitch 0.25 with 7 exact duplicates (every key
    exact in float32: ties everywhere), 5 points (fewer than k), 40 lattice points shifted."""
    g = torch.Generator().manual_seed(5)
    grid = torch.stack(torch.meshgrid(torch.arange(6), torch.arange(5), torch.arange(4), indexing="ij"), -1)
    cloud = grid.reshape(-1, 3).double() * 0.25
    cloud = torch.cat([cloud, cloud[:7]])[torch.randperm(127, generator=g)]
    points = torch.cat([cloud, cloud[:5] + 3.0, cloud[:40] + 1.0])
    return points, torch.tensor([0, 127, 132, 172])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_lattice_ties_short_scenes_and_batches_match_the_kernel(dtype):
    points, offsets = lattice_batch()
    points = points.to(dtype)
    ours = knnquery(points, points, 8, query_offsets=offsets, reference_offsets=offsets)
    assert ours[0].dtype == dtype and ours[1].dtype == torch.int64
    assert_same_lists(ours, kernel_knn(points, points, 8, offsets, offsets))
    short = ours[1][127:132]  # the 5-point scene: its 5 points, then 3 copies of its first (row 127)
    assert (short.sort(1).values[:, :3] == 127).all() and (ours[0][127:132, 5:] == 1e5).all()
    exact = knn(points, points, 8, query_offsets=offsets, reference_offsets=offsets)[1]
    differ = [set(a) != set(b) for a, b in zip(exact[:127].tolist(), ours[1][:127].tolist())]
    assert sum(differ) > 20  # the lowest-index rule keeps other tied points: the test can tell
    # interpolation: queries between the lattice points (ties between 2, 4 or 8 sources)
    queries = torch.cat([points[:127] + 0.125, points[127:132] + 0.1, points[132:] + 0.125])
    assert_same_lists(knnquery(queries, points, 8, query_offsets=offsets, reference_offsets=offsets),
                      kernel_knn(queries, points, 8, offsets, offsets))


def test_float32_rounding_ties_match_the_kernel():
    """A decimal lattice (0.1 m pitch, +-1e-7 jitter): exact distances differ, but many float32
    keys tie or swap order; the float64-certified rows and the re-run ones agree with the
    kernel's float32 heap."""
    for seed in range(2):
        g = torch.Generator().manual_seed(seed)
        grid = torch.stack(torch.meshgrid(torch.arange(8), torch.arange(8), torch.arange(6), indexing="ij"), -1)
        points = (grid.reshape(-1, 3).double() * 0.1 + 1.3)[torch.randperm(384, generator=g)].float()
        points = points + (torch.randint(-1, 2, points.shape, generator=g) * 1e-7).float()
        offsets = torch.tensor([0, 384])
        ours = knnquery(points, points, 8, query_offsets=offsets, reference_offsets=offsets)
        assert_same_lists(ours, kernel_knn(points, points, 8, offsets, offsets))
        exact = knn(points, points, 8, query_offsets=offsets, reference_offsets=offsets)[1]
        assert sum(set(a) != set(b) for a, b in zip(exact.tolist(), ours[1].tolist())) > 50


def test_rows_without_ties_take_the_exact_lists(monkeypatch):
    """A random cloud (no tie within the rounding margin): every row is certified, no heap
    runs, and the lists are the exact kNN's with the kernel's float32 distances."""
    g = torch.Generator().manual_seed(2)
    points = torch.rand(500, 3, generator=g)
    queries = torch.rand(300, 3, generator=g)
    monkeypatch.setattr(knnquery_module, "_heap_lists", lambda *a: pytest.fail("heap ran"))
    d, i = knnquery(queries, points, 8)
    exact_d, exact_i = knn(queries, points, 8)
    assert torch.equal(i, exact_i)
    keys = knnquery_module.official_keys(queries[:, None], points[exact_i])
    assert torch.equal(d, keys.sqrt())
    torch.testing.assert_close(d, exact_d, rtol=1e-6, atol=0)


def test_interpolation_counts_the_copies_as_the_official_formula():
    """rule "knnquery": 3 sources and k = 8 give 5 copies of the first source at 1e5, with
    weight 1 / (1e5 + 1e-8) each (pointops.interpolation, float64 re-statement)."""
    src = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]], dtype=torch.float64)
    feats = torch.tensor([[1.0, 0.0], [0.0, 1.0], [3.0, -2.0]], dtype=torch.float64)
    dst = torch.tensor([[0.5, 0.5, 0.0]], dtype=torch.float64)
    distances = (src - dst).norm(dim=1)
    weights = torch.cat([1 / (distances + 1e-8), torch.full((5,), 1 / (1e5 + 1e-8), dtype=torch.float64)])
    rows = torch.tensor([0, 1, 2, 0, 0, 0, 0, 0])
    expected = (weights[:, None] * feats[rows]).sum(0) / weights.sum()
    got = interpolate_idw(src, feats, dst, 8, rule="knnquery")
    torch.testing.assert_close(got[0], expected, rtol=1e-15, atol=0)
    ours = interpolate_idw(src, feats, dst, 8)  # the copies left out
    torch.testing.assert_close(ours[0], (weights[:3, None] * feats).sum(0) / weights[:3].sum(), rtol=1e-15, atol=0)
    assert (got - ours).abs().max() > 1e-7


def test_scene_without_reference_points_and_bad_rule():
    points = torch.rand(10, 3)
    d, i = knnquery(points, points[:4], 8, query_offsets=torch.tensor([0, 6, 10]),
                    reference_offsets=torch.tensor([0, 0, 4]))
    assert (i[:6] == -1).all() and torch.isinf(d[:6]).all()  # scene 0 has no reference point
    assert (i[6:, 4:] == 0).all() and (d[6:, 4:] == 1e5).all()  # scene 1: 4 points, then its first
    with pytest.raises(InputError, match="rule: expected one of"):
        knn_with_rule(points, points, 8, rule="first")
    with pytest.raises(InputError, match="src_xyz"):
        interpolate_idw(torch.rand(4, 2), torch.rand(4, 1), points, 8, rule="knnquery")

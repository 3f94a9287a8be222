"""kNN backends against the float64 brute-force reference and a plain-Python reference."""

from __future__ import annotations

import importlib
import math

import pytest
import torch

from odinseg.errors import InputError
from odinseg.geometry import choose_backend, knn
from odinseg.geometry.knn import numba_available

FAST_BACKENDS = ["grid", "kdtree", "chunked", *(["numba"] if numba_available() else [])]


def python_knn(query, reference, k, query_offsets=None, reference_offsets=None):
    """Independent reference: per query, sort (float64 squared distance, index) in Python."""
    q, r = query.double().tolist(), reference.double().tolist()
    qo = [0, len(q)] if query_offsets is None else query_offsets.tolist()
    ro = [0, len(r)] if reference_offsets is None else reference_offsets.tolist()
    dists, idx = [], []
    for b in range(len(qo) - 1):
        for i in range(qo[b], qo[b + 1]):
            pairs = []
            for j in range(ro[b], ro[b + 1]):
                dx, dy, dz = (r[j][a] - q[i][a] for a in range(3))
                pairs.append((dx * dx + dy * dy + dz * dz, j))  # no sum(): 3.12 compensates
            pairs = sorted(pairs)[:k]
            pairs += [(math.inf, -1)] * (k - len(pairs))
            dists.append([math.sqrt(p[0]) for p in pairs])
            idx.append([p[1] for p in pairs])
    return torch.tensor(dists, dtype=torch.float64).reshape(-1, k), \
        torch.tensor(idx, dtype=torch.int64).reshape(-1, k)


def assert_same(a, b):
    assert torch.equal(a[1], b[1]), (a[1], b[1])
    assert torch.equal(a[0], b[0].to(a[0].dtype))


def clouds():
    g = torch.Generator().manual_seed(0)
    random = torch.rand(300, 3, generator=g, dtype=torch.float64) * 4 - 2
    centres = torch.rand(5, 3, generator=g, dtype=torch.float64) * 10
    clustered = (centres[torch.randint(0, 5, (300,), generator=g)]
                 + 0.01 * torch.randn(300, 3, generator=g, dtype=torch.float64))
    base = torch.rand(40, 3, generator=g, dtype=torch.float64)
    duplicates = base[torch.randint(0, 40, (300,), generator=g)]
    t = torch.linspace(0, 1, 120, dtype=torch.float64)[:, None]
    collinear = t * torch.tensor([[1.0, 2.0, -0.5]], dtype=torch.float64)
    axes = torch.arange(6, dtype=torch.float64)
    lattice = torch.stack(torch.meshgrid(axes, axes, axes[:3], indexing="ij"), -1).reshape(-1, 3)
    single = torch.tensor([[0.5, -1.0, 2.0]], dtype=torch.float64)
    return {"random": random, "clustered": clustered, "duplicates": duplicates,
            "collinear": collinear, "lattice": lattice, "single": single}


@pytest.mark.parametrize("name", list(clouds()))
@pytest.mark.parametrize("k", [1, 8])
def test_self_knn_matches_references(name, k):
    points = clouds()[name]
    reference = knn(points, points, k, backend="brute")
    if points.shape[0] <= 150:
        assert_same(reference, python_knn(points, points, k))
    for backend in FAST_BACKENDS:
        assert_same(knn(points, points, k, backend=backend), reference)
    # every point finds itself (or an exact copy) at distance 0
    assert bool((reference[0][:, 0] == 0).all())


def test_small_cloud_matches_python_reference():
    g = torch.Generator().manual_seed(1)
    query = torch.rand(37, 3, generator=g, dtype=torch.float64)
    reference = torch.rand(53, 3, generator=g, dtype=torch.float64)
    expected = python_knn(query, reference, 6)
    for backend in ["brute", *FAST_BACKENDS]:
        assert_same(knn(query, reference, 6, backend=backend), expected)


@pytest.mark.parametrize("backend", ["brute", *FAST_BACKENDS])
def test_k_larger_than_reference_and_empty(backend):
    g = torch.Generator().manual_seed(2)
    query = torch.rand(7, 3, generator=g)
    reference = torch.rand(3, 3, generator=g)
    d, i = knn(query, reference, 5, backend=backend)
    assert d.shape == i.shape == (7, 5)
    assert bool((i[:, 3:] == -1).all()) and bool(torch.isinf(d[:, 3:]).all())
    assert sorted(i[0, :3].tolist()) == [0, 1, 2]
    d, i = knn(query, reference[:0], 4, backend=backend)
    assert bool((i == -1).all()) and bool(torch.isinf(d).all())
    d, i = knn(query[:0], reference, 4, backend=backend)
    assert d.shape == (0, 4)


@pytest.mark.parametrize("backend", FAST_BACKENDS)
def test_offsets_match_python_reference(backend):
    g = torch.Generator().manual_seed(3)
    query = torch.rand(45, 3, generator=g, dtype=torch.float64)
    reference = torch.rand(70, 3, generator=g, dtype=torch.float64)
    qo, ro = torch.tensor([0, 20, 20, 30, 45]), torch.tensor([0, 25, 40, 40, 70])
    expected = python_knn(query, reference, 12, qo, ro)
    got = knn(query, reference, 12, query_offsets=qo, reference_offsets=ro, backend=backend)
    assert_same(got, expected)
    assert_same(knn(query, reference, 12, query_offsets=qo, reference_offsets=ro,
                    backend="brute"), expected)


def test_ties_are_ordered_by_index():
    # the 6 axis neighbours of the origin are all at distance 1
    points = torch.tensor([[0, 0, 0], [0, 0, 1], [1, 0, 0], [0, -1, 0], [-1, 0, 0],
                           [0, 1, 0], [0, 0, -1], [0, 0, 0]], dtype=torch.float32)
    for backend in ["brute", *FAST_BACKENDS]:
        d, i = knn(points[:1], points, 5, backend=backend)
        assert i.tolist() == [[0, 7, 1, 2, 3]]
        assert d.tolist() == [[0.0, 0.0, 1.0, 1.0, 1.0]]


def test_auto_backend_and_errors():
    assert choose_backend(torch.device("cpu")) == ("numba" if numba_available() else "grid")
    assert choose_backend(torch.device("cuda")) == "chunked"
    points = torch.rand(5, 3)
    bad = points.clone()
    bad[2, 1] = float("nan")
    with pytest.raises(InputError, match="query"):
        knn(bad, points, 2)
    with pytest.raises(InputError, match="reference"):
        knn(points, bad, 2)
    with pytest.raises(InputError, match="k"):
        knn(points, points, 0)
    with pytest.raises(InputError, match="backend"):
        knn(points, points, 1, backend="faiss")
    with pytest.raises(InputError, match="offsets"):
        knn(points, points, 1, query_offsets=torch.tensor([0, 5]))
    with pytest.raises(InputError, match="query_offsets"):
        knn(points, points, 1, query_offsets=torch.tensor([0, 4]),
            reference_offsets=torch.tensor([0, 5]))
    with pytest.raises(InputError, match="shape"):
        knn(points[:, :2], points, 1)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_non_finite_coordinate_anywhere_is_an_input_error(dtype):
    # the check reads the extremes (aminmax): one bad value in any row or column, of a size
    # that fills vector lanes unevenly, is caught; huge finite values are not rejected
    points = torch.rand(37, 3).to(dtype)
    for value in (float("nan"), float("inf"), -float("inf")):
        for position in range(points.numel()):
            bad = points.clone()
            bad.view(-1)[position] = value
            with pytest.raises(InputError, match="query: contains NaN or inf"):
                knn(bad, points, 2)
    huge = points * torch.finfo(dtype).max
    assert knn(huge, huge, 2, backend="brute")[1].shape == (37, 2)


def test_many_copies_resolve_by_index():
    # 30 copies of 4 points: the 8 nearest of any copy are the 8 lowest-index copies
    base = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    points = base.repeat(30, 1)  # row i is base[i % 4]
    for backend in ["brute", *FAST_BACKENDS]:
        d, i = knn(points, points, 8, backend=backend)
        expected = (torch.arange(points.shape[0]) % 4)[:, None] + 4 * torch.arange(8)
        assert torch.equal(i, expected), backend
        assert bool((d == 0).all())


@pytest.mark.parametrize("backend", FAST_BACKENDS)
def test_float32_mixed_dtype_and_small_blocks(backend, monkeypatch):
    # the package re-exports the function knn, so fetch the module itself
    knn_module = importlib.import_module("odinseg.geometry.knn")

    g = torch.Generator().manual_seed(4)
    reference = torch.rand(400, 3, generator=g)
    query = torch.cat([reference[:50], torch.rand(150, 3, generator=g)])
    expected = knn(query, reference, 9, backend="brute")
    assert expected[0].dtype == torch.float32
    monkeypatch.setattr(knn_module, "_ROW_BLOCK", 17)  # several exactness passes
    assert_same(knn(query, reference, 9, backend=backend, chunk_bytes=4096), expected)
    mixed = knn(query.double(), reference, 9, backend=backend)
    assert mixed[0].dtype == torch.float64
    assert_same(mixed, knn(query.double(), reference.double(), 9, backend="brute"))


def test_translation_leaves_neighbours_unchanged():
    g = torch.Generator().manual_seed(5)
    points = torch.rand(500, 3, generator=g, dtype=torch.float64)
    d, i = knn(points, points, 8)
    d2, i2 = knn(points + torch.tensor([100.0, -50.0, 7.0], dtype=torch.float64), points
                 + torch.tensor([100.0, -50.0, 7.0], dtype=torch.float64), 8)
    assert torch.equal(i, i2)
    torch.testing.assert_close(d, d2, rtol=0, atol=1e-12)


def test_lattice_with_large_k_needs_expansion_and_stays_exact():
    axes = torch.arange(5, dtype=torch.float32) * 0.02
    lattice = torch.stack(torch.meshgrid(axes, axes, axes, indexing="ij"), -1).reshape(-1, 3)
    expected = knn(lattice, lattice, 27, backend="brute")
    for backend in FAST_BACKENDS:
        assert_same(knn(lattice, lattice, 27, backend=backend), expected)


def test_integer_coordinates_rejected():
    with pytest.raises(InputError, match="floating"):
        knn(torch.zeros(3, 3, dtype=torch.int64), torch.zeros(3, 3), 1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("backend", ["brute", *FAST_BACKENDS])
def test_cuda_matches_cpu(backend):
    g = torch.Generator().manual_seed(6)
    reference = torch.cat([torch.rand(3000, 3, generator=g), torch.rand(50, 3, generator=g)
                           .repeat(4, 1)])
    query = torch.rand(1000, 3, generator=g)
    qo, ro = torch.tensor([0, 400, 1000]), torch.tensor([0, 2000, 3200])
    cpu = knn(query, reference, 8, query_offsets=qo, reference_offsets=ro, backend="brute")
    cuda = knn(query.cuda(), reference.cuda(), 8, query_offsets=qo.cuda(),
               reference_offsets=ro.cuda(), backend=backend)
    assert_same((cuda[0].cpu(), cuda[1].cpu()), cpu)


@pytest.mark.parametrize("backend", FAST_BACKENDS)
def test_fine_spacing_far_from_origin_float32(backend):
    # 1 mm spacing 5 km from the origin: float32 matmul expansion alone would be useless
    g = torch.Generator().manual_seed(7)
    points = (torch.tensor([5000.0, -3000.0, 20.0])
              + 0.001 * torch.randint(0, 30, (600, 3), generator=g).float())
    points = points + 1e-5 * torch.rand(600, 3, generator=g)
    assert_same(knn(points, points, 8, backend=backend), knn(points, points, 8, backend="brute"))


def test_chunked_stays_exact_with_low_precision_matmul():
    g = torch.Generator().manual_seed(8)
    points = torch.rand(300, 3, generator=g)
    expected = knn(points, points, 8, backend="brute")
    previous = torch.get_float32_matmul_precision()
    try:
        torch.set_float32_matmul_precision("medium")  # bfloat16 products allowed
        assert_same(knn(points, points, 8, backend="chunked"), expected)
    finally:
        torch.set_float32_matmul_precision(previous)


def test_numpy_integer_k_and_bad_chunk_bytes():
    import numpy as np

    points = torch.rand(10, 3)
    assert knn(points, points, np.int64(3))[1].shape == (10, 3)
    with pytest.raises(InputError, match="chunk_bytes"):
        knn(points, points, 2, backend="chunked", chunk_bytes=0)
    with pytest.raises(InputError, match="k"):
        knn(points, points, 2.5)


def test_chunked_error_bound_with_spread_out_block():
    # two 1 mm-spaced clusters 1 km apart share one query block: the block centre is 500 m
    # from every query, so the float32 expansion error dwarfs the neighbour spacing and only
    # the error bound (more candidates where it cannot prove the top k) keeps it exact
    g = torch.Generator().manual_seed(9)
    cluster = 0.001 * torch.randint(0, 8, (200, 3), generator=g).float()
    cluster = cluster + 1e-5 * torch.rand(200, 3, generator=g)
    points = torch.cat([cluster, cluster.flip(0) + torch.tensor([1000.0, 0.0, 0.0])])
    assert_same(knn(points, points, 8, backend="chunked"),
                knn(points, points, 8, backend="brute"))


def official_heap_knn(points, k, offsets):
    """The official pointops2 knnquery (libs/pointops2/src/knnquery/knnquery_cuda_kernel.cu),
    re-derived: per query, a max-heap of k (key, index) slots all starting as (1e10, the
    scene's first row); the scene's rows in index order each replace the root when strictly
    nearer (float32 keys), then sift down; finally a heap sort. Written from the algorithm."""
    xyz = points.to(torch.float32).tolist()
    bounds = offsets.tolist()
    out = []
    for start, end in zip(bounds, bounds[1:]):
        for q in range(start, end):
            key, idx = [1e10] * k, [start] * k
            for i in range(start, end):
                d = [torch.tensor(a, dtype=torch.float32) - torch.tensor(b, dtype=torch.float32)
                     for a, b in zip(xyz[q], xyz[i])]
                d2 = float(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
                if d2 < key[0]:
                    key[0], idx[0] = d2, i
                    _sift_down(key, idx, k)
            for last in range(k - 1, 0, -1):
                key[0], key[last], idx[0], idx[last] = key[last], key[0], idx[last], idx[0]
                _sift_down(key, idx, last)
            out.append(list(zip(key, idx)))
    return out


def _sift_down(key, idx, size):
    root = 0
    while 2 * root + 1 < size:
        child = 2 * root + 1
        if child + 1 < size and key[child + 1] > key[child]:
            child += 1
        if key[root] > key[child]:
            return
        key[root], key[child], idx[root], idx[child] = key[child], key[root], idx[child], idx[root]
        root = child


def test_lattice_ties_against_the_official_heap():
    """On an exact lattice (every key exact in float32, ties everywhere) with duplicates and
    shuffled rows: our lists hold the same k keys as the official heap's in every row, and the
    same rows wherever the k-th key does not tie with the (k+1)-th. Where it does, we keep the
    lowest indices; the official heap does NOT: a strictly nearer row evicts the heap's root,
    which among equal largest keys is whichever the sift-down left there, not the highest
    index (measured: 48 of 84 rows here hold another of the tied rows). docs/geometry.md."""
    g = torch.Generator().manual_seed(5)
    grid = torch.stack(torch.meshgrid(torch.arange(4), torch.arange(4), torch.arange(3), indexing="ij"), -1)
    cloud = grid.reshape(-1, 3).double() * 0.25
    cloud = torch.cat([cloud, cloud[:6]])[torch.randperm(54, generator=g)]  # 6 exact duplicates
    second = cloud[:30] + 2.0  # a second scene of the same lattice
    points, offsets = torch.cat([cloud, second]), torch.tensor([0, 54, 84])
    k = 10
    heap = official_heap_knn(points, k, offsets)
    scene = [(0, 54) if r < 54 else (54, 84) for r in range(84)]
    keys = [sorted(((points[s:e] - points[r]) ** 2).sum(1).tolist()) for r, (s, e) in enumerate(scene)]
    boundary = [keys[r][k - 1] == keys[r][k] for r in range(84)]
    assert sum(boundary) > 40  # the tie-break decides membership in most rows
    differ = 0
    for backend in ["brute", *FAST_BACKENDS]:
        d, i = knn(points, points, k, query_offsets=offsets, reference_offsets=offsets, backend=backend)
        for row in range(len(points)):
            ours, theirs = set(i[row].tolist()), {j for _, j in heap[row]}
            assert d[row].pow(2).tolist() == pytest.approx([key for key, _ in heap[row]], abs=1e-12)
            start, end = scene[row]
            tied = [j for j in range(start, end) if float(((points[j] - points[row]) ** 2).sum()) == keys[row][k - 1]]
            assert ours == {j for j in range(start, end)
                            if float(((points[j] - points[row]) ** 2).sum()) < keys[row][k - 1]} | set(
                tied[: k - sum(1 for v in keys[row][:k] if v < keys[row][k - 1])])  # lowest tied indices
            if not boundary[row]:
                assert ours == theirs, (backend, row)
            differ += ours != theirs
    assert differ == (1 + len(FAST_BACKENDS)) * 48  # the official heap keeps other tied rows (in every backend)

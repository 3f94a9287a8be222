"""kNN backends against the float64 brute-force reference and a plain-Python reference."""

from __future__ import annotations

import math

import pytest
import torch

from odinseg.errors import InputError
from odinseg.geometry import choose_backend, knn

FAST_BACKENDS = ["kdtree", "chunked"]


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
    assert choose_backend(torch.device("cpu")) == "kdtree"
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

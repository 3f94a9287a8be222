"""The "grid" kNN backend (hashed block search, odinseg.geometry.knn_grid) against the
float64 brute-force reference: exact indices and distances, ties by ascending index."""

from __future__ import annotations

import importlib

import pytest
import torch

from odinseg.errors import InputError
from odinseg.geometry import choose_backend, knn

grid_module = importlib.import_module("odinseg.geometry.knn_grid")
# the two cell-search backends (numpy grid, compiled numba) share the behaviour tests below
CELL_BACKENDS = ["grid", pytest.param("numba", marks=pytest.mark.skipif(
    importlib.util.find_spec("numba") is None, reason="numba not installed"))]


def assert_same(a, b):
    assert torch.equal(a[1], b[1]), (a[1] != b[1]).nonzero()[:5]
    assert torch.equal(a[0], b[0].to(a[0].dtype))


def lattice(n: int, spacing: float = 0.02, dtype=torch.float32) -> torch.Tensor:
    axes = torch.arange(n, dtype=torch.float64) * spacing
    return torch.stack(torch.meshgrid(axes, axes, axes, indexing="ij"), -1).reshape(-1, 3).to(dtype)


def room_surface(spacing: float, size=(2.0, 1.6, 1.2), jitter: float = 0.0, seed: int = 0,
                 dtype=torch.float32) -> torch.Tensor:
    """Points of a grid of side ``spacing`` on the six faces of a box (voxel centres of a
    room's walls, floor and ceiling), optionally jittered inside their voxel."""
    g = torch.Generator().manual_seed(seed)
    counts = [round(s / spacing) for s in size]
    cells = set()
    faces = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        u = torch.arange(counts[others[0]] + 1)
        v = torch.arange(counts[others[1]] + 1)
        uu, vv = torch.meshgrid(u, v, indexing="ij")
        for level in (0, counts[axis]):
            c = torch.zeros(uu.numel(), 3, dtype=torch.int64)
            c[:, axis] = level
            c[:, others[0]] = uu.reshape(-1)
            c[:, others[1]] = vv.reshape(-1)
            faces.append(c)
    cells = torch.unique(torch.cat(faces), dim=0)  # lexicographic, like voxelize
    points = cells.to(torch.float64) * spacing
    if jitter:
        points = points + (torch.rand(points.shape, generator=g, dtype=torch.float64) - 0.5) \
            * (2 * jitter * spacing)
    return points.to(dtype)


def clouds():
    g = torch.Generator().manual_seed(0)
    random = torch.rand(1500, 3, generator=g, dtype=torch.float64) * 4
    centres = torch.rand(6, 3, generator=g, dtype=torch.float64) * 10
    clustered = (centres[torch.randint(0, 6, (1500,), generator=g)]
                 + 0.01 * torch.randn(1500, 3, generator=g, dtype=torch.float64))
    base = torch.rand(50, 3, generator=g, dtype=torch.float64)
    duplicates = base[torch.randint(0, 50, (1500,), generator=g)]
    lat = lattice(12)
    shuffled = lat[torch.randperm(lat.shape[0], generator=g)]  # not in cell order
    surface = room_surface(0.08)
    means = room_surface(0.08, jitter=0.45, seed=1)
    mixed = torch.cat([lat, lat[:500] + 0.01, lat[:300]])  # duplicates of lattice points
    return {"random": random, "clustered": clustered, "duplicates": duplicates,
            "lattice": lat, "shuffled_lattice": shuffled, "surface": surface,
            "voxel_means": means, "lattice_with_copies": mixed}


@pytest.mark.parametrize("name", list(clouds()))
@pytest.mark.parametrize("k", [1, 8, 27])
def test_grid_self_knn_matches_brute(name, k):
    points = clouds()[name]
    assert_same(knn(points, points, k, backend="grid"), knn(points, points, k, backend="brute"))


def test_grid_is_the_cpu_default_without_numba(monkeypatch):
    monkeypatch.setattr(importlib.import_module("odinseg.geometry.knn"), "numba_available",
                        lambda: False)
    assert choose_backend(torch.device("cpu")) == "grid"


@pytest.mark.parametrize("backend", CELL_BACKENDS)
@pytest.mark.parametrize("k", [1, 8])
def test_cell_backend_queries_other_than_references(backend, k):
    g = torch.Generator().manual_seed(1)
    reference = room_surface(0.08, jitter=0.4)
    inside = reference[torch.randint(0, reference.shape[0], (2000,), generator=g)] \
        + 0.01 * torch.randn(2000, 3, generator=g)
    far = torch.rand(50, 3, generator=g) * 30 - 10  # isolated queries: the kdtree fallback
    query = torch.cat([inside, far, reference[:100]])
    assert_same(knn(query, reference, k, backend=backend),
                knn(query, reference, k, backend="brute"))


@pytest.mark.parametrize("backend", CELL_BACKENDS)
def test_cell_backend_ties_by_index_on_lattice_and_copies(backend):
    points = torch.tensor([[0, 0, 0], [0, 0, 1], [1, 0, 0], [0, -1, 0], [-1, 0, 0],
                           [0, 1, 0], [0, 0, -1], [0, 0, 0]], dtype=torch.float32)
    d, i = knn(points[:1], points, 5, backend=backend)
    assert i.tolist() == [[0, 7, 1, 2, 3]]
    assert d.tolist() == [[0.0, 0.0, 1.0, 1.0, 1.0]]
    base = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    copies = base.repeat(30, 1)  # every point 30 times: rows of equal key by ascending index
    d, i = knn(copies, copies, 8, backend=backend)
    assert torch.equal(i, (torch.arange(120) % 4)[:, None] + 4 * torch.arange(8))
    assert bool((d == 0).all())
    # an exact lattice: most rows tie at the k-th key; 26 neighbours at three distances
    grid = lattice(10, spacing=0.04)
    assert_same(knn(grid, grid, 27, backend=backend), knn(grid, grid, 27, backend="brute"))


@pytest.mark.parametrize("backend", CELL_BACKENDS)
@pytest.mark.parametrize("name", ["surface", "voxel_means", "lattice_with_copies", "clustered"])
def test_cell_backend_mirrored_cloud(backend, name):
    # negating an axis is exact, so every key keeps its bits: the same neighbours and
    # distances, while the cells, their origin and each query's near side all change
    points = clouds()[name]
    expected = knn(points, points, 8, backend="brute")
    for flip in ([-1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, -1.0, -1.0]):
        mirrored = points * torch.tensor(flip, dtype=points.dtype)
        assert_same(knn(mirrored, mirrored, 8, backend=backend), expected)


@pytest.mark.parametrize("backend", CELL_BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cell_backend_far_from_origin(backend, dtype):
    # a room 10 km from the origin, 2 cm voxel centres (float32: 1 mm resolution there)
    points = room_surface(0.08, jitter=0.3).to(torch.float64) + torch.tensor(
        [10000.0, -7000.0, 250.0], dtype=torch.float64)
    points = points.to(dtype)
    assert_same(knn(points, points, 8, backend=backend), knn(points, points, 8, backend="brute"))


@pytest.mark.parametrize("backend", CELL_BACKENDS)
def test_cell_backend_small_and_empty_inputs(backend):
    g = torch.Generator().manual_seed(2)
    query = torch.rand(7, 3, generator=g)
    reference = torch.rand(3, 3, generator=g)
    for q, r, k in [(query, reference, 5), (query, reference[:1], 4), (query[:1], query[:1], 3),
                    (query, reference, 1)]:
        assert_same(knn(q, r, k, backend=backend), knn(q, r, k, backend="brute"))
    d, i = knn(query, reference[:0], 4, backend=backend)
    assert bool((i == -1).all()) and bool(torch.isinf(d).all())
    assert knn(query[:0], reference, 4, backend=backend)[0].shape == (0, 4)
    same = torch.zeros(20, 3)  # all points identical: no extent
    assert_same(knn(same, same, 8, backend=backend), knn(same, same, 8, backend="brute"))
    line = torch.zeros(200, 3)
    line[:, 0] = torch.arange(200) * 0.02  # one-dimensional cloud
    assert_same(knn(line, line, 8, backend=backend), knn(line, line, 8, backend="brute"))


def test_grid_scenes():
    g = torch.Generator().manual_seed(3)
    a = room_surface(0.08, jitter=0.4, seed=3)
    b = lattice(9) + 100.0
    reference = torch.cat([a, b, torch.rand(5, 3, generator=g)])
    query = torch.cat([a[:700], torch.rand(20, 3, generator=g), b[::3], torch.rand(9, 3)])
    qo = torch.tensor([0, 700, 720, 720 + b[::3].shape[0], query.shape[0]])
    ro = torch.tensor([0, a.shape[0], a.shape[0], a.shape[0] + b.shape[0], reference.shape[0]])
    for k in (1, 8):
        assert_same(knn(query, reference, k, query_offsets=qo, reference_offsets=ro,
                        backend="grid"),
                    knn(query, reference, k, query_offsets=qo, reference_offsets=ro,
                        backend="brute"))


def test_grid_other_paths(monkeypatch):
    # the binary search in place of the prefix table; narrow blocks left to the kdtree path;
    # only R = 1
    points = clouds()["voxel_means"]
    expected = knn(points, points, 8, backend="brute")
    monkeypatch.setattr(grid_module, "TABLE_CELLS", 0)
    assert_same(knn(points, points, 8, backend="grid"), expected)
    monkeypatch.setattr(grid_module, "WIDTHS", (16, 24))
    monkeypatch.setattr(grid_module, "RADII", (1,))
    assert_same(knn(points, points, 8, backend="grid"), expected)


@pytest.mark.slow
@pytest.mark.parametrize("backend", CELL_BACKENDS)
def test_cell_backend_user_size_matches_exact_backends(backend):
    # about 200k voxel centres of a room's surfaces, 2 cm: exact centres (ties everywhere)
    # and jittered means; against the kdtree path on all rows, the chunked path on a sample
    # and the brute force on a sparser one
    for jitter in (0.0, 0.45):
        points = room_surface(0.02, size=(4.6, 4.0, 2.8), jitter=jitter, seed=4)
        assert points.shape[0] >= 200_000
        got = knn(points, points, 8, backend=backend)
        assert_same(got, knn(points, points, 8, backend="kdtree"))
        for step, reference in ((97, "chunked"), (1999, "brute")):
            sample = torch.arange(0, points.shape[0], step)
            assert_same((got[0][sample], got[1][sample]), knn(points[sample], points, 8, backend=reference))


def test_grid_bad_input_messages():
    points = torch.rand(5, 3)
    bad = points.clone()
    bad[1, 2] = float("inf")
    with pytest.raises(InputError, match="query: contains NaN or inf"):
        knn(bad, points, 2, backend="grid")
    with pytest.raises(InputError, match="reference: expected shape"):
        knn(points, points[:, :2], 2, backend="grid")

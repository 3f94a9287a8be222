"""The "numba" kNN backend (compiled lattice search, odinseg.geometry.knn_numba) against the
float64 brute-force reference and the numpy grid backend: the same indices and distances bit
for bit, ties by ascending index. Skipped where numba is not installed."""

from __future__ import annotations

import importlib

import pytest
import torch
from test_geometry_knn_grid import assert_same, clouds, lattice, room_surface

from odinseg.errors import InputError
from odinseg.geometry import choose_backend, knn

pytest.importorskip("numba")
numba_module = importlib.import_module("odinseg.geometry.knn_numba")
knn_module = importlib.import_module("odinseg.geometry.knn")


@pytest.mark.parametrize("name", list(clouds()))
@pytest.mark.parametrize("k", [1, 8, 27])
def test_numba_self_knn_matches_brute_and_grid(name, k):
    points = clouds()[name]
    got = knn(points, points, k, backend="numba")
    assert_same(got, knn(points, points, k, backend="brute"))
    assert_same(got, knn(points, points, k, backend="grid"))


def test_numba_is_the_cpu_default():
    assert choose_backend(torch.device("cpu")) == "numba"
    assert choose_backend(torch.device("cuda")) == "chunked"


def test_numba_backend_without_numba_is_an_input_error(monkeypatch):
    monkeypatch.setattr(knn_module, "numba_available", lambda: False)
    assert choose_backend(torch.device("cpu")) == "grid"
    with pytest.raises(InputError, match="backend: 'numba' needs the numba package"):
        knn(torch.rand(4, 3), torch.rand(4, 3), 2, backend="numba")


def test_numba_scenes_empty_scenes_and_k_above_scene_size():
    g = torch.Generator().manual_seed(3)
    a = room_surface(0.08, jitter=0.4, seed=3)
    b = lattice(9) + 100.0
    c = torch.rand(5, 3, generator=g)
    reference = torch.cat([a, b, c])
    query = torch.cat([a[:700], torch.rand(20, 3, generator=g), b[::3], torch.rand(9, 3)])
    # scene 1 has queries but no references, scene 4 references but no queries
    qo = torch.tensor([0, 700, 720, 720 + b[::3].shape[0], query.shape[0], query.shape[0]])
    ro = torch.tensor([0, a.shape[0], a.shape[0], a.shape[0] + b.shape[0],
                       a.shape[0] + b.shape[0] + 3, reference.shape[0]])
    for k in (1, 8):  # k = 8 > the 3 references of scene 3
        got = knn(query, reference, k, query_offsets=qo, reference_offsets=ro, backend="numba")
        assert_same(got, knn(query, reference, k, query_offsets=qo, reference_offsets=ro,
                             backend="brute"))
        assert bool((got[1][700:720] == -1).all()) and bool(torch.isinf(got[0][700:720]).all())
    # the same tensor as query and reference, with other offsets per side
    points = torch.cat([a, b])
    po = torch.tensor([0, a.shape[0], points.shape[0]])
    shifted = torch.tensor([0, 10, points.shape[0]])
    assert_same(knn(points, points, 8, query_offsets=po, reference_offsets=shifted,
                    backend="numba"),
                knn(points, points, 8, query_offsets=po, reference_offsets=shifted,
                    backend="brute"))


def test_numba_hashed_cells(monkeypatch):
    # no dense key table: the occupied cells are hashed (large or sparse scenes)
    monkeypatch.setattr(numba_module, "TABLE_CELLS", 0)
    monkeypatch.setattr(numba_module, "TABLE_CELLS_PER_POINT", 0)
    cases = clouds()
    g = torch.Generator().manual_seed(5)
    reference = cases["voxel_means"]
    query = torch.cat([reference[::3] + 0.005 * torch.randn(reference[::3].shape, generator=g),
                       torch.rand(30, 3, generator=g) * 20 - 5])
    for q, r in [(cases["lattice_with_copies"],) * 2, (cases["clustered"],) * 2,
                 (query, reference)]:
        assert_same(knn(q, r, 8, backend="numba"), knn(q, r, 8, backend="brute"))


def test_numba_compiles_without_a_writable_cache(monkeypatch):
    # numba refuses cache=True where no cache folder is writable: compile without the cache
    numba = pytest.importorskip("numba")
    real_njit = numba.njit

    def njit(*args, **options):
        if options.get("cache"):
            raise RuntimeError("cannot cache function: no locator available")
        return real_njit(*args, **options)

    monkeypatch.setattr(numba, "njit", njit)

    def add(a, b):
        return a + b

    compiled = numba_module.compile_kernel(add)
    assert compiled(2, 3) == 5 and not compiled._cache_hits and hasattr(compiled, "py_func")


def test_select8_orders_like_a_sort_by_key_then_row():
    # the k = 8 sorting network against Python's sort of (key, row) pairs: every candidate
    # count from none to three times k, keys drawn from four values (ties everywhere, inf
    # included) and rows in random order
    import numpy as np

    rng = np.random.default_rng(0)
    best_key, best_row = np.empty(8), np.empty(8, dtype=np.int64)
    for count in range(25):
        for _ in range(40):
            keys = rng.choice([0.0, 0.25, 1.0, np.inf], size=count + 3)  # +3: unread slots
            rows = rng.permutation(100)[:count + 3].astype(np.int64)
            filled = numba_module._select8(keys, rows, count, best_key, best_row)
            expected = sorted(zip(keys[:count].tolist(), rows[:count].tolist()))[:8]
            expected += [(np.inf, numba_module._NONE)] * (8 - len(expected))
            assert filled == min(count, 8)
            assert list(zip(best_key.tolist(), best_row.tolist())) == expected


@pytest.mark.parametrize("name", [*clouds(), "room_1cm"])
def test_compiled_cell_side_is_knn_grid_rule(name):
    """``_density_side`` (one compiled pass) against ``knn_grid.cell_size``, the numpy rule it
    restates; the room at 1 cm (150k points, more than 65536) exercises the strided sample."""
    import numpy as np

    from odinseg.geometry.knn_grid import cell_size, target_points_per_cell

    points = (room_surface(0.01) if name == "room_1cm" else clouds()[name]).double().numpy()
    low = points.min(0)
    extent = float((points.max(0) - low).max())
    expected, _ = cell_size(points, np.zeros(len(points), np.int64), low[None], extent, 8)
    got = numba_module._density_side(points, low, extent, target_points_per_cell(8))
    assert got == pytest.approx(expected, rel=1e-12)

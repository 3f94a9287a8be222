"""Exact k-nearest-neighbour search over batched point sets.

Result rule (identical for every backend, CPU or CUDA): the neighbours of a query are the k
reference rows of its own scene with the smallest *key*, ordered by (key, row index)
ascending. The key is the squared distance ``dx*dx + dy*dy + dz*dz`` evaluated in float64 on
the inputs (d = reference - query, in that order, each operation rounded once: IEEE mul/add
give the same bits on every device). Ties (equal keys: duplicates, lattices, symmetric
configurations) are therefore ordered by ascending index, a point's own copy (or any exact
duplicate) is at distance 0, and the result does not depend on the backend, the device, the
chunk size or the thread count. The returned distance is the correctly rounded float64
square root of the key (numpy's on CPU: torch's CPU sqrt is not correctly rounded), then
rounded to the output dtype; it is ascending too, but two neighbours whose keys differ by an
ulp may share a returned distance while keeping their key order.

Backends (chosen in ``choose_backend``, the one place that decides):
- ``"numba"``: the default on CPU when numba is installed (``odinseg[fast]``). The same
  kind of cell search as ``"grid"`` in compiled loops (``knn_numba``): per query the keys
  of the 3x3x3 cells around it within a threshold (from the previous query's k-th key) kept
  without a branch per reference, then ordered by (key, row); further rings until the
  rounding-safe bound proves the list; the rest go to the ``"kdtree"`` path. Bit-identical to ``"grid"`` (the same float64 keys in the same
  operation order).
- ``"grid"``: the default on CPU without numba. A hashed block search (``_GridSearch``): the reference
  points are sorted into cubic cells (a side picked from the cloud's density, one origin per
  scene), a prefix-count table over the cell keys (dense, or binary search over the sorted
  keys when the grid is too large for the table) gives the points of any run of cells along
  z, and each query reads the (2R+1)^3 cells around its own (R = 1, then 2 for the rows that
  R = 1 cannot prove). Its keys are the exact float64 keys, sorted with the candidate's row
  as the tie-break; a row is accepted when its k-th key is below the distance from the
  query to the outside of its block (rounding margin included), or when the block holds
  its whole scene. Rows it cannot prove (isolated queries, very uneven density) go to the
  ``"kdtree"`` path, so the result is exact for every input; only the speed depends on how
  grid-like the cloud is (voxel centres: about 20-30 candidates a query).
- ``"kdtree"``: scipy ``cKDTree`` per scene (built once per call), queried with parallel
  workers.
- ``"chunked"``: squared distances by the matrix-product expansion (one ``addmm`` per block
  of Z-ordered, centred queries) + ``topk``, the blocks sized to a memory budget; the default
  on CUDA.
- ``"brute"``: the reference: the full float64 distance matrix and a stable sort. Memory
  O(M N); for tests and small inputs.
- ``"kdtree_fast"``: training's fast path, not bound by the result rule: scipy cKDTree's own
  k nearest (its float64 distances; the same neighbour sets as the exact backends except
  where the k-th and (k+1)-th keys tie or differ by a few ulps, and ties in scipy's order),
  without the exactness pass below. Inside ``fast_knn()`` it is what "auto" means on CPU,
  and the trees of a reference tensor are built once and reused by every query against it.

The fast backends return candidate sets (k + 1 or more neighbours by their own, slightly
inexact, distances); the exact keys of the candidates are recomputed and sorted, and a row is
accepted only when a rounding-error bound proves that no point outside its candidate set can
enter its top k (ties at the k-th key included). Rows that fail are searched again with twice
as many candidates (duplicate-heavy or lattice-like clouds), so the result is exact.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import importlib.util
import operator
import weakref
from collections.abc import Iterator
from dataclasses import dataclass

import torch

from odinseg.errors import InputError

__all__ = ["knn", "knn_named", "knn_brute_force", "choose_backend", "fast_knn", "KNN_BACKENDS"]

KNN_BACKENDS = ("auto", "numba", "grid", "kdtree", "chunked", "brute", "kdtree_fast")
# Default size of one distance block of the chunked backend.
DEFAULT_CHUNK_BYTES = {"cpu": 128 * 2**20, "cuda": 1024 * 2**20}
# Queries per exactness pass: bounds the candidate temporaries to O(block * k).
_ROW_BLOCK = 1 << 16


class _TreeCache:
    """KD-trees of the reference tensors queried inside one ``fast_knn()`` block, per scene.

    An entry is used only while its tensor is alive, unchanged in place (``_version``) and
    the scene's row range is the same, so a freed tensor's recycled id never matches.
    """

    def __init__(self) -> None:
        self.entries: dict[tuple[int, int, int], tuple[weakref.ref, int, object]] = {}

    def tree(self, reference: torch.Tensor, start: int, end: int, points):
        from scipy.spatial import cKDTree

        key = (id(reference), start, end)
        entry = self.entries.get(key)
        if entry is not None and entry[0]() is reference and entry[1] == reference._version:
            return entry[2]
        tree = cKDTree(points(), balanced_tree=True, compact_nodes=True)
        self.entries[key] = (weakref.ref(reference), reference._version, tree)
        return tree


_FAST: contextvars.ContextVar[_TreeCache | None] = contextvars.ContextVar("odinseg_fast_knn",
                                                                           default=None)


@contextlib.contextmanager
def fast_knn(enabled: bool = True) -> Iterator[None]:
    """Within the block, ``backend="auto"`` on CPU means ``"kdtree_fast"`` (module docstring)
    when ``enabled``: what a training step needs, not the bit-exact result rule that
    evaluation and inference keep. The block's KD-trees are freed when it ends."""
    token = _FAST.set(_TreeCache() if enabled else None)
    try:
        yield
    finally:
        _FAST.reset(token)


@functools.cache  # a module search (~60 us) on every knn call otherwise
def numba_available() -> bool:
    """Whether the optional numba package (``pip install 'odinseg[fast]'``) is installed."""
    return importlib.util.find_spec("numba") is not None


def choose_backend(device: torch.device, backend: str = "auto") -> str:
    """The backend that ``knn`` uses for tensors on ``device`` ("auto": numba on CPU when
    numba is installed, else grid; kdtree_fast on CPU inside ``fast_knn()``; chunked
    elsewhere)."""
    if backend not in KNN_BACKENDS:
        raise InputError(f"backend: expected one of {KNN_BACKENDS}, got {backend!r}")
    if backend == "numba" and not numba_available():
        raise InputError("backend: 'numba' needs the numba package "
                         "(pip install 'odinseg[fast]'); 'auto' picks what is installed")
    if backend != "auto":
        return backend
    if torch.device(device).type != "cpu":
        return "chunked"
    if _FAST.get() is not None:
        return "kdtree_fast"
    return "numba" if numba_available() else "grid"


def _knn_kdtree_fast(query: torch.Tensor, reference: torch.Tensor, k: int,
                     q_offsets: torch.Tensor, r_offsets: torch.Tensor, dtype: torch.dtype,
                     cache: _TreeCache) -> tuple[torch.Tensor, torch.Tensor]:
    """scipy's k nearest per scene, no exactness pass. query: [M,3]; reference: [N,3];
    offsets [B+1]. Returns (distances [M,k] in ``dtype``, indices [M,k]; -1 / inf = none)."""
    import numpy as np

    q = query.detach().to("cpu", torch.float64).numpy()
    distances = np.full((q.shape[0], k), np.inf)
    indices = np.full((q.shape[0], k), -1, dtype=np.int64)
    points = None

    def scene_points(start: int, end: int):
        nonlocal points
        if points is None:
            points = reference.detach().to("cpu", torch.float64).numpy()
        return points[start:end]

    q_bounds, r_bounds = q_offsets.tolist(), r_offsets.tolist()
    for b in range(len(q_bounds) - 1):
        q_start, q_end = q_bounds[b], q_bounds[b + 1]
        r_start, r_end = r_bounds[b], r_bounds[b + 1]
        width = min(k, r_end - r_start)
        if width == 0 or q_end == q_start:
            continue
        tree = cache.tree(reference, r_start, r_end,
                          lambda s=r_start, e=r_end: scene_points(s, e))
        d, i = tree.query(q[q_start:q_end], k=width)
        distances[q_start:q_end, :width] = d.reshape(-1, width)
        indices[q_start:q_end, :width] = i.reshape(-1, width) + r_start
    device = query.device
    return (torch.from_numpy(distances).to(device=device, dtype=dtype),
            torch.from_numpy(indices).to(device))


def _check_points(name: str, points: torch.Tensor) -> None:
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{name}: expected shape [N,3], got {list(points.shape)}")
    if not points.is_floating_point():
        raise InputError(f"{name}: expected a floating-point tensor, got {points.dtype}")
    if points.numel():
        # NaN propagates to both extremes and +-inf shows in one: a fifth of the time of
        # isfinite().all() (which took 4 ms for 270k points)
        extremes = torch.stack(torch.aminmax(points))
        if not bool(torch.isfinite(extremes).all()):
            raise InputError(f"{name}: contains NaN or inf coordinates")


def _check_offsets(name: str, offsets: torch.Tensor | None, total: int,
                   device: torch.device) -> torch.Tensor:
    """offsets [B+1] -> validated int64 tensor on ``device`` (None -> one scene)."""
    if offsets is None:
        return torch.tensor([0, total], dtype=torch.int64, device=device)
    if not isinstance(offsets, torch.Tensor) or offsets.ndim != 1 or offsets.numel() < 2 \
            or offsets.dtype not in (torch.int32, torch.int64):
        raise InputError(f"{name}: expected an integer tensor [B+1] with B >= 1")
    offsets = offsets.to(device=device, dtype=torch.int64)
    if int(offsets[0]) != 0 or int(offsets[-1]) != total or bool((offsets.diff() < 0).any()):
        raise InputError(f"{name}: expected non-decreasing offsets from 0 to {total}, "
                         f"got {offsets.tolist()}")
    return offsets


def _scene_of_rows(offsets: torch.Tensor) -> torch.Tensor:
    """offsets [B+1] -> scene id of every row [offsets[-1]]."""
    counts = offsets.diff()  # [B]
    return torch.repeat_interleave(torch.arange(counts.numel(), device=offsets.device), counts)


def _distance_key(query: torch.Tensor, reference: torch.Tensor, index: torch.Tensor
                  ) -> torch.Tensor:
    """The key (float64 squared distance, module docstring) of query rows to candidates.

    query: [M,3]; reference: [N,3]; index: [M,K] rows of ``reference`` (-1 = none).
    Returns [M,K] float64, +inf where index is -1.
    """
    q = query.to(torch.float64).unsqueeze(1)  # [M,1,3]
    r = reference.to(torch.float64)[index.clamp(min=0)]  # [M,K,3]
    diff = r - q
    key = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1] + diff[..., 2] * diff[..., 2]
    return key.masked_fill_(index < 0, float("inf"))


def _distance_from_key(key: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Correctly rounded sqrt of float64 keys, cast to ``dtype``."""
    if key.device.type == "cpu":
        import numpy as np

        root = torch.from_numpy(np.sqrt(key.numpy()))
    else:
        root = torch.sqrt(key)
    return root.to(dtype)


def _sort_by_key_then_index(key: torch.Tensor, index: torch.Tensor
                            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Sort each row by (key, index) ascending, missing entries (index -1) last."""
    tie_index = index.masked_fill(index < 0, torch.iinfo(torch.int64).max)
    order = torch.argsort(tie_index, dim=1, stable=True)
    key, index = key.gather(1, order), index.gather(1, order)
    order = torch.argsort(key, dim=1, stable=True)
    return key.gather(1, order), index.gather(1, order)


def knn_brute_force(query: torch.Tensor, reference: torch.Tensor, k: int,
                    query_scene: torch.Tensor, reference_scene: torch.Tensor,
                    dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference kNN: full float64 key matrix and a stable sort (O(M N) memory).

    query: [M,3]; reference: [N,3]; query_scene: [M], reference_scene: [N] scene ids.
    Returns (distances [M,k] in ``dtype``, indices [M,k]) by the module's result rule.
    """
    num_query, num_ref = query.shape[0], reference.shape[0]
    q, r = query.to(torch.float64), reference.to(torch.float64)
    # The same operations, in the same order, as _distance_key.
    diff = r[None, :, 0] - q[:, None, 0]  # [M,N]
    key = diff * diff
    for axis in (1, 2):
        diff = r[None, :, axis] - q[:, None, axis]
        key = key + diff * diff
    foreign = query_scene[:, None] != reference_scene[None, :]  # [M,N]
    key = key.masked_fill(foreign, float("inf"))
    order = torch.argsort(key, dim=1, stable=True)  # ties keep ascending index
    order = order.gather(1, torch.argsort(foreign.gather(1, order).to(torch.uint8), dim=1,
                                          stable=True))  # other scenes' rows last
    width = min(k, num_ref)
    index = order[:, :width]
    distances = _distance_from_key(key.gather(1, index), dtype)
    index = index.masked_fill(foreign.gather(1, index), -1)
    distances = distances.masked_fill(index < 0, float("inf"))
    pad = k - width
    if pad:
        distances = torch.cat([distances, distances.new_full((num_query, pad), float("inf"))], 1)
        index = torch.cat([index, index.new_full((num_query, pad), -1)], 1)
    return distances, index


def _scene_runs(scene: torch.Tensor, num_scenes: int) -> list[tuple[int, int, int]]:
    """Rows grouped by scene (rows are sorted by scene) -> [(scene, start, end)]."""
    counts = torch.bincount(scene, minlength=num_scenes).tolist()
    runs, start = [], 0
    for b, count in enumerate(counts):
        if count:
            runs.append((b, start, start + count))
            start += count
    return runs


# A searcher's ``search(query [m,3], scene [m], width)`` returns ``width`` candidate rows per
# query (-1 padded; rows arrive grouped by scene) and ``proves(kth_key [m]) -> [m] bool``:
# True where no reference row of the query's scene outside the candidates can have a key
# <= kth_key (float64 keys are within a few ulps of exact squared distances: _SLACK).
_SLACK = 1e-12


class _KDTreeSearcher:
    """Candidates from scipy cKDTree (float64), one tree per scene built on first use."""

    def __init__(self, reference: torch.Tensor, offsets: torch.Tensor, workers: int):
        self.points = reference.detach().to("cpu", torch.float64).numpy()
        self.offsets = offsets.tolist()
        self.workers = workers
        self.trees: dict[int, object] = {}

    def _tree(self, scene: int):
        if scene not in self.trees:
            from scipy.spatial import cKDTree

            start, end = self.offsets[scene], self.offsets[scene + 1]
            self.trees[scene] = cKDTree(self.points[start:end], balanced_tree=False,
                                        compact_nodes=False)
        return self.trees[scene]

    def search(self, query: torch.Tensor, scene: torch.Tensor, width: int):
        import numpy as np

        q = query.detach().to("cpu", torch.float64).numpy()
        last = np.full(q.shape[0], np.inf)  # distance of the last candidate
        index = np.full((q.shape[0], width), -1, dtype=np.int64)
        for b, start, end in _scene_runs(scene.cpu(), len(self.offsets) - 1):
            num_ref = self.offsets[b + 1] - self.offsets[b]
            kk = min(width, num_ref)
            if kk == 0:
                continue
            d, i = self._tree(b).query(q[start:end], k=kk, workers=self.workers)
            last[start:end] = d.reshape(end - start, kk)[:, -1]
            index[start:end, :kk] = i.reshape(end - start, kk) + self.offsets[b]
        # scipy's float64 distances are within a few ulps of the exact ones.
        lower = torch.from_numpy(np.square(last) * (1 - 4 * _SLACK)).to(query.device)

        def proves(kth_key: torch.Tensor) -> torch.Tensor:
            return torch.isfinite(lower) & (lower > kth_key)

        return torch.from_numpy(index).to(query.device), proves


def _matmul_epsilon(dtype: torch.dtype, device: torch.device) -> float:
    """Machine epsilon of a float matrix product under the current precision settings."""
    if dtype == torch.float64:
        return torch.finfo(torch.float64).eps
    precision = torch.get_float32_matmul_precision()
    if precision == "medium":  # bfloat16 products allowed
        return 2.0**-7
    tf32 = device.type == "cuda" and torch.backends.cuda.matmul.allow_tf32
    return 2.0**-10 if precision == "high" or tf32 else torch.finfo(torch.float32).eps


def _morton_order(points: torch.Tensor) -> torch.Tensor:
    """Permutation sorting points [m,3] along a Z-order curve (10 bits per axis)."""
    low = points.min(0).values
    extent = (points.max(0).values - low).max().clamp(min=1e-30)
    cells = ((points - low) / extent * 1023).long().clamp_(0, 1023)  # [m,3]
    code = torch.zeros(points.shape[0], dtype=torch.int64, device=points.device)
    for bit in range(10):
        for axis in range(3):
            code |= ((cells[:, axis] >> bit) & 1) << (3 * bit + axis)
    return torch.argsort(code)


class _ChunkedSearcher:
    """Candidates from |q|^2 + |r|^2 - 2 q.r in blocks (one addmm each) + topk, any device.

    The queries of a scene are visited in Z order, so each block is spatially compact, and
    both sides are centred on the block's query mean c. The expansion's rounding error for a
    pair is at most gamma * (|q - c|^2 + |r - c|^2); a reference that could beat the k-th
    key lies within sqrt(kth_key) of q, so |r - c| <= |q - c| + sqrt(kth_key), which bounds
    the error of every competitor (see ``proves``).
    """

    def __init__(self, reference: torch.Tensor, offsets: torch.Tensor, chunk_bytes: int):
        self.dtype = reference.dtype if reference.dtype in (torch.float32, torch.float64) \
            else torch.float32
        self.reference = reference.detach().to(torch.float64)
        self.offsets = offsets.tolist()
        self.chunk_bytes = chunk_bytes
        self.gamma = 64 * _matmul_epsilon(self.dtype, reference.device)

    def search(self, query: torch.Tensor, scene: torch.Tensor, width: int):
        num_query, device = query.shape[0], query.device
        last = torch.full((num_query,), float("inf"), dtype=torch.float64, device=device)
        radius = torch.zeros(num_query, dtype=torch.float64, device=device)  # |q - c|
        index = torch.full((num_query, width), -1, dtype=torch.int64, device=device)
        elem = torch.finfo(self.dtype).bits // 8
        query = query.detach().to(torch.float64)
        for b, start, end in _scene_runs(scene, len(self.offsets) - 1):
            ref_start, ref_end = self.offsets[b], self.offsets[b + 1]
            num_ref = ref_end - ref_start
            kk = min(width, num_ref)
            if kk == 0:
                continue
            rows = start + _morton_order(query[start:end])  # [m_b] rows in Z order
            reference = self.reference[ref_start:ref_end]  # [N_b,3] float64
            # One block: the [block, N_b] squared distances plus topk's working copy.
            block = max(1, self.chunk_bytes // (2 * num_ref * elem))
            for lo in range(0, rows.numel(), block):
                part = rows[lo:lo + block]
                centre = query[part].mean(0)
                q = (query[part] - centre).to(self.dtype)  # [c,3]
                r = (reference - centre).to(self.dtype)  # [N_b,3]
                d2 = torch.addmm((r * r).sum(1)[None], q, r.T, alpha=-2)  # [c,N_b]
                d2 += (q * q).sum(1)[:, None]
                d2_top, i = d2.topk(kk, dim=1, largest=False, sorted=True)
                last[part] = d2_top[:, -1].to(torch.float64)
                radius[part] = q.to(torch.float64).square().sum(1).sqrt()
                index[part, :kk] = i + ref_start
        gamma = self.gamma

        def proves(kth_key: torch.Tensor) -> torch.Tensor:
            reach = radius + kth_key.sqrt() * (1 + 1e-6)  # bounds |r - c| of competitors
            error = gamma * (radius.square() + reach.square())
            return torch.isfinite(last) & (last - error > kth_key * (1 + _SLACK))

        return index, proves


@dataclass
class _Request:
    query: torch.Tensor  # [M,3]
    reference: torch.Tensor  # [N,3]
    query_scene: torch.Tensor  # [M]
    reference_count: torch.Tensor  # [B] reference rows per scene
    k: int
    dtype: torch.dtype


def _exact_from_candidates(req: _Request, searcher) -> tuple[torch.Tensor, torch.Tensor]:
    """Search with growing candidate sets until every row's top k is proven exact.

    Queries go in blocks of ``_ROW_BLOCK`` rows so that the temporaries stay O(block * k).
    """
    num_query = req.query.shape[0]
    device = req.query.device
    distances = torch.full((num_query, req.k), float("inf"), dtype=req.dtype, device=device)
    indices = torch.full((num_query, req.k), -1, dtype=torch.int64, device=device)
    available = req.reference_count[req.query_scene]  # [M] reference rows of each query
    for block_start in range(0, num_query, _ROW_BLOCK):
        rows = torch.arange(block_start, min(block_start + _ROW_BLOCK, num_query),
                            device=device)
        width = req.k + 1
        while rows.numel():
            query = req.query[rows]
            candidates, proves = searcher.search(query, req.query_scene[rows], width)
            key = _distance_key(query, req.reference, candidates)  # [m,width]
            key, candidates = _sort_by_key_then_index(key, candidates)
            top_key, top_index = key[:, :req.k], candidates[:, :req.k]
            # Final when no outside point can reach the k-th key (ties included), or when
            # the candidates are the whole scene.
            done = (available[rows] <= width) | proves(top_key[:, -1])
            distances[rows[done]] = _distance_from_key(top_key[done], req.dtype)
            indices[rows[done]] = top_index[done]
            rows = rows[~done]
            width *= 2
    return distances, indices


def knn(
    query: torch.Tensor,
    reference: torch.Tensor,
    k: int,
    *,
    query_offsets: torch.Tensor | None = None,
    reference_offsets: torch.Tensor | None = None,
    backend: str = "auto",
    chunk_bytes: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact Euclidean k nearest neighbours of each query among the reference points.

    query: [M,3]; reference: [N,3] (same device, floating, finite); k >= 1. With
    ``query_offsets`` / ``reference_offsets`` ([B+1] each, see the package conventions) a
    query of scene b searches only reference rows offsets[b]:offsets[b+1]; indices are global
    reference rows. Returns ``(distances [M,k], indices [M,k] int64)`` sorted ascending by the
    module's result rule (ties by ascending index); missing neighbours (k > reference points
    of that scene, or N = 0) are index -1 and distance +inf. Distances are in the promoted
    dtype of the inputs and carry no gradient (gather the points to differentiate offsets).
    ``backend``: "auto" | "numba" | "grid" | "kdtree" | "chunked" | "brute" | "kdtree_fast" (see
    ``choose_backend``; "kdtree_fast" is not bound by the result rule);
    ``chunk_bytes``: memory budget of one distance block of the chunked backend.
    """
    return knn_named(query, reference, k, query_offsets=query_offsets,
                     reference_offsets=reference_offsets, backend=backend,
                     chunk_bytes=chunk_bytes)


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool):
        raise InputError(f"{name}: expected an integer >= 1, got {value!r}")
    try:
        value = operator.index(value)
    except TypeError:
        raise InputError(f"{name}: expected an integer >= 1, got {value!r}") from None
    if value < 1:
        raise InputError(f"{name}: expected an integer >= 1, got {value!r}")
    return value


def knn_named(
    query: torch.Tensor,
    reference: torch.Tensor,
    k: int,
    *,
    query_offsets: torch.Tensor | None = None,
    reference_offsets: torch.Tensor | None = None,
    backend: str = "auto",
    chunk_bytes: int | None = None,
    names: tuple[str, str, str, str] = ("query", "reference", "query_offsets",
                                        "reference_offsets"),
) -> tuple[torch.Tensor, torch.Tensor]:
    """``knn`` whose error messages call the four inputs by the caller's ``names``."""
    q_name, r_name, qo_name, ro_name = names
    _check_points(q_name, query)
    if reference is not query:  # a self-search checks its points once
        _check_points(r_name, reference)
    if query.device != reference.device:
        raise InputError(f"{r_name}: expected device {query.device}, got {reference.device}")
    k = _positive_int("k", k)
    if chunk_bytes is not None:
        chunk_bytes = _positive_int("chunk_bytes", chunk_bytes)
    if (query_offsets is None) != (reference_offsets is None):
        raise InputError(f"{qo_name}/{ro_name}: give both or neither")
    device = query.device
    q_offsets = _check_offsets(qo_name, query_offsets, query.shape[0], device)
    r_offsets = _check_offsets(ro_name, reference_offsets, reference.shape[0], device)
    if q_offsets.numel() != r_offsets.numel():
        raise InputError(f"{qo_name}/{ro_name}: scene counts differ "
                         f"({q_offsets.numel() - 1} vs {r_offsets.numel() - 1})")
    name = choose_backend(device, backend)
    dtype = torch.promote_types(query.dtype, reference.dtype)
    if query.shape[0] == 0 or reference.shape[0] == 0:
        return (torch.full((query.shape[0], k), float("inf"), dtype=dtype, device=device),
                torch.full((query.shape[0], k), -1, dtype=torch.int64, device=device))
    with torch.no_grad():
        if name == "kdtree_fast":
            return _knn_kdtree_fast(query, reference, k, q_offsets, r_offsets, dtype,
                                    _FAST.get() or _TreeCache())
        if name in ("grid", "numba") and device.type == "cpu":
            return _knn_cells(query, reference, k, q_offsets, r_offsets, dtype, name)
        query_scene = _scene_of_rows(q_offsets)
        if name == "brute":
            return knn_brute_force(query, reference, k, query_scene,
                                   _scene_of_rows(r_offsets), dtype)
        if name in ("kdtree", "grid", "numba"):  # cell searches off the CPU: the kdtree path
            searcher = _KDTreeSearcher(reference, r_offsets, workers=torch.get_num_threads())
        else:
            budget = chunk_bytes or DEFAULT_CHUNK_BYTES.get(device.type,
                                                            DEFAULT_CHUNK_BYTES["cuda"])
            searcher = _ChunkedSearcher(reference, r_offsets, int(budget))
        request = _Request(query, reference, query_scene, r_offsets.diff(), k, dtype)
        return _exact_from_candidates(request, searcher)


def _knn_cells(query: torch.Tensor, reference: torch.Tensor, k: int, q_offsets: torch.Tensor,
               r_offsets: torch.Tensor, dtype: torch.dtype, name: str
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """The cell searches: "grid" (``knn_grid``, numpy) or "numba" (``knn_numba``, compiled),
    then the kdtree path for the queries they could not prove. CPU tensors; same result rule
    as every backend."""
    import numpy as np

    q = query.detach().to("cpu", torch.float64).numpy()
    r = q if reference is query else reference.detach().to("cpu", torch.float64).numpy()
    bounds = q_offsets.tolist(), r_offsets.tolist()
    if name == "numba":
        from odinseg.geometry.knn_numba import numba_knn

        # the kernel rounds the square roots once, to float32 or float64
        rounded = np.float32 if dtype == torch.float32 else np.float64
        roots, rows, left = numba_knn(q, r, k, *bounds, dtype=rounded)
        distances = torch.from_numpy(roots).to(dtype)
    else:
        from odinseg.geometry.knn_grid import grid_knn

        keys, rows, left = grid_knn(q, r, k, *bounds)
        distances = torch.from_numpy(np.sqrt(keys)).to(dtype)
    indices = torch.from_numpy(rows)
    if left.size:
        sub = torch.from_numpy(left)
        query_scene = _scene_of_rows(q_offsets)
        searcher = _KDTreeSearcher(reference, r_offsets, workers=torch.get_num_threads())
        request = _Request(query[sub], reference, query_scene[sub], r_offsets.diff(), k, dtype)
        d, i = _exact_from_candidates(request, searcher)
        distances[sub], indices[sub] = d, i
    return distances, indices

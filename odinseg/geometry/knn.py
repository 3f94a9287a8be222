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
- ``"kdtree"``: scipy ``cKDTree`` per scene (built once per call), queried with parallel
  workers; the default on CPU.
- ``"chunked"``: ``torch.cdist`` (direct differences, no matrix-product expansion) + ``topk``
  over query chunks whose distance block fits a memory budget; the default on CUDA.
- ``"brute"``: the reference: the full float64 distance matrix and a stable sort. Memory
  O(M N); for tests and small inputs.

The fast backends return candidate sets (k + 1 or more neighbours by their own, slightly
inexact, distances); the exact keys of the candidates are recomputed and sorted, and a row is
accepted only when an error bound proves that no point outside its candidate set can enter
its top k (ties at the k-th key included). Rows that fail are searched again with twice as
many candidates (duplicate-heavy or lattice-like clouds), so the result is exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from odinseg.errors import InputError

__all__ = ["knn", "knn_brute_force", "choose_backend", "KNN_BACKENDS"]

KNN_BACKENDS = ("auto", "kdtree", "chunked", "brute")
# Default size of one distance block of the chunked backend.
DEFAULT_CHUNK_BYTES = {"cpu": 128 * 2**20, "cuda": 1024 * 2**20}
# Queries per exactness pass: bounds the candidate temporaries to O(block * k).
_ROW_BLOCK = 1 << 16


def choose_backend(device: torch.device, backend: str = "auto") -> str:
    """The backend that ``knn`` uses for tensors on ``device`` ("auto": kdtree on CPU,
    chunked elsewhere)."""
    if backend not in KNN_BACKENDS:
        raise InputError(f"backend: expected one of {KNN_BACKENDS}, got {backend!r}")
    if backend != "auto":
        return backend
    return "kdtree" if torch.device(device).type == "cpu" else "chunked"


def _check_points(name: str, points: torch.Tensor) -> None:
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{name}: expected shape [N,3], got {list(points.shape)}")
    if not points.is_floating_point():
        raise InputError(f"{name}: expected a floating-point tensor, got {points.dtype}")
    if not bool(torch.isfinite(points).all()):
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
    key = torch.zeros(num_query, num_ref, dtype=torch.float64, device=query.device)
    for axis in range(3):  # same operations, in the same order, as _distance_key
        diff = r[None, :, axis] - q[:, None, axis]  # [M,N]
        key = diff * diff if axis == 0 else key + diff * diff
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


class _KDTreeSearcher:
    """Candidates from scipy cKDTree (float64), one tree per scene built on first use."""

    relative_error = 1e-12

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

    def search(self, query: torch.Tensor, scene: torch.Tensor, width: int
               ) -> tuple[torch.Tensor, torch.Tensor]:
        import numpy as np

        q = query.detach().to("cpu", torch.float64).numpy()
        approx = np.full((q.shape[0], width), np.inf)
        index = np.full((q.shape[0], width), -1, dtype=np.int64)
        for b, start, end in _scene_runs(scene.cpu(), len(self.offsets) - 1):
            num_ref = self.offsets[b + 1] - self.offsets[b]
            kk = min(width, num_ref)
            if kk == 0:
                continue
            d, i = self._tree(b).query(q[start:end], k=kk, workers=self.workers)
            approx[start:end, :kk] = d.reshape(end - start, kk)
            index[start:end, :kk] = i.reshape(end - start, kk) + self.offsets[b]
        device = query.device
        return torch.from_numpy(approx).to(device), torch.from_numpy(index).to(device)


class _ChunkedSearcher:
    """Candidates from chunked direct-difference cdist + topk (any device)."""

    def __init__(self, reference: torch.Tensor, offsets: torch.Tensor, chunk_bytes: int):
        dtype = reference.dtype if reference.dtype in (torch.float32, torch.float64) \
            else torch.float32
        self.reference = reference.detach().to(dtype)
        self.offsets = offsets.tolist()
        self.chunk_bytes = chunk_bytes
        # cdist's direct evaluation is within a few ulps of the exact distance.
        self.relative_error = 64 * torch.finfo(dtype).eps

    def search(self, query: torch.Tensor, scene: torch.Tensor, width: int
               ) -> tuple[torch.Tensor, torch.Tensor]:
        q = query.detach().to(self.reference.dtype)
        approx = q.new_full((q.shape[0], width), float("inf"))
        index = torch.full((q.shape[0], width), -1, dtype=torch.int64, device=q.device)
        elem = self.reference.element_size()
        for b, start, end in _scene_runs(scene, len(self.offsets) - 1):
            ref_start, ref_end = self.offsets[b], self.offsets[b + 1]
            num_ref = ref_end - ref_start
            kk = min(width, num_ref)
            if kk == 0:
                continue
            ref = self.reference[ref_start:ref_end]
            # One block: the [rows, num_ref] distances plus topk's working copy.
            rows = max(1, self.chunk_bytes // (2 * num_ref * elem))
            for lo in range(start, end, rows):
                hi = min(lo + rows, end)
                block = torch.cdist(q[lo:hi], ref, compute_mode="donot_use_mm_for_euclid_dist")
                d, i = block.topk(kk, dim=1, largest=False, sorted=True)
                approx[lo:hi, :kk] = d
                index[lo:hi, :kk] = i + ref_start
        return approx, index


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
            approx, candidates = searcher.search(query, req.query_scene[rows], width)
            key = _distance_key(query, req.reference, candidates)  # [m,width]
            key, candidates = _sort_by_key_then_index(key, candidates)
            top_key, top_index = key[:, :req.k], candidates[:, :req.k]
            # Every point outside the candidate set has approximate distance >= last, so its
            # key is >= lower; the top k is final when lower > the k-th key (ties included).
            last = approx[:, -1].to(torch.float64)
            lower = (last * (1 - searcher.relative_error)).square()
            lower = lower.masked_fill(torch.isinf(last), float("-inf"))
            done = (available[rows] <= width) | (lower > top_key[:, -1])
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
    ``backend``: "auto" | "kdtree" | "chunked" | "brute" (see ``choose_backend``);
    ``chunk_bytes``: memory budget of one distance block of the chunked backend.
    """
    _check_points("query", query)
    _check_points("reference", reference)
    if query.device != reference.device:
        raise InputError(f"reference: expected device {query.device}, got {reference.device}")
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise InputError(f"k: expected an integer >= 1, got {k!r}")
    if (query_offsets is None) != (reference_offsets is None):
        raise InputError("query_offsets/reference_offsets: give both or neither")
    device = query.device
    q_offsets = _check_offsets("query_offsets", query_offsets, query.shape[0], device)
    r_offsets = _check_offsets("reference_offsets", reference_offsets, reference.shape[0],
                               device)
    if q_offsets.numel() != r_offsets.numel():
        raise InputError(f"query_offsets/reference_offsets: scene counts differ "
                         f"({q_offsets.numel() - 1} vs {r_offsets.numel() - 1})")
    name = choose_backend(device, backend)
    dtype = torch.promote_types(query.dtype, reference.dtype)
    if query.shape[0] == 0 or reference.shape[0] == 0:
        return (torch.full((query.shape[0], k), float("inf"), dtype=dtype, device=device),
                torch.full((query.shape[0], k), -1, dtype=torch.int64, device=device))
    with torch.no_grad():
        query_scene = _scene_of_rows(q_offsets)
        if name == "brute":
            return knn_brute_force(query, reference, k, query_scene,
                                   _scene_of_rows(r_offsets), dtype)
        if name == "kdtree":
            searcher = _KDTreeSearcher(reference, r_offsets, workers=torch.get_num_threads())
        else:
            budget = chunk_bytes or DEFAULT_CHUNK_BYTES.get(device.type,
                                                            DEFAULT_CHUNK_BYTES["cuda"])
            searcher = _ChunkedSearcher(reference, r_offsets, int(budget))
        request = _Request(query, reference, query_scene, r_offsets.diff(), k, dtype)
        return _exact_from_candidates(request, searcher)

"""The official ODIN kNN's result rule (pointops2 ``knnquery``), on top of the exact ``knn``.

The official code finds every neighbour list with one CUDA kernel
(``libs/pointops2/src/knnquery/knnquery_cuda_kernel.cu`` of github.com/ayushjain1144/odin):
per query a max-heap of k (squared distance, index) slots, all starting as (1e10, the first
point of the query's scene); the scene's points are scanned in index order and a point
replaces the heap's root only when strictly nearer than it, then sifts down (a child is taken
when it is not smaller than the parent, so equal keys swap); a heap sort ends it. Squared
distances are float32, ``(qx-x)^2 + (qy-y)^2 + (qz-z)^2`` left to right. That gives:

- **short lists**: a scene with n < k points leaves k - n slots at (1e10, the scene's first
  point): its queries get all n points plus k - n copies of that point, at distance
  sqrt(1e10) = 1e5;
- **ties**: when the k-th and (k+1)-th keys are equal, which of the tied points stay is
  decided by the heap's history, not by their index: a nearer point that arrives later
  evicts whichever tied point the sift-downs left at the root. On a lattice this is often
  not the lowest index (``odinseg.geometry.knn``'s rule).

``knnquery`` returns that result. Rows whose k nearest are certified by the exact ``knn``
(the largest official key among its k nearest lies below every other point's key, with a
rounding margin) take them as they are; the others (ties and near-ties at the k-th key) are
re-run through the kernel's heap on the CPU, over only the points that can enter the heap
(a point enters only when nearer than the k-th nearest of the points before it, which is
bounded block by block). Keys are float32 as in the kernel (float64 for float64 inputs: the
float64 runs of the official harness).

Not reproduced: a CUDA build that fuses the kernel's multiply-adds (nvcc's default
``--fmad=true``) can round a key differently from the plain float32 arithmetic here, which
only matters where two keys are within an ulp of each other.
"""

from __future__ import annotations

import numpy as np
import torch

from odinseg.errors import InputError
from odinseg.geometry.knn import knn_named

__all__ = ["KNN_RULES", "SENTINEL_KEY", "knnquery", "knn_with_rule", "official_keys"]

# The kernel's initial squared distance (exactly representable in float32).
SENTINEL_KEY = 1e10
# Every kNN rule a caller can ask for: ours (exact keys, ties by index, missing slots -1) and
# the official kernel's.
KNN_RULES = ("exact", "knnquery")
# Relative bound on the gap between a float32 (float64) kernel key and the exact key.
_KEY_MARGIN = {torch.float32: 1e-6, torch.float64: 1e-12}
# Points per block of the entry bound (at least; at most _BLOCKS blocks a scene), and the cap
# on the keys of one pass (rows x points).
_BLOCK = 16
_BLOCKS = 512
_PASS_KEYS = 1 << 23


def official_keys(query: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """The kernel's squared distances: query [..., 3] against points [..., 3] (broadcast),
    (qx-x)*(qx-x) + (qy-y)*(qy-y) + (qz-z)*(qz-z), each operation rounded in the inputs'
    dtype. Returns [...]."""
    d = query - points
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]


def _sift_down(key: np.ndarray, index: np.ndarray, rows: np.ndarray, size: int) -> None:
    """The kernel's sift-down of the root over heap slots [0, size), in place, for the heaps
    ``rows`` of key / index [T,k]. A child is taken when its key is not smaller than the
    parent's (the kernel returns only on a strictly larger parent). numpy: these are many
    small steps, where torch's per-operation overhead dominates."""
    position = np.zeros(len(rows), dtype=np.int64)
    while len(rows):
        child = 2 * position + 1
        inside = child < size
        rows, position, child = rows[inside], position[inside], child[inside]
        right = np.minimum(child + 1, size - 1)
        child_key, right_key = key[rows, child], key[rows, right]
        take_right = (right > child) & (right_key > child_key)
        child = np.where(take_right, right, child)
        child_key = np.where(take_right, right_key, child_key)
        parent_key = key[rows, position]
        swap = ~(parent_key > child_key)
        rows, position, child = rows[swap], position[swap], child[swap]
        key[rows, position], key[rows, child] = child_key[swap], parent_key[swap]
        index[rows, position], index[rows, child] = index[rows, child], index[rows, position]
        position = child


def _heap_lists(queries: torch.Tensor, points: torch.Tensor, start: int, k: int
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """The kernel's heap for queries [T,3] against one scene's points [N,3] (global rows
    start..start+N-1), in the key dtype, all queries advancing together over the points that
    can enter their heaps. Returns (keys [T,k], indices [T,k]) in heap-sort order."""
    keys_out, index_out = [], []
    num = points.shape[0]
    block_size = max(_BLOCK, -(-num // _BLOCKS))
    rows_per_pass = max(1, _PASS_KEYS // max(num, 1))
    for first in range(0, len(queries), rows_per_pass):
        keys = official_keys(queries[first:first + rows_per_pass, None], points[None])  # [T,N]
        count = keys.shape[0]
        # bound[t, i] >= the heap's root when point i arrives (the k-th smallest key of the
        # points of earlier blocks, sentinels included): only points below it can enter
        running = keys.new_full((count, k), SENTINEL_KEY)
        bounds = []
        for block in range(0, num, block_size):
            bounds.append(running.max(1).values)
            merged = torch.cat([running, keys[:, block:block + block_size]], 1)
            running = merged.topk(k, dim=1, largest=False).values
        entering = keys < torch.stack(bounds, 1).repeat_interleave(block_size, 1)[:, :num]
        # each row's candidates in scan order, [T,C], padded with keys that never enter
        slot = entering.cumsum(1) - 1
        width = int(slot[:, -1].max()) + 1
        slot = torch.where(entering, slot, width)  # the rest go to a spare column
        candidates = torch.zeros(count, width + 1, dtype=torch.int64).scatter_(
            1, slot, torch.arange(num).expand(count, num))[:, :width]
        candidate_keys = keys.new_full((count, width + 1), float("inf")).scatter_(
            1, slot, torch.where(entering, keys, float("inf")))[:, :width]
        candidates, candidate_keys = candidates.numpy(), candidate_keys.numpy()
        heap_key = np.full((count, k), SENTINEL_KEY, dtype=candidate_keys.dtype)
        heap_index = np.full((count, k), start, dtype=np.int64)
        for step in range(width):
            value = candidate_keys[:, step]
            nearer = np.flatnonzero(value < heap_key[:, 0])
            heap_key[nearer, 0] = value[nearer]
            heap_index[nearer, 0] = candidates[nearer, step] + start
            _sift_down(heap_key, heap_index, nearer, k)
        everyone = np.arange(count)
        for last in range(k - 1, 0, -1):  # heap sort: ascending keys
            heap_key[:, [0, last]] = heap_key[:, [last, 0]]
            heap_index[:, [0, last]] = heap_index[:, [last, 0]]
            _sift_down(heap_key, heap_index, everyone, last)
        heap_key, heap_index = torch.from_numpy(heap_key), torch.from_numpy(heap_index)
        keys_out.append(heap_key)
        index_out.append(heap_index)
    return torch.cat(keys_out), torch.cat(index_out)


def knnquery(
    query: torch.Tensor,
    reference: torch.Tensor,
    k: int,
    *,
    query_offsets: torch.Tensor | None = None,
    reference_offsets: torch.Tensor | None = None,
    backend: str = "auto",
    names: tuple[str, str, str, str] = ("query", "reference", "query_offsets", "reference_offsets"),
) -> tuple[torch.Tensor, torch.Tensor]:
    """The official kernel's k neighbours of each query among its scene's reference points.

    query: [M,3]; reference: [N,3]; offsets [B+1] as in ``knn`` (None: one scene). Returns
    ``(distances [M,k], indices [M,k] int64)``: the kernel's neighbour set (module docstring:
    short lists filled with the scene's first reference row at distance 1e5, ties as the
    heap leaves them), distances = sqrt of the kernel's key in the key dtype (float32, or
    float64 for float64 inputs), cast to the promoted input dtype. Rows are nearest first
    (keys equal or an ulp apart in either order). A query whose scene has no
    reference point gets index -1 and distance inf (the kernel would read outside its scene).
    ``backend``: the exact ``knn`` backend that proposes the candidates; ``names``: the inputs'
    names in error messages.
    """
    # the exact k + 1 nearest (float64 keys): the (k+1)-th bounds every point left out
    distances, indices = knn_named(query, reference, k + 1, query_offsets=query_offsets,
                                   reference_offsets=reference_offsets, backend=backend, names=names)
    if reference.shape[0] == 0:
        return distances[:, :k], indices[:, :k]
    out_dtype = distances.dtype
    key_dtype = torch.float64 if out_dtype == torch.float64 else torch.float32
    if query_offsets is None:
        query_offsets = torch.tensor([0, query.shape[0]], device=query.device)
        reference_offsets = torch.tensor([0, reference.shape[0]], device=query.device)
    q, r = query.detach().to(key_dtype), reference.detach().to(key_dtype)
    per_query = query_offsets.diff()
    first = reference_offsets[:-1].repeat_interleave(per_query)  # [M] the scene's first row
    empty = (reference_offsets.diff() == 0).repeat_interleave(per_query)  # [M]
    chosen = indices[:, :k]
    rows = torch.where(chosen >= 0, chosen, first[:, None])
    sentinel = torch.full((), SENTINEL_KEY, dtype=key_dtype, device=q.device)
    keys = torch.where(chosen >= 0, official_keys(q[:, None], r[rows.clamp(max=len(r) - 1)]), sentinel)
    left_out = indices[:, k]
    outside = torch.where(left_out >= 0, official_keys(q.double(), r.double()[left_out.clamp(min=0)]),
                          torch.full((), float("inf"), dtype=torch.float64, device=q.device))
    certain = keys.to(torch.float64).max(1).values < outside * (1 - _KEY_MARGIN[key_dtype])
    uncertain = (~certain & ~empty).nonzero().flatten()
    if uncertain.numel():
        scene = torch.bucketize(uncertain, query_offsets[1:], right=True)  # the scene of each row
        for b in scene.unique().tolist():
            these = uncertain[scene == b]
            start, end = int(reference_offsets[b]), int(reference_offsets[b + 1])
            heap_keys, heap_rows = _heap_lists(q[these].cpu(), r[start:end].cpu(), start, k)
            keys[these], rows[these] = heap_keys.to(keys.device), heap_rows.to(rows.device)
    rows = torch.where(empty[:, None], -1, rows)
    distances = torch.where(empty[:, None], float("inf"), keys.sqrt())
    return distances.to(out_dtype), rows


def knn_with_rule(
    query: torch.Tensor,
    reference: torch.Tensor,
    k: int,
    *,
    rule: str = "exact",
    query_offsets: torch.Tensor | None = None,
    reference_offsets: torch.Tensor | None = None,
    backend: str = "auto",
    names: tuple[str, str, str, str] = ("query", "reference", "query_offsets", "reference_offsets"),
) -> tuple[torch.Tensor, torch.Tensor]:
    """``knn`` (rule "exact": ties by index, missing neighbours -1 / inf) or ``knnquery``
    (rule "knnquery": the official kernel's lists). Same arguments and returns as ``knn``."""
    if rule == "exact":
        return knn_named(query, reference, k, query_offsets=query_offsets,
                         reference_offsets=reference_offsets, backend=backend, names=names)
    if rule == "knnquery":
        return knnquery(query, reference, k, query_offsets=query_offsets,
                        reference_offsets=reference_offsets, backend=backend, names=names)
    raise InputError(f"rule: expected one of {KNN_RULES}, got {rule!r}")

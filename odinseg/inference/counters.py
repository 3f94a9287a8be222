"""Sparse per-point counters on ascending lists of map points: the per-instance votes of the
stream (:mod:`odinseg.inference.streaming`).

A counter set is ``points [n]`` int64 ascending with ``votes [n]`` and ``seen [n]`` uint8 at
those points (zero everywhere else). Two operations, each a torch reference (binary searches,
O(L log n)) and a compiled linear merge (:mod:`odinseg.inference.counters_numba`, with
``pip install 'odinseg[fast]'``), equal element for element; ``counters_impl`` chooses
(numba when installed), ``impl=`` overrides.

- :func:`counters_at`: the counters at other points ``local [L]`` (ascending).
- :func:`add_counters`: the sum of two counter sets on the union of their points, halved
  (rounding up) when a point's ``seen`` reaches ``limit``, so uint8 never overflows.
"""

from __future__ import annotations

import torch

from odinseg.errors import InputError
from odinseg.geometry.knn import numba_available

__all__ = ["merge_sorted", "counters_at", "add_counters", "counters_impl", "COUNTER_IMPLS"]


def merge_sorted(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Union of two ascending int64 sets a [n], b [l] without sorting them again: (union [u]
    ascending, the position [n] of each a in it, the position [l] of each b in it). O(n + l log n)."""
    if a.numel():
        hit = a[torch.searchsorted(a, b).clamp_max(a.shape[0] - 1)] == b
        extra = b[~hit]
    else:
        extra = b
    slots = torch.searchsorted(a, extra) + torch.arange(extra.shape[0])
    is_extra = torch.zeros(a.shape[0] + extra.shape[0], dtype=torch.bool)
    is_extra[slots] = True
    union = torch.empty(is_extra.shape[0], dtype=torch.int64)
    union[slots] = extra
    position_a = torch.nonzero(~is_extra).flatten()
    union[position_a] = a
    return union, position_a, torch.searchsorted(union, b)


def counters_at_reference(points: torch.Tensor, votes: torch.Tensor, seen: torch.Tensor,
                          local: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(votes, seen) [L] uint8 at ``local`` [L] (ascending), 0 where ``points`` has no entry."""
    zero = torch.zeros((), dtype=torch.uint8)
    if points.numel() == 0:
        return torch.zeros_like(local, dtype=torch.uint8), torch.zeros_like(local, dtype=torch.uint8)
    position = torch.searchsorted(points, local).clamp_max(points.shape[0] - 1)
    hit = points[position] == local
    return torch.where(hit, votes[position], zero), torch.where(hit, seen[position], zero)


def add_counters_reference(points: torch.Tensor, votes: torch.Tensor, seen: torch.Tensor,
                           local: torch.Tensor, add_votes: torch.Tensor, add_seen: torch.Tensor,
                           limit: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(points [u] ascending, votes [u], seen [u] uint8): counters (points, votes, seen) plus
    (local, add_votes, add_seen) on the union of the points, halved when some seen >= limit."""
    union, mine, theirs = merge_sorted(points, local)
    total_votes = torch.zeros(union.shape[0], dtype=torch.int16)
    total_seen = torch.zeros(union.shape[0], dtype=torch.int16)
    total_votes[mine] = votes.to(torch.int16)
    total_seen[mine] = seen.to(torch.int16)
    total_votes[theirs] += add_votes.to(torch.int16)
    total_seen[theirs] += add_seen.to(torch.int16)
    if union.numel() and int(total_seen.max()) >= limit:
        total_votes, total_seen = (total_votes + 1) // 2, (total_seen + 1) // 2
    return union, total_votes.to(torch.uint8), total_seen.to(torch.uint8)


def _counters_at_numba(points, votes, seen, local):
    from odinseg.inference.counters_numba import counters_at_sorted

    out_votes, out_seen = counters_at_sorted(points.numpy(), votes.numpy(), seen.numpy(), local.numpy())
    return torch.from_numpy(out_votes), torch.from_numpy(out_seen)


def _add_counters_numba(points, votes, seen, local, add_votes, add_seen, limit):
    from odinseg.inference.counters_numba import add_counters_sorted

    union, total_votes, total_seen = add_counters_sorted(points.numpy(), votes.numpy(), seen.numpy(),
                                                         local.numpy(), add_votes.numpy(), add_seen.numpy(),
                                                         int(limit))
    return torch.from_numpy(union), torch.from_numpy(total_votes), torch.from_numpy(total_seen)


COUNTER_IMPLS = {"reference": (counters_at_reference, add_counters_reference),
                 "numba": (_counters_at_numba, _add_counters_numba)}


def counters_impl(impl: str | None = None) -> str:
    """The implementation used: ``impl``, or "numba" when numba is installed, else "reference"."""
    if impl is None:
        return "numba" if numba_available() else "reference"
    if impl not in COUNTER_IMPLS:
        raise InputError(f"impl: expected one of {sorted(COUNTER_IMPLS)}, got {impl!r}")
    if impl == "numba" and not numba_available():
        raise InputError("impl: 'numba' needs the numba package (pip install 'odinseg[fast]')")
    return impl


def _contiguous(*tensors: torch.Tensor) -> list[torch.Tensor]:
    return [t.contiguous() for t in tensors]


def counters_at(points: torch.Tensor, votes: torch.Tensor, seen: torch.Tensor, local: torch.Tensor,
                *, impl: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """points [n] int64 ascending, votes / seen [n] uint8, local [L] int64 ascending ->
    (votes [L], seen [L]) uint8: the counters at ``local``, 0 where ``points`` has none."""
    return COUNTER_IMPLS[counters_impl(impl)][0](*_contiguous(points, votes, seen, local))


def add_counters(points: torch.Tensor, votes: torch.Tensor, seen: torch.Tensor, local: torch.Tensor,
                 add_votes: torch.Tensor, add_seen: torch.Tensor, limit: int, *,
                 impl: str | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Counters (points [n], votes [n], seen [n]) plus (local [L], add_votes [L], add_seen [L])
    (both point lists int64 ascending, counts uint8) -> (points [u] ascending, votes [u], seen
    [u] uint8) on the union of the points; when some point's summed seen reaches ``limit``
    (<= 255) every count is halved, rounding up."""
    return COUNTER_IMPLS[counters_impl(impl)][1](*_contiguous(points, votes, seen, local, add_votes, add_seen),
                                                 limit)

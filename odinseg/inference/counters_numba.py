"""Compiled linear merges (numba) for :mod:`odinseg.inference.counters`: one walk over two
ascending point lists instead of a binary search per point. Same results as the torch
reference there, element for element (``tests/test_streaming_counters.py``). One thread."""

from __future__ import annotations

import numpy as np

from odinseg.geometry.knn_numba import compile_kernel

__all__ = ["counters_at_sorted", "add_counters_sorted"]


@compile_kernel
def counters_at_sorted(points, votes, seen, local):
    """(votes [L], seen [L]) uint8 at ``local`` [L]: a walk over ``local`` that gallops through
    ``points`` [n] (doubling steps, then bisection), O(L log(n / L + 1))."""
    count = points.shape[0]
    out_votes = np.zeros(local.shape[0], np.uint8)
    out_seen = np.zeros(local.shape[0], np.uint8)
    i = 0
    for j in range(local.shape[0]):
        target = local[j]
        if i < count and points[i] < target:
            step = 1
            while i + step < count and points[i + step] < target:
                step *= 2
            low, high = i + step // 2 + 1, min(i + step, count)  # first point >= target in [low, high]
            while low < high:
                middle = (low + high) // 2
                if points[middle] < target:
                    low = middle + 1
                else:
                    high = middle
            i = low
        if i == count:
            break
        if points[i] == target:
            out_votes[j] = votes[i]
            out_seen[j] = seen[i]
    return out_votes, out_seen


@compile_kernel
def add_counters_sorted(points, votes, seen, local, add_votes, add_seen, limit):
    """(union [u] int64, votes [u], seen [u] uint8): the two counter sets summed on the union of
    their ascending point lists, every count halved (rounding up) when some summed seen >= limit.
    Two walks: the union's size, then the sums."""
    n, m = points.shape[0], local.shape[0]
    size = n + m
    i = j = 0
    while i < n and j < m:
        if points[i] == local[j]:
            size -= 1
            i += 1
            j += 1
        elif points[i] < local[j]:
            i += 1
        else:
            j += 1
    union = np.empty(size, np.int64)
    total_votes = np.empty(size, np.int16)
    total_seen = np.empty(size, np.int16)
    i = j = 0
    top = 0
    for u in range(size):
        if j == m or (i < n and points[i] < local[j]):
            union[u], total_votes[u], total_seen[u] = points[i], votes[i], seen[i]
            i += 1
        elif i == n or local[j] < points[i]:
            union[u], total_votes[u], total_seen[u] = local[j], add_votes[j], add_seen[j]
            j += 1
        else:
            union[u] = points[i]
            total_votes[u] = np.int16(votes[i]) + np.int16(add_votes[j])
            total_seen[u] = np.int16(seen[i]) + np.int16(add_seen[j])
            i += 1
            j += 1
        top = max(top, total_seen[u])
    out_votes = np.empty(size, np.uint8)
    out_seen = np.empty(size, np.uint8)
    halve = top >= limit
    for u in range(size):
        if halve:
            out_votes[u] = (total_votes[u] + 1) // 2
            out_seen[u] = (total_seen[u] + 1) // 2
        else:
            out_votes[u] = total_votes[u]
            out_seen[u] = total_seen[u]
    return union, out_votes, out_seen

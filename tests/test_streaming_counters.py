"""The stream's sparse counters (odinseg.inference.counters): both implementations against
dense rows (numpy), on empty, disjoint, equal, nested and interleaved point lists, lists of
very different lengths (the galloping search), the halving at the vote limit, and a map of
the size a long scan reaches."""

import numpy as np
import pytest
import torch

from odinseg.errors import InputError
from odinseg.geometry.knn import numba_available
from odinseg.inference.counters import COUNTER_IMPLS, add_counters, counters_at, counters_impl

IMPLS = ["reference", pytest.param("numba", marks=pytest.mark.skipif(not numba_available(),
                                                                      reason="numba not installed"))]


def _counters(rng, width, count, max_seen=8):
    points = np.sort(rng.choice(width, count, replace=False)).astype(np.int64)
    seen = rng.integers(1, max_seen + 1, count).astype(np.uint8)
    votes = np.minimum(seen, rng.integers(0, max_seen + 1, count)).astype(np.uint8)
    return points, votes, seen


def _dense(width, points, votes, seen):
    row_votes, row_seen = np.zeros(width, np.int64), np.zeros(width, np.int64)
    row_votes[points], row_seen[points] = votes, seen
    return row_votes, row_seen


def _cases(rng, width):
    """(points, votes, seen) pairs: random sizes plus the edge cases."""
    base = _counters(rng, width, width // 3)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.uint8), np.zeros(0, np.uint8))
    low = _counters(rng, width // 2, width // 4)
    high = tuple(a + width // 2 if k == 0 else a for k, a in enumerate(_counters(rng, width // 2, width // 4)))
    yield empty, empty
    yield base, empty
    yield empty, base
    yield base, base  # the same points
    yield low, high  # disjoint, one after the other
    yield high, low
    yield base, _counters(rng, width, 3)  # a few points into many: long gallops
    yield _counters(rng, width, 3), base
    yield (np.array([width - 1], np.int64), np.ones(1, np.uint8), np.ones(1, np.uint8)), base
    for _ in range(20):
        yield (_counters(rng, width, int(rng.integers(0, width))), _counters(rng, width, int(rng.integers(0, width))))


@pytest.mark.parametrize("impl", IMPLS)
def test_counters_at_equals_dense_rows(impl):
    rng = np.random.default_rng(0)
    width = 500
    for (points, votes, seen), (local, _, _) in _cases(rng, width):
        got_votes, got_seen = counters_at(*(torch.from_numpy(a) for a in (points, votes, seen, local)), impl=impl)
        row_votes, row_seen = _dense(width, points, votes, seen)
        assert got_votes.dtype == got_seen.dtype == torch.uint8
        np.testing.assert_array_equal(got_votes.numpy(), row_votes[local])
        np.testing.assert_array_equal(got_seen.numpy(), row_seen[local])


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("limit", [254, 6])
def test_add_counters_equals_dense_rows(impl, limit):
    """Sum on the union; when a summed seen reaches the limit every count halves, rounding up."""
    rng = np.random.default_rng(1)
    width = 500
    halved = 0
    for (points, votes, seen), (local, add_votes, add_seen) in _cases(rng, width):
        union, got_votes, got_seen = add_counters(
            *(torch.from_numpy(a) for a in (points, votes, seen, local, add_votes, add_seen)), limit, impl=impl)
        expected_votes, expected_seen = (a + b for a, b in zip(_dense(width, points, votes, seen),
                                                                _dense(width, local, add_votes, add_seen)))
        if expected_seen.max(initial=0) >= limit:
            expected_votes, expected_seen = (expected_votes + 1) // 2, (expected_seen + 1) // 2
            halved += 1
        np.testing.assert_array_equal(union.numpy(), np.union1d(points, local))
        assert union.dtype == torch.int64 and got_votes.dtype == got_seen.dtype == torch.uint8
        np.testing.assert_array_equal(got_votes.numpy(), expected_votes[union.numpy()])
        np.testing.assert_array_equal(got_seen.numpy(), expected_seen[union.numpy()])
    assert (halved > 0) == (limit == 6)


@pytest.mark.parametrize("impl", IMPLS)
def test_add_counters_at_the_limit_stays_uint8(impl):
    """Two counter sets of 253 observations each (a merge of two old instances): 506 halves to
    253, no wrap-around; the halving starts exactly at the limit."""
    points = torch.arange(0, 10, 2)
    full = torch.full((5,), 253, dtype=torch.uint8)
    union, votes, seen = add_counters(points, full, full, points, full, full, 254, impl=impl)
    assert torch.equal(union, points) and torch.equal(seen, full) and torch.equal(votes, full)
    one = torch.ones(1, dtype=torch.uint8)  # 253 + 1 reaches the limit exactly: halves
    below = torch.full((1,), 252, dtype=torch.uint8)  # 252 + 1 does not
    assert add_counters(points[:1], full[:1], full[:1], points[:1], one, one, 254, impl=impl)[2].item() == 127
    assert add_counters(points[:1], below, below, points[:1], one, one, 254, impl=impl)[2].item() == 253


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
def test_numba_equals_reference_at_scan_size():
    """A 480-frame scan's sizes: a 230k-point map, a track on 200k of its points, a window on
    86k; both operations identical between the implementations."""
    rng = np.random.default_rng(2)
    width = 230_000
    points, votes, seen = (torch.from_numpy(a) for a in _counters(rng, width, 200_000, max_seen=253))
    local, add_votes, _ = (torch.from_numpy(a) for a in _counters(rng, width, 86_000, max_seen=1))
    ones = torch.ones_like(add_votes)
    for impl_args in [(points, votes, seen, local), (local, add_votes, ones, points)]:
        reference = counters_at(*impl_args, impl="reference")
        fast = counters_at(*impl_args, impl="numba")
        assert all(torch.equal(a, b) for a, b in zip(reference, fast))
    reference = add_counters(points, votes, seen, local, add_votes, ones, 254, impl="reference")
    fast = add_counters(points, votes, seen, local, add_votes, ones, 254, impl="numba")
    assert all(torch.equal(a, b) for a, b in zip(reference, fast))
    assert int(reference[2].max()) <= 127  # 253 + 1 reached the limit: halved


def test_counters_impl_choice():
    assert counters_impl() == ("numba" if numba_available() else "reference")
    assert set(COUNTER_IMPLS) == {"numba", "reference"}
    with pytest.raises(InputError, match="impl: expected one of"):
        counters_impl("dense")

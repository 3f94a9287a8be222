"""Superpoints (Felzenszwalb-Huttenlocher on point graphs) against independent references."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from odinseg.errors import InputError
from odinseg.geometry.superpoints import (
    edge_weights,
    felzenszwalb_graph,
    knn_edges,
    segment_points,
)


def _same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal as partitions (label values may differ)."""
    pairs = np.unique(np.stack([a, b], 1), axis=0)
    return len(pairs) == len(np.unique(a)) == len(np.unique(b))


def _random_graph(rng: np.random.Generator, ties: bool):
    n = int(rng.integers(2, 200))
    e = int(rng.integers(1, 1000))
    a, b = rng.integers(0, n, e), rng.integers(0, n, e)
    keep = a != b
    a, b = a[keep], b[keep]
    w = rng.integers(0, 4, a.shape[0]) / 4.0 if ties else rng.random(a.shape[0]) ** 3
    return n, a, b, w


@pytest.mark.parametrize("ties", [False, True])
def test_contracted_matches_reference_on_random_graphs(ties):
    rng = np.random.default_rng(1 + ties)
    for _ in range(60):
        n, a, b, w = _random_graph(rng, ties)
        k = float(rng.choice([0.01, 0.3, 2.0]))
        min_size = int(rng.choice([1, 3, 20]))
        ref = felzenszwalb_graph(n, a, b, w, k_thresh=k, min_size=min_size, method="reference")
        fast = felzenszwalb_graph(n, a, b, w, k_thresh=k, min_size=min_size, method="contracted")
        np.testing.assert_array_equal(ref, fast)


def _brute_force_fh(n, a, b, w, k, min_size):
    """FH written independently: components as explicit vertex sets, edges sorted stably."""
    comp = {i: {i} for i in range(n)}
    owner = list(range(n))
    internal = dict.fromkeys(range(n), 0.0)
    order = sorted(range(len(w)), key=lambda i: (w[i], i))
    for i in order:
        x, y = owner[a[i]], owner[b[i]]
        if x == y:
            continue
        if w[i] <= min(internal[x] + k / len(comp[x]), internal[y] + k / len(comp[y])):
            comp[x] |= comp.pop(y)
            for v in comp[x]:
                owner[v] = x
            internal[x] = w[i]
    for i in order:
        x, y = owner[a[i]], owner[b[i]]
        if x != y and (len(comp[x]) < min_size or len(comp[y]) < min_size):
            comp[x] |= comp.pop(y)
            for v in comp[x]:
                owner[v] = x
    return np.array(owner)


def test_matches_an_independent_brute_force():
    rng = np.random.default_rng(7)
    for _ in range(30):
        n, a, b, w = _random_graph(rng, ties=bool(rng.integers(0, 2)))
        got = felzenszwalb_graph(n, a, b, w, k_thresh=0.5, min_size=4)
        assert _same_partition(got, _brute_force_fh(n, a, b, w, 0.5, 4))


def test_segment_ids_are_compact_in_first_point_order():
    n, a, b = 6, np.array([0, 2, 4]), np.array([1, 3, 5])
    seg = felzenszwalb_graph(n, a, b, np.zeros(3), k_thresh=1.0, min_size=1)
    np.testing.assert_array_equal(seg, [0, 0, 1, 1, 2, 2])


def test_edge_weights_follow_scannets_convexity_rule():
    # a = origin with normal +z; b to the side with a tilted normal
    points = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    s = np.sqrt(0.5)
    convex = np.array([[0, 0, 1.0], [s, 0, s]])  # b's normal leans away from a: convex
    concave = np.array([[0, 0, 1.0], [-s, 0, s]])
    a, b = np.array([0]), np.array([1])
    w_convex = edge_weights(points, convex, None, a, b, 0.0)
    w_concave = edge_weights(points, concave, None, a, b, 0.0)
    np.testing.assert_allclose(w_convex, (1 - s) ** 2)
    np.testing.assert_allclose(w_concave, 1 - s)
    colors = np.array([[0.0, 0, 0], [1.0, 1, 1]])
    np.testing.assert_allclose(edge_weights(points, convex, colors, a, b, 0.5), (1 - s) ** 2 + 0.5)


def test_knn_edges_match_brute_force():
    rng = np.random.default_rng(3)
    points = rng.random((300, 3))
    a, b = knn_edges(points, 5)
    distance = np.linalg.norm(points[:, None] - points[None], axis=-1)
    np.fill_diagonal(distance, np.inf)
    nearest = np.argsort(distance, axis=1, kind="stable")[:, :5]
    expected = {(min(i, int(j)), max(i, int(j))) for i in range(300) for j in nearest[i]}
    assert set(zip(a.tolist(), b.tolist())) == expected
    assert (a < b).all()
    short_a, _ = knn_edges(points, 5, max_edge_length=0.05)
    assert len(short_a) < len(a)


def _box_corner_cloud(spacing=0.02):
    """Two perpendicular planar patches meeting at a concave edge (floor and wall)."""
    g = np.arange(0, 1, spacing) + spacing / 2
    u, v = np.meshgrid(g, g, indexing="ij")
    floor = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], 1)
    wall = np.stack([u.ravel(), np.zeros(u.size), v.ravel()], 1)
    points = np.concatenate([floor, wall])
    normals = np.concatenate([np.tile([0, 0, 1.0], (len(floor), 1)), np.tile([0, 1.0, 0], (len(wall), 1))])
    labels = np.repeat([0, 1], len(floor))
    return points, normals, labels


def test_perpendicular_planes_become_two_segments():
    points, normals, labels = _box_corner_cloud()
    seg = segment_points(points, normals)
    assert seg.max() + 1 == 2
    assert _same_partition(seg, labels)


def test_colour_edges_split_a_plane_and_small_segments_merge():
    points, normals, _ = _box_corner_cloud()
    floor = points[:, 2] == 0
    points, normals = points[floor], normals[floor]
    colors = np.where((points[:, 0] < 0.5)[:, None], [200, 30, 30], [30, 30, 200]).astype(np.uint8)
    seg = segment_points(points, normals, colors)
    assert _same_partition(seg, (points[:, 0] < 0.5).astype(int))
    # one odd-coloured point: its own component, then merged by the min_size pass
    colors[10] = [0, 255, 0]
    assert segment_points(points, normals, colors, min_size=1).max() + 1 == 3
    assert segment_points(points, normals, colors, min_size=20).max() + 1 == 2


def test_mesh_edges_instead_of_knn():
    points = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0.0]])
    normals = np.tile([0, 0, 1.0], (4, 1))
    seg = segment_points(points, normals, edges=np.array([[0, 1], [2, 3]]), min_size=1)
    np.testing.assert_array_equal(seg, [0, 0, 1, 1])


def test_torch_in_torch_out():
    points, normals, labels = _box_corner_cloud(0.05)
    seg = segment_points(torch.from_numpy(points).float(), torch.from_numpy(normals).float())
    assert isinstance(seg, torch.Tensor) and seg.dtype == torch.int64
    assert _same_partition(seg.numpy(), labels)


@pytest.mark.parametrize("points, normals, colors, kwargs, match", [
    (np.zeros((0, 3)), np.zeros((0, 3)), None, {}, "points: expected at least one point"),
    (np.full((4, 3), np.nan), np.ones((4, 3)), None, {}, "points: expected finite"),
    (np.zeros((4, 2)), np.ones((4, 3)), None, {}, r"points: expected shape \[M,3\]"),
    (np.zeros((4, 3)), np.zeros((4, 3)), None, {}, "normals: expected finite non-zero"),
    (np.zeros((4, 3)), np.ones((3, 3)), None, {}, "normals: expected shape"),
    (np.zeros((4, 3)), np.ones((4, 3)), np.full((4, 3), 2.0), {}, r"colors: floating colours must lie in \[0, 1\]"),
    (np.zeros((4, 3)), np.ones((4, 3)), None, {"k_thresh": 0.0}, "k_thresh: expected a value > 0"),
    (np.zeros((4, 3)), np.ones((4, 3)), None, {"num_neighbors": 0}, "num_neighbors"),
    (np.zeros((4, 3)), np.ones((4, 3)), None, {"edges": np.array([[0, 9]])}, "edges: vertex indices"),
    (np.zeros((4, 3)), np.ones((4, 3)), None, {"method": "fast"}, "method: expected one of"),
])
def test_bad_inputs_raise_one_line_errors(points, normals, colors, kwargs, match):
    with pytest.raises(InputError, match=match) as info:
        segment_points(points, normals, colors, **kwargs)
    assert "\n" not in str(info.value)

"""Superpoints: Felzenszwalb-Huttenlocher graph segmentation of a point cloud.

This is the over-segmentation ScanNet ships with every mesh (its ``Segmentator``: FH on the
vertex graph with normal-based edge weights, ``kThresh`` 0.01, ``segMinVerts`` 20), applied to
a k-nearest-neighbour graph of the points (or to edges the caller gives, e.g. mesh edges),
with an optional colour term in the edge weight.

Edge weight of edge (a, b), a < b (ScanNet's): ``w = 1 - n_a . n_b``, squared when the edge is
convex (``n_b . (p_b - p_a) > 0``), plus ``color_weight * |c_a - c_b| / sqrt(3)`` with colours
in [0, 1]. Edges are processed in ascending weight (ties in edge order): two components merge
when ``w <= min(Int(C1) + k/|C1|, Int(C2) + k/|C2|)`` (Int = largest merged weight inside);
afterwards, in the same order, components smaller than ``min_size`` are merged into their
neighbour.

Two implementations give identical partitions (``tests/test_superpoints.py``):
``"reference"`` is the sequential algorithm line by line; ``"contracted"`` (the default) first
merges all zero-weight edges at once (flat, uniformly coloured surfaces: they always merge)
and drops the edges the sequential loops would skip, then runs the same loops on the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from odinseg.errors import InputError

__all__ = [
    "SuperpointConfig",
    "segment_points",
    "knn_edges",
    "edge_weights",
    "felzenszwalb_graph",
    "FH_METHODS",
]

FH_METHODS = ("contracted", "reference")


@dataclass
class SuperpointConfig:
    """Parameters of :func:`segment_points` (defaults: ScanNet's Segmentator + a colour term)."""

    k_thresh: float = 0.01
    min_size: int = 20
    num_neighbors: int = 6
    max_edge_length: float | None = None
    color_weight: float = 1.0


def _to_numpy(name: str, value, shape_text: str, ndim: int, width: int | None) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    array = np.asarray(value)
    if array.ndim != ndim or (width is not None and array.shape[1] != width):
        raise InputError(f"{name}: expected shape {shape_text}, got {list(array.shape)}")
    return array


def knn_edges(points: np.ndarray, num_neighbors: int,
              max_edge_length: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Undirected k-nearest-neighbour edges of ``points [M,3]``.

    Returns ``(a [E], b [E])`` int64 with a < b, unique pairs sorted by (a, b). A point's own
    copy is skipped; exact duplicates of a point are connected to it. Edges longer than
    ``max_edge_length`` (when given) are dropped.
    """
    from scipy.spatial import cKDTree

    num_points = points.shape[0]
    k = min(num_neighbors + 1, num_points)
    if k < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    tree = cKDTree(points)
    upper = np.inf if max_edge_length is None else float(max_edge_length)
    distances, neighbors = tree.query(points, k=k, distance_upper_bound=upper, workers=-1)
    rows = np.repeat(np.arange(num_points, dtype=np.int64), k)
    cols = neighbors.reshape(-1).astype(np.int64)
    keep = (cols < num_points) & (cols != rows) & np.isfinite(distances.reshape(-1))
    rows, cols = rows[keep], cols[keep]
    a, b = np.minimum(rows, cols), np.maximum(rows, cols)
    key = np.sort(a * num_points + b)
    key = key[np.concatenate([[True], key[1:] != key[:-1]])]  # (np.unique is slow here)
    return key // num_points, key % num_points


def edge_weights(points: np.ndarray, normals: np.ndarray, colors: np.ndarray | None,
                 a: np.ndarray, b: np.ndarray, color_weight: float) -> np.ndarray:
    """ScanNet's normal weight (squared on convex edges) + the colour term, float64 [E].

    points, normals: [M,3] (normals unit length); colors: [M,3] in [0, 1] or None.
    """
    pa, pb = points[a].astype(np.float64), points[b].astype(np.float64)
    na, nb = normals[a].astype(np.float64), normals[b].astype(np.float64)
    direction = pb - pa
    length = np.linalg.norm(direction, axis=1)
    convex = np.einsum("ij,ij->i", nb, direction) > 0  # sign does not need the normalisation
    convex &= length > 0
    weight = 1.0 - np.einsum("ij,ij->i", na, nb)
    weight = np.where(convex, weight * weight, weight)
    if colors is not None and color_weight > 0:
        delta = colors[a].astype(np.float64) - colors[b].astype(np.float64)
        weight = weight + color_weight * np.linalg.norm(delta, axis=1) / np.sqrt(3.0)
    return np.maximum(weight, 0.0)


# ---------------------------------------------------------------------------- sequential


def _find(parent: list[int], x: int) -> int:
    """Root of vertex x in the union-find forest ``parent``, halving the path on the way."""
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


def _union(parent: list[int], size: list[int], x: int, y: int) -> int:
    """Join the components of roots x and y (the larger absorbs the smaller); the new root."""
    if size[x] < size[y]:
        x, y = y, x
    parent[y] = x
    size[x] += size[y]
    return x


def _merge_loop(parent: list[int], size: list[int], threshold: list[float], a: list[int],
                b: list[int], w: list[float], k_thresh: float) -> None:
    """FH's merge loop over sorted edges, in place (``threshold`` = Int(C) + k/|C|)."""
    for i in range(len(a)):
        x, y = _find(parent, a[i]), _find(parent, b[i])
        if x != y and w[i] <= threshold[x] and w[i] <= threshold[y]:
            x = _union(parent, size, x, y)
            threshold[x] = w[i] + k_thresh / size[x]


def _small_loop(parent: list[int], size: list[int], a: list[int], b: list[int], min_size: int) -> None:
    """ScanNet's pass merging components below ``min_size`` along sorted edges, in place."""
    for i in range(len(a)):
        x, y = _find(parent, a[i]), _find(parent, b[i])
        if x != y and (size[x] < min_size or size[y] < min_size):
            _union(parent, size, x, y)


def _roots(parent: list[int]) -> np.ndarray:
    """Root of every vertex of a union-find forest, vectorised pointer jumping."""
    roots = np.asarray(parent, dtype=np.int64)
    while True:
        up = roots[roots]
        if np.array_equal(up, roots):
            return roots
        roots = up


def _fh_reference(num_vertices: int, a: np.ndarray, b: np.ndarray, w: np.ndarray,
                  k_thresh: float, min_size: int) -> np.ndarray:
    """The sequential algorithm (Felzenszwalb & Huttenlocher 2004 + ScanNet's small-segment
    pass) over sorted edges, line by line. Returns the root of every vertex [M]."""
    parent = list(range(num_vertices))
    size = [1] * num_vertices
    _merge_loop(parent, size, [k_thresh] * num_vertices, a.tolist(), b.tolist(), w.tolist(), k_thresh)
    _small_loop(parent, size, a.tolist(), b.tolist(), min_size)
    return _roots(parent)


def _fh_contracted(num_vertices: int, a: np.ndarray, b: np.ndarray, w: np.ndarray,
                   k_thresh: float, min_size: int, chunk: int = 1 << 18) -> np.ndarray:
    """The same result with exact shortcuts.

    1. Zero-weight edges come first and always merge (0 <= Int + k/|C| since k > 0), and
       merging them leaves Int = 0: their connected components are computed at once.
    2. The sequential loops run over chunks of the remaining sorted edges; before each chunk
       the edges they would skip are dropped with array operations: edges inside one
       component (both loops), and in the small pass edges between two components that are
       already large (sizes only grow, so they never merge).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    zero = w == 0
    graph = coo_matrix((np.ones(int(zero.sum())), (a[zero], b[zero])), shape=(num_vertices,) * 2)
    _, component = connected_components(graph, directed=False)
    # a root per component: its smallest vertex
    first = np.full(component.max() + 1, num_vertices, dtype=np.int64)
    np.minimum.at(first, component, np.arange(num_vertices))
    root = first[component]
    size_arr = np.ones(num_vertices, dtype=np.int64)
    size_arr[first] = np.bincount(component)
    rest = np.flatnonzero(~zero)
    parent = root.tolist()
    size = size_arr.tolist()
    threshold = (k_thresh / size_arr.astype(np.float64)).tolist()
    for start in range(0, rest.shape[0], chunk):
        edges = rest[start:start + chunk]
        roots = _roots(parent)
        ra, rb = roots[a[edges]], roots[b[edges]]
        live = ra != rb
        _merge_loop(parent, size, threshold, ra[live].tolist(), rb[live].tolist(),
                    w[edges[live]].tolist(), k_thresh)
    if min_size > 1:
        for start in range(0, a.shape[0], chunk):
            roots = _roots(parent)
            sizes = np.asarray(size, dtype=np.int64)
            ra, rb = roots[a[start:start + chunk]], roots[b[start:start + chunk]]
            live = (ra != rb) & ((sizes[ra] < min_size) | (sizes[rb] < min_size))
            _small_loop(parent, size, ra[live].tolist(), rb[live].tolist(), min_size)
    return _roots(parent)


def felzenszwalb_graph(num_vertices: int, a: np.ndarray, b: np.ndarray, weights: np.ndarray,
                       *, k_thresh: float = 0.01, min_size: int = 20,
                       method: str = "contracted") -> np.ndarray:
    """FH segmentation of a graph: edges (a [E], b [E]) with ``weights [E]`` >= 0.

    Returns segment ids [num_vertices] int64, numbered 0..S-1 in order of each segment's
    smallest vertex. ``method``: "contracted" (default) or "reference" (identical output).
    """
    if method not in FH_METHODS:
        raise InputError(f"method: expected one of {FH_METHODS}, got {method!r}")
    a = np.asarray(a, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    weights = np.asarray(weights, dtype=np.float64)
    if not (a.shape == b.shape == weights.shape) or a.ndim != 1:
        raise InputError(f"edges: expected a, b, weights of one shape [E], got "
                         f"{list(a.shape)}, {list(b.shape)}, {list(weights.shape)}")
    if a.size and (min(a.min(), b.min()) < 0 or max(a.max(), b.max()) >= num_vertices):
        raise InputError(f"edges: vertex indices must lie in [0, {num_vertices})")
    if not np.isfinite(weights).all() or (weights < 0).any():
        raise InputError("weights: expected finite values >= 0")
    if not k_thresh > 0:
        raise InputError(f"k_thresh: expected a value > 0, got {k_thresh}")
    order = np.argsort(weights, kind="stable")
    a, b, weights = a[order], b[order], weights[order]
    run = _fh_reference if method == "reference" else _fh_contracted
    roots = run(num_vertices, a, b, weights, float(k_thresh), int(min_size))
    _, first, inverse = np.unique(roots, return_index=True, return_inverse=True)
    rank = np.empty(first.shape[0], dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(first.shape[0])
    return rank[inverse]


def segment_points(points, normals, colors=None, *, k_thresh: float = 0.01, min_size: int = 20,
                   num_neighbors: int = 6, max_edge_length: float | None = None,
                   color_weight: float = 1.0, edges=None, method: str = "contracted"):
    """Superpoints of a point cloud: FH on its kNN graph (docs/design.md#segments).

    points: [M,3]; normals: [M,3] (normalised here; zero or non-finite rows are an error);
    colors: [M,3] uint8 (0-255) or floating in [0, 1], or None (normal weights only);
    edges: optional [E,2] vertex pairs (e.g. mesh edges) used instead of the kNN graph.
    Torch tensors or numpy arrays. Returns segments [M] int64 (a tensor on the input's device
    for tensor input), numbered 0..S-1 in order of each segment's smallest point index.
    """
    is_tensor = hasattr(points, "detach")
    device = points.device if is_tensor else None
    xyz = _to_numpy("points", points, "[M,3]", 2, 3).astype(np.float64)
    num_points = xyz.shape[0]
    if num_points == 0:
        raise InputError("points: expected at least one point, got an empty [0,3] array")
    if not np.isfinite(xyz).all():
        raise InputError("points: expected finite coordinates, got NaN/inf")
    nrm = _to_numpy("normals", normals, f"[{num_points},3]", 2, 3).astype(np.float64)
    if nrm.shape[0] != num_points:
        raise InputError(f"normals: expected shape [{num_points},3] (one per point), got {list(nrm.shape)}")
    length = np.linalg.norm(nrm, axis=1)
    if not np.isfinite(length).all() or (length <= 1e-12).any():
        raise InputError("normals: expected finite non-zero vectors, got zero or NaN rows")
    nrm = nrm / length[:, None]
    rgb = None
    if colors is not None:
        raw = _to_numpy("colors", colors, f"[{num_points},3]", 2, 3)
        if raw.shape[0] != num_points:
            raise InputError(f"colors: expected shape [{num_points},3] (one per point), got {list(raw.shape)}")
        if raw.dtype == np.uint8:
            rgb = raw.astype(np.float64) / 255.0
        elif np.issubdtype(raw.dtype, np.floating):
            if not np.isfinite(raw).all() or raw.min() < 0 or raw.max() > 1:
                raise InputError("colors: floating colours must lie in [0, 1] (or pass uint8 0-255)")
            rgb = raw.astype(np.float64)
        else:
            raise InputError(f"colors: expected uint8 (0-255) or floating [0, 1], got {raw.dtype}")
    if num_neighbors < 1:
        raise InputError(f"num_neighbors: expected >= 1, got {num_neighbors}")
    if max_edge_length is not None and not max_edge_length > 0:
        raise InputError(f"max_edge_length: expected a length > 0 or None, got {max_edge_length}")
    if color_weight < 0:
        raise InputError(f"color_weight: expected >= 0, got {color_weight}")
    if edges is None:
        a, b = knn_edges(xyz, num_neighbors, max_edge_length)
    else:
        pairs = _to_numpy("edges", edges, "[E,2]", 2, 2).astype(np.int64)
        if pairs.size and (pairs.min() < 0 or pairs.max() >= num_points):
            raise InputError(f"edges: vertex indices must lie in [0, {num_points})")
        a, b = np.minimum(pairs[:, 0], pairs[:, 1]), np.maximum(pairs[:, 0], pairs[:, 1])
        keep = a != b
        a, b = a[keep], b[keep]
    weights = edge_weights(xyz, nrm, rgb, a, b, color_weight)
    segments = felzenszwalb_graph(num_points, a, b, weights, k_thresh=k_thresh,
                                  min_size=min_size, method=method)
    if is_tensor:
        import torch

        return torch.from_numpy(segments).to(device)
    return segments

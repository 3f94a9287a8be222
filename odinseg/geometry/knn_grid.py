"""Exact kNN by a hashed block (grid cell) search, in numpy: the ``"grid"`` backend of
``odinseg.geometry.knn`` (see its module docstring for the result rule it keeps).

Layout. Reference rows are keyed by cell: ``floor((p - origin_b) / h)`` per axis (one origin
per scene b, the minimum corner of that scene's queries and references), linearised as
``((b * D0 + x) * D1 + y) * D2 + z`` and sorted by that key (stably, so within a cell by row).
``T[K]`` = number of references whose key is < K (a dense prefix-count table, or a binary
search over the sorted keys where the grid is too large for a table), so the references of
the cells ``z0 .. z1`` of one (x, y) column are the contiguous run ``T[K(x,y,z0)] ..
T[K(x,y,z1) + 1]`` of the sorted array.

Search. The (2R+1)^3 cells around a query's cell are (2R+1)^2 such runs; queries of one cell
share them. The candidates of a query are those runs in key order; their float64 keys
(``dx*dx + dy*dy + dz*dz`` with d = reference - query, the module's key) are packed with the
candidate's slot in the low bits and sorted, so equal keys come in slot order, which is
ascending row order (runs are visited in key order; when the references are not already in
key order the slots are re-sorted by row first). Truncating the low bits can only swap keys
that differ in those bits; the rows where that could matter are checked against the exact
keys and left to the caller. A query is proven when its k-th key is below the squared
distance from the query to the outside of its block (rounding margin included; keys and
squared distances then differ by a few ulps, covered by a 1e-12 relative slack), or when its
block holds its whole scene. Queries that R = 1 cannot prove are searched again with R = 2;
those that still fail (or whose block holds too many points) are returned as ``left``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["grid_knn"]

_EPS = float(np.finfo(np.float64).eps)
_SLACK = 1e-12
_PAD = 4  # cells of margin around the points (the largest R)
RADII = (1, 2, 4)
# Widths (candidates per query) of the padded blocks; a query with more candidates than the
# last is left to the caller.
WIDTHS = (8, 16, 24, 32, 48, 64, 96, 128, 256, 512, 1024)
# Dense prefix table limit (cells); larger grids search the sorted keys instead.
TABLE_CELLS = 1 << 23
_CELLS_PER_BLOCK = 2048
# Sentinel coordinate: its squared distance to any finite query (|x| < 1e150) is ~1e300,
# finite and above every real key.
_FAR = 1e150


def target_points_per_cell(k: int) -> float:
    """Mean references per occupied cell the cell side aims at (about 2.3 for k = 8: the
    3x3x3 block then proves nearly every query of a voxelised surface)."""
    return 0.22 * max(k, 3) + 0.55


def _occupied(cells: np.ndarray, scene: np.ndarray, side: int) -> int:
    """Occupied cells of a coarse grid [n,3] in 0..side-1 (per scene)."""
    key = ((scene * side + cells[:, 0]) * side + cells[:, 1]) * side + cells[:, 2]
    return int(np.count_nonzero(np.bincount(key)))


def cell_size(reference: np.ndarray, scene: np.ndarray, low: np.ndarray, extent: float,
              k: int) -> float:
    """A cell side for the references [N,3] (scene [N], per-scene minimum corner low [B,3],
    largest scene extent ``extent``): the points-per-cell of a 32^3 and a 16^3 grid give the
    cloud's dimension d (2 for surfaces) and the side where a cell holds about
    ``target_points_per_cell(k)`` points."""
    step = max(1, reference.shape[0] // 65536)
    reference, scene = reference[::step], scene[::step]
    n = reference.shape[0]
    side = 32
    coarse = extent / side * (1 + 1e-9)
    cells = np.clip(np.floor((reference - low[scene]) / coarse), 0, side - 1).astype(np.int64)
    fine = n / _occupied(cells, scene, side)
    half = n / _occupied(cells // 2, scene, side // 2)
    dim = float(np.clip(np.log2(max(half / fine, 1.0)), 1.0, 3.0))
    fine *= step  # points per cell of the whole cloud
    return coarse * (target_points_per_cell(k) / fine) ** (1.0 / dim), dim


class _Grid:
    def __init__(self, query, q_scene, reference, r_scene, low, h, same):
        """``same``: query is reference (one pass over the points)."""
        self.h = h
        single = low.shape[0] == 1

        def cells(points, scene):
            u = []
            for a in range(3):
                shift = low[0, a] if single else low[scene, a]
                u.append((points[:, a] - shift) / h)
            return u

        ur = cells(reference, r_scene)
        uq = ur if same else cells(query, q_scene)
        cr = [np.floor(x) for x in ur]
        cq = cr if same else [np.floor(x) for x in uq]
        hi = [max(cr[a].max(initial=0.0), cq[a].max(initial=0.0)) for a in range(3)]
        self.dims = dims = np.array(hi, dtype=np.int64) + 2 * _PAD + 2
        self.num_scenes = low.shape[0]
        self.total = self.num_scenes * int(dims[0]) * int(dims[1]) * int(dims[2])
        # distance (in cells) from each query to the nearest face of its cell
        near = None
        for a in range(3):
            f = uq[a] - cq[a]
            f = np.minimum(f, 1.0 - f)
            near = f if near is None else np.minimum(near, f)
        self.near = near
        rkey = self.key(cr, r_scene)
        self.qkey = rkey if same else self.key(cq, q_scene)
        n = reference.shape[0]
        if n < 2 or bool(np.all(rkey[1:] >= rkey[:-1])):
            self.perm = None
            self.rkey = rkey
            sorted_ref = reference
        else:
            self.perm = np.argsort(rkey, kind="stable")
            self.rkey = rkey[self.perm]
            sorted_ref = reference[self.perm]
        pad = np.full(max(WIDTHS) + 2, _FAR)
        self.coords = [np.concatenate([sorted_ref[:, a], pad]) for a in range(3)]
        if self.perm is not None:
            self.perm_ext = np.concatenate([self.perm, n + np.arange(max(WIDTHS) + 2)])
            self.ref_coords = [np.concatenate([reference[:, a], pad]) for a in range(3)]
        self.num_ref = n
        change = np.flatnonzero(self.rkey[1:] != self.rkey[:-1]) + 1
        self.occupied = int(change.size + (n > 0))
        if self.total + 1 <= TABLE_CELLS and self.total <= 32 * (n + query.shape[0]) + (1 << 16):
            table = np.zeros(self.total + 1, dtype=np.int32 if n < 2**31 else np.int64)
            if n:
                starts = np.concatenate([[0], change])
                table[self.rkey[starts] + 1] = np.diff(np.append(starts, n))
            np.cumsum(table, out=table)
            self.table = table
        else:
            self.table = None

    def key(self, cells: list[np.ndarray], scene: np.ndarray) -> np.ndarray:
        """Linear key of float cell coordinates (per axis [n], without the pad)."""
        d = self.dims
        key = cells[0].astype(np.int64)
        key += _PAD
        if self.num_scenes > 1:
            key += scene * d[0]
        key *= d[1]
        key += cells[1].astype(np.int64)
        key += _PAD
        key *= d[2]
        key += cells[2].astype(np.int64)
        key += _PAD
        return key

    def count_below(self, keys: np.ndarray) -> np.ndarray:
        """Number of references whose cell key is < each of ``keys`` (int64)."""
        if self.table is not None:
            return self.table[keys].astype(np.int64)
        return np.searchsorted(self.rkey, keys, side="left")


def _positions(start: np.ndarray, count: np.ndarray, width: int, num_ref: int) -> np.ndarray:
    """Concatenated runs [start, start + count) of each row ([c,J]) as [c,width] positions
    (ascending), padded with the sentinel row num_ref."""
    cells = start.shape[0]
    flat_count = count.ravel()
    size = int(flat_count.sum())
    total = count.sum(axis=1)
    before = np.cumsum(flat_count) - flat_count  # [c*J] first flat slot of each run
    flat = np.repeat(start.ravel() - before, flat_count)
    flat += np.arange(size)
    dest = np.repeat(np.arange(cells) * width - (np.cumsum(total) - total), total)
    dest += np.arange(size)
    pos = np.full(cells * width, num_ref, dtype=np.int64)
    pos[dest] = flat
    return pos.reshape(cells, width)


def _search_block(g: _Grid, qx, qy, qz, cell_of, start, count, width, k, bound_sq,
                  whole_scene):
    """One padded block. qx/qy/qz [m] query coordinates; cell_of [m] row of the query's cell
    in start/count [c,J]. Returns (proven [m], keys [m,k], sorted rows [m,k])."""
    pos = _positions(start, count, width, g.num_ref)  # [c,W] ascending
    if g.perm is None:
        rows = pos
        cx, cy, cz = (np.take(c, pos) for c in g.coords)
    else:
        rows = np.take(g.perm_ext, pos)
        rows.sort(axis=1)  # slot order = row order, for the tie-break
        cx, cy, cz = (np.take(c, rows) for c in g.ref_coords)
    dx = cx[cell_of]
    dx -= qx[:, None]
    dx *= dx
    dy = cy[cell_of]
    dy -= qy[:, None]
    dy *= dy
    key = dx
    key += dy
    dz = cz[cell_of]
    dz -= qz[:, None]
    dz *= dz
    key += dz  # (dx*dx + dy*dy) + dz*dz, as the module's key
    bits = max(1, (width - 1).bit_length())
    low = (1 << bits) - 1
    packed = key.view(np.int64) & ~np.int64(low)
    packed |= np.arange(width, dtype=np.int64)
    packed.sort(axis=1)
    top = packed[:, :k + 1]
    m = top.shape[0]
    flat = (top & low) + (np.arange(m) * width)[:, None]  # [m,k+1] into key / rows
    exact = key.ravel()[flat]
    found = np.take(rows.ravel(), (top & low) + (cell_of * width)[:, None])
    kth = exact[:, k - 1]
    proven = (kth < bound_sq) | whole_scene
    # Keys that share their high bits are ordered by slot: check they are ascending.
    if k > 1:
        proven &= (exact[:, 1:k] >= exact[:, :k - 1]).all(axis=1)
    # A k-th key whose high bits continue past the k-th slot: no later candidate with the
    # same high bits may hold a smaller exact key.
    shared = (top[:, k] >> bits) == (top[:, k - 1] >> bits)
    check = np.flatnonzero(shared & proven)
    if check.size:
        sub = key[check]
        same = (sub.view(np.int64) >> bits) == (top[check, k - 1] >> bits)[:, None]
        bad = (same & (sub < kth[check, None])).any(axis=1)
        proven[check[bad]] = False
    return proven, exact[:, :k], found[:, :k]


def _search(g: _Grid, query: np.ndarray, q_scene: np.ndarray, order: np.ndarray, k: int,
            radius: int, scene_count: np.ndarray, keys: np.ndarray, rows_out: np.ndarray,
            margin: float) -> np.ndarray:
    """Search the queries ``order`` (sorted by cell key) with blocks of radius ``radius``;
    writes proven rows into keys / rows_out and returns the unproven queries (sorted)."""
    if order.size == 0:
        return order
    qkey = g.qkey[order]
    change = np.flatnonzero(qkey[1:] != qkey[:-1]) + 1
    first = np.concatenate([[0], change])  # [c] first query (in order) of each cell
    per_cell = np.diff(np.append(first, order.size))
    cell_of_query = np.repeat(np.arange(first.size), per_cell)
    span = 2 * radius + 1
    dims = g.dims
    base = qkey[first] - radius * (dims[1] * dims[2] + dims[2] + 1)  # cell (x-R, y-R, z-R)
    column = (np.arange(span)[:, None] * dims[1] + np.arange(span)[None, :]).ravel() * dims[2]
    low_key = base[:, None] + column  # [c,J]
    start = g.count_below(low_key)
    count = g.count_below(low_key + span) - start
    total = count.sum(axis=1)  # [c]
    bound = (g.near[order] + radius) * g.h
    bound_sq = np.square(np.maximum(bound - margin, 0.0)) * (1 - _SLACK)
    whole = total[cell_of_query] >= scene_count[q_scene[order]]
    unproven = np.zeros(order.size, dtype=bool)
    unproven[total[cell_of_query] > WIDTHS[-1]] = True
    lower = 0
    for width in WIDTHS:
        cells = np.flatnonzero((total > lower) & (total <= width) | ((total == 0) & (lower == 0)))
        lower = width
        width = max(width, k + 1)
        for b0 in range(0, cells.size, _CELLS_PER_BLOCK):
            block = cells[b0:b0 + _CELLS_PER_BLOCK]
            n_q = per_cell[block]
            local = np.repeat(np.arange(block.size), n_q)
            at = np.repeat(first[block] - np.cumsum(n_q) + n_q, n_q) + np.arange(n_q.sum())
            q_rows = order[at]
            proven, key, found = _search_block(
                g, query[q_rows, 0], query[q_rows, 1], query[q_rows, 2], local,
                start[block], count[block], width, k, bound_sq[at], whole[at])
            done = q_rows[proven]
            keys[done] = key[proven]
            rows_out[done] = found[proven]
            unproven[at[~proven]] = True
    return order[unproven]


def grid_knn(query: np.ndarray, reference: np.ndarray, k: int, q_bounds: list[int],
             r_bounds: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact kNN of float64 query [M,3] among reference [N,3] (scenes by the bounds [B+1]).

    Returns (keys [M,k] float64 exact keys, rows [M,k] int64 reference rows (-1 / inf where
    the scene has fewer than k), left [L] query rows not proven here, to be searched by the
    caller)."""
    num_query, num_ref = query.shape[0], reference.shape[0]
    num_scenes = len(q_bounds) - 1
    keys = np.full((num_query, k), np.inf)
    rows = np.full((num_query, k), -1, dtype=np.int64)
    q_scene = np.repeat(np.arange(num_scenes), np.diff(q_bounds))
    r_scene = np.repeat(np.arange(num_scenes), np.diff(r_bounds))
    low = np.zeros((num_scenes, 3))
    extent = 0.0
    for b in range(num_scenes):
        parts = [x for x in (query[q_bounds[b]:q_bounds[b + 1]],
                             reference[r_bounds[b]:r_bounds[b + 1]]) if x.shape[0]]
        if not parts:
            continue
        lo = np.minimum.reduce([x.min(0) for x in parts])
        hi = np.maximum.reduce([x.max(0) for x in parts])
        low[b] = lo
        extent = max(extent, float((hi - lo).max()))
    everything = np.arange(num_query)
    if num_ref == 0 or not extent > 0 or not np.isfinite(extent):
        return keys, rows, everything
    h, dim = cell_size(reference, r_scene, low, extent, k)
    h = max(h, extent * 2.0**-19)
    if num_scenes * (extent / h + 2 * _PAD + 3) ** 3 >= 2.0**60:
        return keys, rows, everything
    same = query is reference
    g = _Grid(query, q_scene, reference, r_scene, low, h, same)
    scene_count = np.diff(r_bounds)
    if same and g.perm is None:
        order = everything
    elif same:
        order = g.perm
    else:
        order = np.argsort(g.qkey, kind="stable")

    def margin_of(grid):
        # Rounding of (p - low) / h: a few ulps of the coordinates and of the cell coordinates.
        return 16 * _EPS * (max(np.abs(query).max(initial=0.0),
                                np.abs(reference).max(initial=0.0))
                            + grid.h * float(grid.dims.max() + 1))

    # Tune the side on a sample of the queries: the 3x3x3 block proves a query when its k-th
    # distance is below the distance to the block's outside (at least h), so h is set a
    # little above the sample's 90th percentile of k-th distances.
    sample = order[::max(1, order.size // 512)]
    if order.size > 4096:
        sample_keys = np.full((num_query, k), np.inf)
        sample_rows = np.full((num_query, k), -1, dtype=np.int64)
        rest = sample
        for radius in RADII:
            rest = _search(g, query, q_scene, rest, k, radius, scene_count, sample_keys,
                           sample_rows, margin_of(g))
        kth = sample_keys[sample, k - 1]
        kth = np.sqrt(kth[(kth < 1e299) & (sample_rows[sample, k - 1] < num_ref)])
        if kth.size >= 32:
            tuned = 1.08 * float(np.quantile(kth, 0.9))
            # (small k: a side below the default buys nothing, blocks are at least 8 wide)
            if tuned > 0 and (tuned > 1.03 * g.h or tuned < 0.8 * g.h and k >= 6) \
                    and num_scenes * (extent / tuned + 2 * _PAD + 3) ** 3 < 2.0**60:
                g = _Grid(query, q_scene, reference, r_scene, low, tuned, same)
                if not same:
                    order = np.argsort(g.qkey, kind="stable")
                elif g.perm is None:
                    order = everything
                else:
                    order = g.perm
    margin = margin_of(g)
    for radius in RADII:
        order = _search(g, query, q_scene, order, k, radius, scene_count, keys, rows, margin)
    none = rows >= num_ref  # sentinel slots (past the last reference): none
    rows[none] = -1
    keys[none] = np.inf
    return keys, rows, order

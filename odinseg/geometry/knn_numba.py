"""Exact kNN by a lattice (cell) search in compiled loops (numba): the ``"numba"`` backend of
``odinseg.geometry.knn``, the CPU default when numba is installed (``pip install
'odinseg[fast]'``). It keeps the result rule of that module's docstring bit for bit: the key
is ``dx*dx + dy*dy + dz*dz`` in float64 with d = reference - query, evaluated in that order
(numba compiles without fast-math, so no reassociation or fused multiply-add), and ties are
ordered by ascending row.

Layout (one scene at a time, own origin ``low`` = the minimum corner of its queries and
references, own cell side h: SIDE_FACTOR x ``knn_grid.cell_size``). Point p lies in cell
``floor((p - low) * (1 / h))`` per axis, linear key ``(x * Dy + y) * Dz + z``. The references
are counting-sorted by key into a dense prefix-count table (cells of one z column are then one
contiguous run), or, when the grid has more than TABLE_CELLS_PER_POINT cells a point (plus
TABLE_CELLS), bucketed by an open-addressing hash table of the occupied cells (O(N) memory
for any extent, slower lookups). Within a cell, rows ascend.

Search. Queries are grouped by cell; each group lists the occupied cells of the 3x3x3 block
around its cell once (three consecutive runs per z column). Each query takes a threshold
(GUESS_FACTOR x the previous query's k-th key: neighbouring queries have similar ones) and
computes the keys of the block's cells whose squared distance from it is within the
threshold, keeping those <= threshold in a candidate buffer without a branch per reference
(each key is written, the count advances by the comparison); with fewer than k kept, the
threshold doubles and the block is read again (at most until it is read whole). The kept
candidates (about 10 a query on voxel centres) are then ordered into a (key, row) k-best
list (for k = 8 by a sorting network in registers, else by sorted insertion). Every
reference not kept has a key above the threshold, hence above the k-th key: ties at the k-th
key are always kept, so the lowest-row rule holds. A query is proven when
its k-th key is below the squared distance from the query to the outside of the block (a
rounding margin and a 1e-12 relative slack included, as in ``knn_grid``; all bounds in
squared metres), or when the block holds its whole scene; otherwise it reads the next ring
of cells (5^3, 7^3, 9^3 blocks) into its list by sorted insertion. Queries still unproven
after ``MAX_RING`` (isolated points, very uneven density) are returned as ``left`` for the
caller's kdtree path, so the result is exact for every input. One thread.
"""

from __future__ import annotations

import numba
import numpy as np

from odinseg.geometry.knn_grid import target_points_per_cell

__all__ = ["numba_knn", "compile_kernel"]

_EPS = float(np.finfo(np.float64).eps)
_SLACK = 1e-12
MAX_RING = 4  # the largest block read is (2 * MAX_RING + 1)^3 cells
# Cell side: this multiple of ``knn_grid.cell_size`` (about 2.3 points a cell for k = 8), so
# a cell of a voxelised surface holds about 9 points. Fewer, fuller cells are faster here:
# the cells beyond the k-th key are skipped whole, and lookups are per cell (measured at the
# model's voxel levels: 1.5x to 3x the density side within 10 % of the fastest).
SIDE_FACTOR = 2.0
# A dense key table (8 bytes a cell) up to this many cells per point plus TABLE_CELLS;
# larger grids hash their occupied cells (O(N) memory, slower lookups).
TABLE_CELLS_PER_POINT = 8
TABLE_CELLS = 1 << 21
_NONE = np.iinfo(np.int64).max  # row of an empty k-best slot (after every real row)
# A query's first threshold: this multiple of the previous query's k-th key (on voxel centres
# about 10 references a query within it, and a few % of the queries reading their block twice).
GUESS_FACTOR = 1.4


def compile_kernel(function=None, **options):
    """njit with an on-disk cache; without a writable cache location (a read-only install,
    no home folder) numba refuses ``cache=True``, and the kernel is compiled each process."""
    if function is None:
        return lambda f: compile_kernel(f, **options)
    try:
        return numba.njit(cache=True, nogil=True, **options)(function)
    except RuntimeError:
        return numba.njit(nogil=True, **options)(function)


@compile_kernel(inline="always")
def _hash_slot(key, mask):
    """Slot of an int64 cell key in a table of mask + 1 (a power of two) slots."""
    mixed = key * -7046029254386353131  # multiply-xorshift mixing (int64 products wrap)
    mixed ^= mixed >> 32
    mixed *= -4658895280553007687
    mixed ^= mixed >> 29
    return mixed & mask


@compile_kernel
def _bucket(cx, cy, cz, dims_y, dims_z):
    """Number the cells [n] of integer coordinates cx/cy/cz by first appearance.

    Returns (table_keys [T], table_cells [T]: the hash table, -1 = empty slot; starts [C+1]:
    cell c's rows are order[starts[c]:starts[c + 1]]; order [n]: rows by cell, ascending within
    a cell)."""
    n = cx.shape[0]
    size = 16
    while size < 2 * n:
        size *= 2
    mask = size - 1
    table_keys = np.full(size, -1, np.int64)
    table_cells = np.empty(size, np.int64)
    cell_of = np.empty(n, np.int64)
    counts = np.zeros(n + 1, np.int64)
    cells = 0
    for i in range(n):
        key = (cx[i] * dims_y + cy[i]) * dims_z + cz[i]
        slot = _hash_slot(key, mask)
        while table_keys[slot] != -1 and table_keys[slot] != key:
            slot = (slot + 1) & mask
        if table_keys[slot] == -1:
            table_keys[slot] = key
            table_cells[slot] = cells
            cells += 1
        cell = table_cells[slot]
        cell_of[i] = cell
        counts[cell + 1] += 1
    starts = np.cumsum(counts[:cells + 1])
    fill = starts[:cells].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        cell = cell_of[i]
        order[fill[cell]] = i
        fill[cell] += 1
    return table_keys, table_cells, starts, order


@compile_kernel(inline="always")
def _find(table_keys, table_cells, key):
    """The cell number of a key, -1 when no reference lies in it."""
    mask = table_keys.shape[0] - 1
    slot = _hash_slot(key, mask)
    while True:
        found = table_keys[slot]
        if found == key:
            return table_cells[slot]
        if found == -1:
            return -1
        slot = (slot + 1) & mask


@compile_kernel(inline="always")
def _scan(first, last, xs, ys, zs, rows, qx, qy, qz, best_key, best_row, filled, buffer):
    """Insert the sorted references first..last-1 into the (key, row) k-best lists, of
    which ``filled`` slots are taken; returns the new count."""
    k = best_key.shape[0]
    count = last - first
    for j in range(count):  # keys first (a loop without branches: vectorised)
        dx = xs[first + j] - qx
        dy = ys[first + j] - qy
        dz = zs[first + j] - qz
        buffer[j] = dx * dx + dy * dy + dz * dz  # the module's key, in its order
    for j in range(count):
        key = buffer[j]
        row = rows[first + j]
        if filled < k:
            slot = filled
            filled += 1
        else:
            worst = best_key[k - 1]
            if key > worst or (key == worst and row > best_row[k - 1]):
                continue
            slot = k - 1
        while slot > 0 and best_key[slot - 1] > key:
            best_key[slot] = best_key[slot - 1]
            best_row[slot] = best_row[slot - 1]
            slot -= 1
        while slot > 0 and best_key[slot - 1] == key and best_row[slot - 1] > row:  # ties
            best_key[slot] = best_key[slot - 1]
            best_row[slot] = best_row[slot - 1]
            slot -= 1
        best_key[slot] = key
        best_row[slot] = row
    return filled


@compile_kernel(inline="always")
def _collect(first, last, xs, ys, zs, rows, qx, qy, qz, threshold, cand_key, cand_row,
             collected):
    """Append the references first..last-1 whose key is <= threshold to cand_key / cand_row
    (written unconditionally, kept by advancing the count: no branch per reference);
    returns the new count."""
    for j in range(first, last):
        dx = xs[j] - qx
        dy = ys[j] - qy
        dz = zs[j] - qz
        key = dx * dx + dy * dy + dz * dz  # the module's key, in its order
        cand_key[collected] = key
        cand_row[collected] = rows[j]
        collected += key <= threshold
    return collected


@compile_kernel(inline="always")
def _select(cand_key, cand_row, count, best_key, best_row):
    """The (key, row) k-best lists [k] (sorted; inf / _NONE where fewer) of the ``count``
    collected candidates; returns how many slots are taken. The insertion is ``_scan``'s,
    written out on purpose: shared as one inlined helper, the 2 cm self-search of
    ``benchmarks/knn.py`` took 187 ms of CPU instead of 119."""
    k = best_key.shape[0]
    best_key[:] = np.inf
    best_row[:] = _NONE
    filled = 0
    for j in range(count):
        key = cand_key[j]
        row = cand_row[j]
        if filled < k:
            slot = filled
            filled += 1
        else:
            worst = best_key[k - 1]
            if key > worst or (key == worst and row > best_row[k - 1]):
                continue
            slot = k - 1
        while slot > 0 and (best_key[slot - 1] > key
                            or (best_key[slot - 1] == key and best_row[slot - 1] > row)):
            best_key[slot] = best_key[slot - 1]
            best_row[slot] = best_row[slot - 1]
            slot -= 1
        best_key[slot] = key
        best_row[slot] = row
    return filled


@compile_kernel(inline="always")
def _exchange(key_a, row_a, key_b, row_b):
    """The (key, row) pairs a and b in (key, row) order, without a branch (min, max and
    conditional moves)."""
    swap = (key_b < key_a) | ((key_b == key_a) & (row_b < row_a))
    return (min(key_a, key_b), row_b if swap else row_a,
            max(key_a, key_b), row_a if swap else row_b)


@compile_kernel
def _select8(cand_key, cand_row, count, best_key, best_row):
    """``_select`` for k = 8, the model's k: the first eight candidates (empty slots inf /
    _NONE) ordered by a sorting network of 19 exchanges held in registers, then each further
    candidate that beats the eighth replaces it and moves down by exchanges. Same result as
    ``_select``, 0.87x of the kernel's time at 8 cm. Compiled apart on purpose: inlined into
    ``_search`` the kernel was 7 % slower, and loading the candidates through an inlined
    helper that takes the arrays added two reference-count calls per load (2.4x slower)."""
    k0 = cand_key[0] if 0 < count else np.inf
    r0 = cand_row[0] if 0 < count else _NONE
    k1 = cand_key[1] if 1 < count else np.inf
    r1 = cand_row[1] if 1 < count else _NONE
    k2 = cand_key[2] if 2 < count else np.inf
    r2 = cand_row[2] if 2 < count else _NONE
    k3 = cand_key[3] if 3 < count else np.inf
    r3 = cand_row[3] if 3 < count else _NONE
    k4 = cand_key[4] if 4 < count else np.inf
    r4 = cand_row[4] if 4 < count else _NONE
    k5 = cand_key[5] if 5 < count else np.inf
    r5 = cand_row[5] if 5 < count else _NONE
    k6 = cand_key[6] if 6 < count else np.inf
    r6 = cand_row[6] if 6 < count else _NONE
    k7 = cand_key[7] if 7 < count else np.inf
    r7 = cand_row[7] if 7 < count else _NONE
    k0, r0, k2, r2 = _exchange(k0, r0, k2, r2)
    k1, r1, k3, r3 = _exchange(k1, r1, k3, r3)
    k4, r4, k6, r6 = _exchange(k4, r4, k6, r6)
    k5, r5, k7, r7 = _exchange(k5, r5, k7, r7)
    k0, r0, k4, r4 = _exchange(k0, r0, k4, r4)
    k1, r1, k5, r5 = _exchange(k1, r1, k5, r5)
    k2, r2, k6, r6 = _exchange(k2, r2, k6, r6)
    k3, r3, k7, r7 = _exchange(k3, r3, k7, r7)
    k0, r0, k1, r1 = _exchange(k0, r0, k1, r1)
    k2, r2, k3, r3 = _exchange(k2, r2, k3, r3)
    k4, r4, k5, r5 = _exchange(k4, r4, k5, r5)
    k6, r6, k7, r7 = _exchange(k6, r6, k7, r7)
    k2, r2, k4, r4 = _exchange(k2, r2, k4, r4)
    k3, r3, k5, r5 = _exchange(k3, r3, k5, r5)
    k1, r1, k4, r4 = _exchange(k1, r1, k4, r4)
    k3, r3, k6, r6 = _exchange(k3, r3, k6, r6)
    k1, r1, k2, r2 = _exchange(k1, r1, k2, r2)
    k3, r3, k4, r4 = _exchange(k3, r3, k4, r4)
    k5, r5, k6, r6 = _exchange(k5, r5, k6, r6)
    for j in range(8, count):
        key, row = cand_key[j], cand_row[j]
        if key > k7 or (key == k7 and row > r7):
            continue
        k7, r7 = key, row
        k6, r6, k7, r7 = _exchange(k6, r6, k7, r7)
        k5, r5, k6, r6 = _exchange(k5, r5, k6, r6)
        k4, r4, k5, r5 = _exchange(k4, r4, k5, r5)
        k3, r3, k4, r4 = _exchange(k3, r3, k4, r4)
        k2, r2, k3, r3 = _exchange(k2, r2, k3, r3)
        k1, r1, k2, r2 = _exchange(k1, r1, k2, r2)
        k0, r0, k1, r1 = _exchange(k0, r0, k1, r1)
    best_key[0], best_key[1], best_key[2], best_key[3] = k0, k1, k2, k3
    best_key[4], best_key[5], best_key[6], best_key[7] = k4, k5, k6, k7
    best_row[0], best_row[1], best_row[2], best_row[3] = r0, r1, r2, r3
    best_row[4], best_row[5], best_row[6], best_row[7] = r4, r5, r6, r7
    return min(count, 8)


@compile_kernel(inline="always")
def _gap(offset, below, above):
    """Distance in cells along one axis from a query to the cell ``offset`` cells from its
    own; below / above: its distances to its own cell's lower / upper face."""
    if offset < 0:
        return below - offset - 1
    if offset > 0:
        return above + offset - 1
    return 0.0


@compile_kernel(inline="always")
def _run(key, dense, table, hash_keys, hash_cells):
    """(first, last) positions in the sorted references of the cell with linear ``key``:
    table = prefix counts by key (dense) or run starts by cell number (hashed)."""
    if dense:
        return table[key], table[key + 1]
    cell = _find(hash_keys, hash_cells, key)
    if cell < 0:
        return 0, 0
    return table[cell], table[cell + 1]


@compile_kernel(inline="always")
def _cell_of(x, low, inv_h):
    """Float cell coordinate (x - low) * inv_h and its floor; the one formula for both sides
    (a product: the rounding margin covers its one more rounding, and it is cheaper than a
    division)."""
    u = (x - low) * inv_h
    return u, np.int64(np.floor(u))


@compile_kernel
def _counting_sort(keys, size):
    """Rows [n] ordered by keys [n] in 0..size-1, ascending rows within a key; and the
    prefix counts [size + 1] (row positions of key c: table[c]..table[c + 1])."""
    table = np.zeros(size + 1, np.int64)
    for key in keys:
        table[key] += 1
    total = 0
    for c in range(size + 1):
        total += table[c]
        table[c] = total  # end of key c
    order = np.empty(keys.shape[0], np.int64)
    for i in range(keys.shape[0] - 1, -1, -1):  # backwards: ends become starts, stably
        table[keys[i]] -= 1
        order[table[keys[i]]] = i
    return order, table


@compile_kernel(inline="always")
def _lower_sq(gap, h, margin):
    """Lower bound in metres, squared, of a gap of ``gap`` cells along one axis: the cell
    coordinates are within ``margin`` / h of the exact ones."""
    metres = max(gap * h - margin, 0.0)
    return metres * metres


@compile_kernel
def _extend_box(points, low, high):
    """low / high [3] lowered / raised to the per-axis minimum / maximum of points [n,3]
    (one pass: numpy's axis-0 reductions of an [n,3] array are strided)."""
    for i in range(points.shape[0]):
        for a in range(3):
            low[a] = min(low[a], points[i, a])
            high[a] = max(high[a], points[i, a])


@compile_kernel
def _density_side(points, low, extent, points_per_cell):
    """``knn_grid.cell_size`` for one scene in one compiled pass: the points [n,3] (at most
    65536 of them, evenly strided) per occupied cell of a 32^3 and a 16^3 grid from ``low``
    [3] over ``extent`` give the cloud's dimension d and the side where a cell holds about
    ``points_per_cell`` points."""
    n = points.shape[0]
    step = max(1, n // 65536)
    coarse = extent / 32 * (1 + 1e-9)
    inv_coarse = 1.0 / coarse
    fine_seen = np.zeros(32 * 32 * 32, np.bool_)
    half_seen = np.zeros(16 * 16 * 16, np.bool_)
    sampled = fine_cells = half_cells = 0
    c = np.empty(3, np.int64)
    for i in range(0, n, step):
        for a in range(3):
            c[a] = min(max(np.int64(np.floor((points[i, a] - low[a]) * inv_coarse)), 0), 31)
        fine = (c[0] * 32 + c[1]) * 32 + c[2]
        half = (c[0] // 2 * 16 + c[1] // 2) * 16 + c[2] // 2
        fine_cells += not fine_seen[fine]
        half_cells += not half_seen[half]
        fine_seen[fine] = half_seen[half] = True
        sampled += 1
    fine = sampled / fine_cells
    dim = min(max(np.log2(max(sampled / half_cells / fine, 1.0)), 1.0), 3.0)
    return coarse * (points_per_cell / (fine * step)) ** (1.0 / dim)


@compile_kernel
def _search(query, reference, same, points_per_cell, max_table, row_offset, out_dist,
            out_rows, proven):
    """k nearest references [n,3] of the queries [m,3] (float64) in one scene.

    ``same``: query is reference; ``points_per_cell``: ``knn_grid.target_points_per_cell``;
    ``max_table``: the most cells of a dense key table (else hashed). Writes the distances
    (the correctly rounded square root of the key, rounded to out_dist's dtype) and rows
    (+ row_offset; inf / -1 where the scene has fewer than k) of the proven queries into
    out_dist / out_rows [m,k] and sets proven [m]; proves nothing where the cell keys of the
    scene would overflow int64 (its queries go to the caller's path)."""
    k = out_dist.shape[1]
    n, m = reference.shape[0], query.shape[0]
    # The scene's box, cell side and rounding margin.
    low, high = np.full(3, np.inf), np.full(3, -np.inf)
    _extend_box(reference, low, high)
    if not same:
        _extend_box(query, low, high)
    extent = max(high[0] - low[0], high[1] - low[1], high[2] - low[2])
    if not extent > 0:  # every point identical: one cell
        extent = 1.0
    h = max(SIDE_FACTOR * _density_side(reference, low, extent, points_per_cell),
            extent * 2.0**-19)
    if (extent / h + 2) ** 3 >= 2.0**60:
        return
    # rounding of (p - low) * (1 / h) and of the bounds: a few ulps of the coordinates and
    # of the cell coordinates (as knn_grid)
    largest = max(np.abs(low).max(), np.abs(high).max())
    margin = 16 * _EPS * (largest + extent + 2 * h)
    inv_h = 1.0 / h
    ref_cell = np.empty((n, 3), np.int64)
    top = np.zeros(3, np.int64)  # largest reference cell per axis
    for i in range(n):
        for a in range(3):
            ref_cell[i, a] = _cell_of(reference[i, a], low[a], inv_h)[1]
            top[a] = max(top[a], ref_cell[i, a])
    dims_y, dims_z = top[1] + 1, top[2] + 1
    cells = (top[0] + 1) * dims_y * dims_z
    dense = cells <= max_table
    ref_key = np.empty(n, np.int64)
    for i in range(n):
        ref_key[i] = (ref_cell[i, 0] * dims_y + ref_cell[i, 1]) * dims_z + ref_cell[i, 2]
    hash_keys = np.empty(0, np.int64)
    hash_cells = np.empty(0, np.int64)
    if dense:
        rows, table = _counting_sort(ref_key, cells)
    else:
        hash_keys, hash_cells, table, rows = _bucket(ref_cell[:, 0], ref_cell[:, 1],
                                                        ref_cell[:, 2], dims_y, dims_z)
    xs, ys, zs = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):  # one pass of scattered reads
        xs[i], ys[i], zs[i] = reference[rows[i], 0], reference[rows[i], 1], reference[rows[i], 2]
    largest_cell = 0
    for c in range(table.shape[0] - 1):
        largest_cell = max(largest_cell, table[c + 1] - table[c])
    buffer = np.empty(largest_cell)
    # Queries grouped by cell, each group looking its block up once: inside the references'
    # box by key (dense) or first appearance (hashed); queries outside it one by one. The
    # queries' coordinates and cells are gathered in that order (one pass of scattered reads
    # instead of one per query inside the search).
    if same:
        q_order = rows
        qxs, qys, qzs = xs, ys, zs
        q_cell = ref_cell[rows]
        groups = np.empty(n + 1, np.int64)
        inside_count = n
    else:
        q_cell_of = np.empty((m, 3), np.int64)
        inside = np.empty(m, np.bool_)
        for i in range(m):
            for a in range(3):
                q_cell_of[i, a] = _cell_of(query[i, a], low[a], inv_h)[1]
            inside[i] = (q_cell_of[i, 0] <= top[0]) and (q_cell_of[i, 1] <= top[1]) \
                and (q_cell_of[i, 2] <= top[2])
        picked = np.flatnonzero(inside)
        outside = np.flatnonzero(~inside)
        inside_count = picked.shape[0]
        q_key = (q_cell_of[picked, 0] * dims_y + q_cell_of[picked, 1]) * dims_z \
            + q_cell_of[picked, 2]
        if dense:
            local, _ = _counting_sort(q_key, cells)
        else:
            _, _, _, local = _bucket(q_cell_of[picked, 0], q_cell_of[picked, 1],
                                     q_cell_of[picked, 2], dims_y, dims_z)
        q_order = np.concatenate((picked[local], outside))
        qxs, qys, qzs = query[q_order, 0], query[q_order, 1], query[q_order, 2]
        q_cell = q_cell_of[q_order]
        groups = np.empty(m + 1, np.int64)
    # group boundaries: where the cell changes, then one group per outside query
    groups[0] = 0
    num_groups = 0
    for i in range(1, inside_count):
        if q_cell[i - 1, 0] != q_cell[i, 0] or q_cell[i - 1, 1] != q_cell[i, 1] \
                or q_cell[i - 1, 2] != q_cell[i, 2]:
            num_groups += 1
            groups[num_groups] = i
    for i in range(max(inside_count, 1), m + 1):
        num_groups += 1
        groups[num_groups] = i
    block_first = np.empty(27, np.int64)  # the occupied cells of a group's 3x3x3 block
    block_last = np.empty(27, np.int64)
    block_gaps = np.empty((27, 3), np.int64)  # the cell's entries of ``gap`` per axis
    best_key = np.empty(k)
    best_row = np.empty(k, np.int64)
    below = np.empty(3)
    above = np.empty(3)
    gap = np.zeros(9)  # 3 * axis + 0 / 1 / 2: the squared gap to the cell below / own / above
    keep = 1.0 - _SLACK  # keys are within a few ulps of the exact squared distances
    cand_key = np.empty(1)
    cand_row = np.empty(1, np.int64)
    guess = np.inf  # the k-th key of the previous query
    for group in range(num_groups):
        gx, gy, gz = q_cell[groups[group], 0], q_cell[groups[group], 1], q_cell[groups[group], 2]
        occupied = 0
        block_count = 0  # references in the block
        for column in range(9):
            x, y = gx + column // 3 - 1, gy + column % 3 - 1
            if x < 0 or x > top[0] or y < 0 or y > top[1]:
                continue
            for dz in range(max(-gz, -1), min(top[2] - gz, 1) + 1):
                first, last = _run((x * dims_y + y) * dims_z + gz + dz, dense, table,
                                   hash_keys, hash_cells)
                if first == last:
                    continue
                block_first[occupied], block_last[occupied] = first, last
                block_gaps[occupied, 0] = column // 3
                block_gaps[occupied, 1] = 3 + column % 3
                block_gaps[occupied, 2] = 7 + dz
                occupied += 1
                block_count += last - first
        if block_count + 1 > cand_key.shape[0]:
            cand_key = np.empty(2 * block_count + 1)
            cand_row = np.empty(2 * block_count + 1, np.int64)
        for p in range(groups[group], groups[group + 1]):
            qx, qy, qz = qxs[p], qys[p], qzs[p]
            near = 1.0  # cells to the nearest face of its own cell
            for a, coordinate in enumerate((qx, qy, qz)):
                u, c = _cell_of(coordinate, low[a], inv_h)
                below[a] = u - c
                above[a] = 1.0 - below[a]
                near = min(near, below[a], above[a])
                gap[3 * a] = _lower_sq(below[a], h, margin)
                gap[3 * a + 2] = _lower_sq(above[a], h, margin)
            # The keys within a threshold, collected without a branch per reference, then
            # ordered; the threshold starts from the previous query's k-th key and grows
            # until k references are within it (or the block is read whole).
            threshold = guess * GUESS_FACTOR
            while True:
                collected = 0
                for c in range(occupied):
                    if (gap[block_gaps[c, 0]] + gap[block_gaps[c, 1]]
                            + gap[block_gaps[c, 2]]) * keep > threshold:
                        continue
                    collected = _collect(block_first[c], block_last[c], xs, ys, zs, rows,
                                         qx, qy, qz, threshold, cand_key, cand_row, collected)
                if collected >= k or threshold == np.inf:
                    break
                threshold = np.inf if threshold >= h * h else max(2.0 * threshold, h * h / 16)
            if k == 8:
                filled = _select8(cand_key, cand_row, collected, best_key, best_row)
            else:
                filled = _select(cand_key, cand_row, collected, best_key, best_row)
            guess = best_key[k - 1]
            accounted = block_count  # references scanned or proven farther than the k-th key
            radius = 1
            done = False
            while True:
                if accounted == n or best_key[k - 1] < _lower_sq(near + radius, h, margin) * keep:
                    done = True
                    break
                radius += 1
                if radius > MAX_RING:
                    break
                # the ring of cells at Chebyshev distance ``radius`` from the query's cell
                for x in range(max(gx - radius, 0), min(gx + radius, top[0]) + 1):
                    x_face = x == gx - radius or x == gx + radius
                    gap_x = _lower_sq(_gap(x - gx, below[0], above[0]), h, margin)
                    for y in range(max(gy - radius, 0), min(gy + radius, top[1]) + 1):
                        gap_y = _lower_sq(_gap(y - gy, below[1], above[1]), h, margin)
                        if x_face or y == gy - radius or y == gy + radius:
                            z_first, z_last, z_step = (max(gz - radius, 0),
                                                       min(gz + radius, top[2]), 1)
                        else:  # only the two z faces
                            z_first, z_last, z_step = gz - radius, gz + radius, 2 * radius
                        for z in range(z_first, z_last + 1, z_step):
                            if z < 0 or z > top[2]:
                                continue
                            first, last = _run((x * dims_y + y) * dims_z + z, dense, table,
                                               hash_keys, hash_cells)
                            if first == last:
                                continue
                            accounted += last - first
                            gap_z = _lower_sq(_gap(z - gz, below[2], above[2]), h, margin)
                            if (gap_x + gap_y + gap_z) * keep > best_key[k - 1]:
                                continue
                            filled = _scan(first, last, xs, ys, zs, rows, qx, qy, qz,
                                           best_key, best_row, filled, buffer)
            if done:
                q = q_order[p]
                proven[q] = True
                for j in range(k):
                    missing = best_row[j] == _NONE
                    out_dist[q, j] = np.inf if missing else np.sqrt(best_key[j])
                    out_rows[q, j] = -1 if missing else best_row[j] + row_offset


def numba_knn(query: np.ndarray, reference: np.ndarray, k: int, q_bounds: list[int],
              r_bounds: list[int], dtype: type = np.float64
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact kNN of float64 query [M,3] among reference [N,3] (scenes by the bounds [B+1]).

    Returns (distances [M,k] of ``dtype`` (np.float32 or np.float64): the correctly rounded
    square roots of the exact keys, rounded once to ``dtype``; rows [M,k] int64 reference rows
    (inf / -1 where the scene has fewer than k); left [L] query rows not proven here, whose
    distances and rows the caller fills) - the contract of ``knn_grid.grid_knn``, with
    distances where it returns keys."""
    num_query = query.shape[0]
    distances = np.empty((num_query, k), dtype=dtype)
    rows = np.empty((num_query, k), dtype=np.int64)
    proven = np.zeros(num_query, dtype=bool)
    points_per_cell = target_points_per_cell(k)
    for b in range(len(q_bounds) - 1):
        q0, q1, r0, r1 = q_bounds[b], q_bounds[b + 1], r_bounds[b], r_bounds[b + 1]
        if q1 == q0:
            continue
        if r1 == r0:  # no reference in the scene: nothing to find
            distances[q0:q1], rows[q0:q1], proven[q0:q1] = np.inf, -1, True
            continue
        same = query is reference and q0 == r0 and q1 == r1
        max_table = TABLE_CELLS_PER_POINT * (q1 - q0 + r1 - r0) + TABLE_CELLS
        _search(query[q0:q1], reference[r0:r1], same, points_per_cell, max_table, r0,
                distances[q0:q1], rows[q0:q1], proven[q0:q1])
    return distances, rows, np.flatnonzero(~proven)

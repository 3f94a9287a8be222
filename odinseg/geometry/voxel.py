"""Voxelization of point sets and mean pooling of per-point values into voxels."""

from __future__ import annotations

import torch

from odinseg.errors import InputError

__all__ = ["voxelize", "scatter_mean"]

# Linear keys need prod(span) < 2**62 to fit int64; beyond that unique(dim=0) on the
# integer triples gives the same lexicographic order, only slower.
_MAX_LINEAR_KEY = 2**62
# |xyz / voxel_size| must stay well inside float64's exact-integer range.
_MAX_GRID_COORD = 2.0**52
# When the keys' bounding box holds at most this many cells per point, occupied cells are
# ranked by a dense table (a cumulative sum over the cells) instead of sorting the keys: the
# same voxels in the same order, several times faster for dense clouds (a depth map's pixels
# at 2 cm), with a table of 9 bytes per cell.
DENSE_CELLS_PER_POINT = 4


def voxelize(
    xyz: torch.Tensor,
    voxel_size: float,
    valid: torch.Tensor | None = None,
) -> tuple[torch.Tensor, int]:
    """Assign points to cubic voxels of side ``voxel_size``.

    xyz: [N,3]; valid: [N] bool or None (None = all points). Returns ``index [N]`` int64 (the
    voxel of each point, -1 for invalid points) and ``num_voxels``. Voxel keys are
    ``round(xyz / voxel_size)`` computed in float64 (``torch.round``: halves go to even, like
    Python's ``round``); voxels are numbered 0..num_voxels-1 in ascending lexicographic order
    of their integer keys (x, then y, then z). Only valid points make voxels; invalid points
    may hold any value (NaN included). Valid points must be finite.
    """
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"xyz: expected shape [N,3], got {list(xyz.shape)}")
    if not xyz.is_floating_point():
        raise InputError(f"xyz: expected a floating-point tensor, got {xyz.dtype}")
    size = float(voxel_size)
    if not (size > 0 and size < float("inf")):
        raise InputError(f"voxel_size: expected a finite number > 0, got {voxel_size!r}")
    num_points = xyz.shape[0]
    if valid is None:
        valid = torch.ones(num_points, dtype=torch.bool, device=xyz.device)
    elif valid.shape != (num_points,) or valid.dtype != torch.bool:
        raise InputError(f"valid: expected a bool tensor of shape [{num_points}], "
                         f"got {valid.dtype} {list(valid.shape)}")
    index = torch.full((num_points,), -1, dtype=torch.int64, device=xyz.device)
    points = xyz.detach()[valid].to(torch.float64)  # [P,3]
    if points.shape[0] == 0:
        return index, 0
    if not torch.isfinite(points).all():
        raise InputError("xyz: valid points must be finite (mark NaN/inf points invalid)")
    grid = torch.round(points / size)  # [P,3] integer-valued float64
    if grid.abs().max() > _MAX_GRID_COORD:
        raise InputError(f"xyz / voxel_size: coordinates exceed {_MAX_GRID_COORD:.0e} voxels")
    keys = grid.to(torch.int64)  # [P,3]
    low = keys.min(dim=0).values
    span = keys.max(dim=0).values - low + 1  # [3]
    if float(span[0]) * float(span[1]) * float(span[2]) < _MAX_LINEAR_KEY:
        shifted = keys - low
        linear = (shifted[:, 0] * span[1] + shifted[:, 1]) * span[2] + shifted[:, 2]  # [P]
        cells = int(span.prod())
        if cells <= DENSE_CELLS_PER_POINT * points.shape[0]:
            occupied = torch.zeros(cells, dtype=torch.bool, device=xyz.device).index_fill_(0, linear, True)
            rank = occupied.cumsum(0)  # [cells] 1 + the rank of each occupied cell
            index[valid] = rank[linear] - 1
            return index, int(rank[-1])
        unique, inverse = torch.unique(linear, sorted=True, return_inverse=True)
    else:
        unique, inverse = torch.unique(keys, dim=0, sorted=True, return_inverse=True)
    index[valid] = inverse
    return index, int(unique.shape[0])


def scatter_mean(values: torch.Tensor, index: torch.Tensor, num: int) -> torch.Tensor:
    """Mean of the rows of ``values`` that share an index.

    values: [N,C] (or [N,...]) floating; index: [N] int64 in [-1, num); rows with index -1 are
    ignored. Returns [num,C]; indices that receive no row give 0. Differentiable w.r.t.
    ``values`` (sum by ``index_add``, divided by the row counts).
    """
    if values.ndim < 1 or not values.is_floating_point():
        raise InputError(f"values: expected a floating-point tensor [N,C], got {values.dtype} "
                         f"{list(values.shape)}")
    if index.shape != values.shape[:1] or index.dtype != torch.int64:
        raise InputError(f"index: expected an int64 tensor of shape [{values.shape[0]}], "
                         f"got {index.dtype} {list(index.shape)}")
    if isinstance(num, bool) or int(num) != num or num < 0:
        raise InputError(f"num: expected an integer >= 0, got {num!r}")
    num = int(num)
    if index.numel() and (int(index.min()) < -1 or int(index.max()) >= num):
        raise InputError(f"index: values must lie in [-1, {num}), got "
                         f"[{int(index.min())}, {int(index.max())}]")
    keep = index >= 0
    if not bool(keep.all()):
        values, index = values[keep], index[keep]
    out = values.new_zeros((num,) + values.shape[1:]).index_add(0, index, values)
    counts = torch.bincount(index, minlength=num).clamp_(min=1).to(values.dtype)  # [num]
    return out / counts.view((num,) + (1,) * (values.ndim - 1))

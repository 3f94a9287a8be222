"""Inverse-distance-weighted kNN interpolation between point sets."""

from __future__ import annotations

import torch
from torch.nn import functional as F

from odinseg.errors import InputError
from odinseg.geometry.knnquery import knn_with_rule

__all__ = ["interpolate_idw", "idw_weights", "weighted_gather", "IDW_EPS", "WEIGHTED_GATHER"]

IDW_EPS = 1e-8


def idw_weights(distances: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """Normalised inverse-distance weights [M,k] float64 of kNN results distances / indices
    [M,k]: w = 1 / (d + 1e-8) over the neighbours that exist (index >= 0), summing to 1 (all 0
    in a row without neighbours)."""
    found = indices >= 0
    weights = torch.where(found, 1.0 / (distances.to(torch.float64) + IDW_EPS), 0.0)
    total = weights.sum(dim=1, keepdim=True)
    return weights / torch.where(total > 0, total, 1.0)


def weighted_gather_reference(src: torch.Tensor, rows: torch.Tensor,
                              weights: torch.Tensor) -> torch.Tensor:
    """out[m] = sum_j weights[m,j] * src[rows[m,j]], one neighbour rank at a time (working
    memory [M,C], not [M,k,C]). src: [N,C]; rows: [M,k] in [0,N); weights: [M,k]. -> [M,C]"""
    out = src.new_zeros((rows.shape[0], src.shape[1]))
    for j in range(rows.shape[1]):
        out = out + weights[:, j:j + 1] * src.index_select(0, rows[:, j])
    return out


class _WeightedGather(torch.autograd.Function):
    """Forward: one ``embedding_bag`` (weighted sum of k rows per output row). Backward: the
    transposed sum, grad_src[n] = sum over (m, j) with rows[m,j] = n of weights[m,j] *
    grad[m], as a second ``embedding_bag`` over the pairs sorted by source row (autograd's
    own embedding_bag backward, and the reference's k scatter-adds of [M,C], are several
    times slower on CPU). The weights are constants."""

    @staticmethod
    def forward(ctx, src: torch.Tensor, rows: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        ctx.num_src = src.shape[0]
        ctx.save_for_backward(rows, weights)
        return F.embedding_bag(rows, src, per_sample_weights=weights, mode="sum")

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        if not ctx.needs_input_grad[0]:
            return None, None, None
        rows, weights = ctx.saved_tensors
        flat = rows.flatten()
        order = torch.argsort(flat, stable=True)  # pairs grouped by source row
        counts = torch.bincount(flat, minlength=ctx.num_src)
        starts = counts.cumsum(0) - counts  # [N] start of each source row's pairs
        grad_src = F.embedding_bag(torch.div(order, rows.shape[1], rounding_mode="floor"),
                                   grad.contiguous(), starts, mode="sum",
                                   per_sample_weights=weights.flatten()[order])
        return grad_src, None, None


def weighted_gather_fast(src: torch.Tensor, rows: torch.Tensor,
                         weights: torch.Tensor) -> torch.Tensor:
    """Same result as :func:`weighted_gather_reference` (up to float summation order)."""
    if rows.shape[0] == 0 or src.shape[0] == 0 or rows.shape[1] == 0:
        return weighted_gather_reference(src, rows, weights)
    return _WeightedGather.apply(src, rows, weights.to(src.dtype).contiguous())


# The one place that picks the implementation ("fast" is the default).
WEIGHTED_GATHER = {"fast": weighted_gather_fast, "reference": weighted_gather_reference}


def weighted_gather(src: torch.Tensor, rows: torch.Tensor, weights: torch.Tensor, *,
                    impl: str = "fast") -> torch.Tensor:
    """out[m] = sum_j weights[m,j] * src[rows[m,j]]: src [N,C] floating; rows [M,k] int64 in
    [0, N); weights [M,k] (constants, cast to src's dtype). Differentiable w.r.t. ``src``.
    ``impl``: "fast" | "reference" (``WEIGHTED_GATHER``). Returns [M,C]."""
    if impl not in WEIGHTED_GATHER:
        raise InputError(f"impl: expected one of {sorted(WEIGHTED_GATHER)}, got {impl!r}")
    return WEIGHTED_GATHER[impl](src, rows, weights.to(src.dtype))


def interpolate_idw(
    src_xyz: torch.Tensor,
    src_feats: torch.Tensor,
    dst_xyz: torch.Tensor,
    k: int = 8,
    *,
    src_offsets: torch.Tensor | None = None,
    dst_offsets: torch.Tensor | None = None,
    backend: str = "auto",
    impl: str = "fast",
    rule: str = "exact",
) -> torch.Tensor:
    """Features at ``dst_xyz`` from the k nearest source points (ODIN's 3D "trilinear").

    src_xyz: [N,3]; src_feats: [N,C] floating; dst_xyz: [M,3]; offsets as in ``knn`` (each
    destination point reads only its own scene's sources). Weights w = 1 / (d + 1e-8) over the
    neighbours that exist, normalised to sum 1 (a source at distance 0 dominates); a
    destination whose scene has no source points gets 0. Returns [M,C] in the dtype of
    ``src_feats``, differentiable w.r.t. ``src_feats`` (neighbours and weights are constants).
    ``backend``: the kNN backend; ``impl``: the weighted gather (``weighted_gather``);
    ``rule``: "exact" or "knnquery" (``odinseg.geometry.knnquery``: the official kernel's
    lists, whose slots beyond a scene's source count hold its first source point at distance
    1e5 and take part with weight 1 / (1e5 + 1e-8), as in the official ``interpolation``).
    """
    if src_xyz.ndim != 2:
        raise InputError(f"src_xyz: expected shape [N,3], got {list(src_xyz.shape)}")
    if src_feats.ndim != 2 or src_feats.shape[0] != src_xyz.shape[0] \
            or not src_feats.is_floating_point():
        raise InputError(f"src_feats: expected a floating-point tensor [{src_xyz.shape[0]},C], "
                         f"got {src_feats.dtype} {list(src_feats.shape)}")
    distances, indices = knn_with_rule(
        dst_xyz, src_xyz, k, rule=rule, query_offsets=dst_offsets, reference_offsets=src_offsets,
        backend=backend, names=("dst_xyz", "src_xyz", "dst_offsets", "src_offsets"))  # [M,k]
    return weighted_gather(src_feats, indices.clamp(min=0), idw_weights(distances, indices),
                           impl=impl)

"""Pooling of per-point values into segments (superpoints) and broadcasting back."""

from __future__ import annotations

import torch

from odinseg.errors import InputError
from odinseg.geometry.voxel import scatter_mean

__all__ = ["segment_mean", "segment_broadcast"]


def segment_mean(feats: torch.Tensor, segment_ids: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean of ``feats`` per segment.

    feats: [N,C] floating; segment_ids: [N] integer (any values, negative included). Segments
    are compacted in ascending id order. Returns ``pooled [S,C]`` (S = distinct ids) and
    ``inverse [N]`` int64 (the compact segment of each row), differentiable w.r.t. feats.
    """
    if segment_ids.ndim != 1 or segment_ids.is_floating_point() or segment_ids.is_complex() \
            or segment_ids.dtype == torch.bool:
        raise InputError(f"segment_ids: expected an integer tensor [N], got "
                         f"{segment_ids.dtype} {list(segment_ids.shape)}")
    if feats.ndim < 1 or feats.shape[0] != segment_ids.shape[0]:
        raise InputError(f"feats: expected [{segment_ids.shape[0]},C] rows matching "
                         f"segment_ids, got {list(feats.shape)}")
    unique, inverse = torch.unique(segment_ids, sorted=True, return_inverse=True)
    inverse = inverse.to(torch.int64)
    return scatter_mean(feats, inverse, int(unique.shape[0])), inverse


def segment_broadcast(pooled: torch.Tensor, inverse: torch.Tensor) -> torch.Tensor:
    """Give every row its segment's value: pooled [...,S], inverse [N] -> [...,N]."""
    if pooled.ndim < 1:
        raise InputError("pooled: expected a tensor [...,S]")
    if inverse.ndim != 1 or inverse.dtype != torch.int64:
        raise InputError(f"inverse: expected an int64 tensor [N], got {inverse.dtype} "
                         f"{list(inverse.shape)}")
    num_segments = pooled.shape[-1]
    if inverse.numel() and (int(inverse.min()) < 0 or int(inverse.max()) >= num_segments):
        raise InputError(f"inverse: values must lie in [0, {num_segments})")
    return pooled.index_select(-1, inverse)

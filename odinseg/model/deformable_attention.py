"""Multi-scale deformable attention (Deformable-DETR) in pure PyTorch.

Each query samples ``num_points`` locations per head on every feature level around its
reference point (bilinear interpolation via ``grid_sample``, zeros outside the map) and sums
them with softmax weights over levels x points. This is the reference formulation of
Deformable-DETR's ``ms_deform_attn_core_pytorch``; no custom kernel is needed.

Parameter names match Deformable-DETR / Mask2Former's ``MSDeformAttn`` (``sampling_offsets``,
``attention_weights``, ``value_proj``, ``output_proj``) so their weights load unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from odinseg.errors import InputError


def ms_deform_attn_sample(
    value: torch.Tensor,
    spatial_shapes: Sequence[tuple[int, int]],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Weighted bilinear sampling of multi-level value maps.

    value: [B,S,M,D] (S = sum_l H_l*W_l tokens, levels concatenated row-major; M heads of D)
    spatial_shapes: L pairs (H_l, W_l)
    sampling_locations: [B,Q,M,L,P,2] as (x, y) in [0,1] of each level's map, pixel centres
        at ((j + 0.5)/W_l, (i + 0.5)/H_l); outside the map samples are zero
    attention_weights: [B,Q,M,L,P] (normalised by the caller)
    returns [B,Q,M*D]
    """
    B, S, M, D = value.shape
    _, Q, _, L, P, _ = sampling_locations.shape
    sizes = [h * w for h, w in spatial_shapes]
    if sum(sizes) != S or len(sizes) != L:
        raise InputError(
            f"deformable attention value: expected {sum(sizes)} tokens over {L} levels "
            f"{list(spatial_shapes)}, got {S}"
        )
    grids = 2.0 * sampling_locations - 1.0  # grid_sample's [-1, 1] (align_corners=False)
    out = value.new_zeros(B * M, D, Q)
    for level, (value_l, (h, w)) in enumerate(zip(value.split(sizes, dim=1), spatial_shapes)):
        value_l = value_l.permute(0, 2, 3, 1).reshape(B * M, D, h, w)
        grid_l = grids[:, :, :, level].transpose(1, 2).reshape(B * M, Q, P, 2)
        sampled = F.grid_sample(
            value_l, grid_l, mode="bilinear", padding_mode="zeros", align_corners=False
        )  # [B*M, D, Q, P]
        weights_l = attention_weights[:, :, :, level].transpose(1, 2).reshape(B * M, 1, Q, P)
        out = out + (sampled * weights_l).sum(-1)
    return out.view(B, M * D, Q).transpose(1, 2)


class MSDeformAttn(nn.Module):
    """Multi-scale deformable attention module.

    forward(query [B,Q,d], reference_points [B,Q,L,2] (x, y) in [0,1], value_input [B,S,d],
    spatial_shapes: L pairs (H_l, W_l)) -> [B,Q,d]. Offsets are in pixels of each level
    (normalised by that level's W, H before sampling).
    """

    def __init__(
        self, *, dim: int = 256, num_levels: int = 3, num_heads: int = 8, num_points: int = 4
    ) -> None:
        super().__init__()
        if dim % num_heads:
            raise InputError(f"deformable attention: dim {dim} not divisible by {num_heads} heads")
        self.dim = dim
        self.num_levels = num_levels
        self.num_heads = num_heads
        self.num_points = num_points
        self.sampling_offsets = nn.Linear(dim, num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(dim, num_heads * num_levels * num_points)
        self.value_proj = nn.Linear(dim, dim)
        self.output_proj = nn.Linear(dim, dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Deformable-DETR's init: offsets start on a ring of directions, one per head, with
        point k at distance k + 1; uniform attention; Xavier projections."""
        nn.init.zeros_(self.sampling_offsets.weight)
        angles = torch.arange(self.num_heads, dtype=torch.float64) * (2.0 * math.pi / self.num_heads)
        directions = torch.stack([angles.cos(), angles.sin()], -1)  # [M, 2]
        directions = directions / directions.abs().max(-1, keepdim=True).values
        ring = directions.view(self.num_heads, 1, 1, 2).repeat(1, self.num_levels, self.num_points, 1)
        ring = ring * torch.arange(1, self.num_points + 1, dtype=torch.float64).view(1, 1, -1, 1)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(ring.flatten())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        for projection in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(projection.weight)
            nn.init.zeros_(projection.bias)

    def forward(
        self,
        query: torch.Tensor,
        reference_points: torch.Tensor,
        value_input: torch.Tensor,
        spatial_shapes: Sequence[tuple[int, int]],
    ) -> torch.Tensor:
        B, Q, _ = query.shape
        M, L, P = self.num_heads, self.num_levels, self.num_points
        if len(spatial_shapes) != L:
            raise InputError(
                f"deformable attention spatial_shapes: expected {L} levels, got {len(spatial_shapes)}"
            )
        value = self.value_proj(value_input).view(B, value_input.shape[1], M, self.dim // M)
        offsets = self.sampling_offsets(query).view(B, Q, M, L, P, 2)
        weights = self.attention_weights(query).view(B, Q, M, L * P).softmax(-1)
        weights = weights.view(B, Q, M, L, P)
        # offsets are in level pixels: divide by (W_l, H_l)
        normaliser = torch.tensor(
            [[w, h] for h, w in spatial_shapes], dtype=query.dtype, device=query.device
        )  # [L, 2]
        locations = (
            reference_points[:, :, None, :, None, :]
            + offsets / normaliser[None, None, None, :, None, :]
        )  # [B, Q, M, L, P, 2]
        out = ms_deform_attn_sample(value, spatial_shapes, locations, weights)
        return self.output_proj(out)

"""Multi-scale deformable attention (Deformable-DETR) in pure PyTorch.

Each query samples ``num_points`` locations per head on every feature level around its
reference point (bilinear interpolation, zeros outside the map) and sums them with softmax
weights over levels x points. Two samplers compute that sum (``DEFORMABLE_SAMPLERS``):
"grid_sample", the reference formulation of Deformable-DETR's ``ms_deform_attn_core_pytorch``,
and "gathered", one ``embedding_bag`` over the bilinear taps, 2.5x faster forward on CPU (the
inference default; training keeps grid_sample, whose backward is faster); no custom kernel is
needed.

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


def _check_tokens(value: torch.Tensor, spatial_shapes: Sequence[tuple[int, int]], levels: int) -> list[int]:
    sizes = [h * w for h, w in spatial_shapes]
    if sum(sizes) != value.shape[1] or len(sizes) != levels:
        raise InputError(
            f"deformable attention value: expected {sum(sizes)} tokens over {levels} levels "
            f"{list(spatial_shapes)}, got {value.shape[1]}"
        )
    return sizes


def sample_grid(
    value: torch.Tensor,
    spatial_shapes: Sequence[tuple[int, int]],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """The reference: ``grid_sample`` per level on [B*M,D,h,w] maps, then the weighted sum over
    points (Deformable-DETR's ``ms_deform_attn_core_pytorch``). Shapes as ms_deform_attn_sample."""
    B, _, M, D = value.shape
    _, Q, _, L, P, _ = sampling_locations.shape
    sizes = _check_tokens(value, spatial_shapes, L)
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


# Zero border around each level's map in the gathered sampler: a corner cell clamped into
# [-2, W] (or [-2, H]) keeps both of its bilinear taps on zeros whenever it lay outside.
_BORDER = 2
# Table rows below this are indexed in int32 (a fifth faster than int64).
_INT32_ROWS = 2**31


def sample_gathered(
    value: torch.Tensor,
    spatial_shapes: Sequence[tuple[int, int]],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """The same sum as :func:`sample_grid`, as one ``embedding_bag``: every (query, head) bag
    adds its L*P*4 bilinear taps with weight (bilinear weight x attention weight) straight
    from the value rows, so no [B*M,D,Q,P] sample tensor is made or reduced. Out-of-map taps
    read a zero border instead of being masked. Shapes as ms_deform_attn_sample."""
    B, _, M, D = value.shape
    _, Q, _, L, P, _ = sampling_locations.shape
    sizes = _check_tokens(value, spatial_shapes, L)
    pad = _BORDER
    widths = [w + 2 * pad for _, w in spatial_shapes]
    starts = [0]
    for (h, _), width in zip(spatial_shapes, widths):
        starts.append(starts[-1] + (h + 2 * pad) * width)
    table = torch.cat([
        F.pad(value_l.reshape(B, h, w, M * D), (0, 0, pad, pad, pad, pad)).view(B, -1, M * D)
        for value_l, (h, w) in zip(value.split(sizes, dim=1), spatial_shapes)
    ], 1)  # [B, Sp, M*D]: padded levels, row-major
    padded_tokens = starts[-1]
    index_dtype = torch.int32 if B * padded_tokens * M < _INT32_ROWS else torch.int64
    device = value.device

    size = torch.tensor([[w, h] for h, w in spatial_shapes], dtype=sampling_locations.dtype,
                        device=device)[:, None, :]  # [L,1,2] as (W, H)
    pixel = sampling_locations * size - 0.5  # pixel coordinates, centres at integers
    corner = pixel.floor()
    fraction = pixel - corner  # [B,Q,M,L,P,2]
    corner = torch.minimum(corner.nan_to_num_(nan=-pad).clamp_(min=-pad), size)
    cell = corner.to(index_dtype) + pad  # [B,Q,M,L,P,2] in the padded map
    width = torch.tensor(widths, dtype=index_dtype, device=device)[:, None]  # [L,1]
    start = torch.tensor(starts[:-1], dtype=index_dtype, device=device)[:, None]
    row = (start + cell[..., 1] * width + cell[..., 0]) * M  # [B,Q,M,L,P] row of head 0, view 0
    row = row + (torch.arange(B, dtype=index_dtype, device=device).view(B, 1, 1, 1, 1) * (padded_tokens * M)
                 + torch.arange(M, dtype=index_dtype, device=device).view(1, 1, M, 1, 1))
    zero = torch.zeros_like(width)
    taps = torch.cat([zero, zero + M, width * M, width * M + M], 1)[:, None, :]  # [L,1,4]
    rows = row[..., None] + taps  # [B,Q,M,L,P,4]: (x0,y0), (x1,y0), (x0,y1), (x1,y1)
    fx, fy = fraction[..., 0], fraction[..., 1]
    low_y = attention_weights * (1 - fy)
    high_y = attention_weights * fy
    tap_weights = torch.stack([low_y * (1 - fx), low_y * fx, high_y * (1 - fx), high_y * fx], -1)
    out = F.embedding_bag(rows.view(B * Q * M, -1), table.view(-1, D), mode="sum",
                          per_sample_weights=tap_weights.view(B * Q * M, -1))
    return out.view(B, Q, M * D)


DEFORMABLE_SAMPLERS = {"gathered": sample_gathered, "grid_sample": sample_grid}


def default_sampler(needs_grad: bool) -> str:
    """The one place that picks the sampler: "gathered" runs forward about 2.5x faster on CPU,
    but embedding_bag's backward is slower than grid_sample's, so training keeps grid_sample."""
    return "grid_sample" if needs_grad else "gathered"


def ms_deform_attn_sample(
    value: torch.Tensor,
    spatial_shapes: Sequence[tuple[int, int]],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
    *,
    impl: str | None = None,
) -> torch.Tensor:
    """Weighted bilinear sampling of multi-level value maps.

    value: [B,S,M,D] (S = sum_l H_l*W_l tokens, levels concatenated row-major; M heads of D)
    spatial_shapes: L pairs (H_l, W_l)
    sampling_locations: [B,Q,M,L,P,2] as (x, y) in [0,1] of each level's map, pixel centres
        at ((j + 0.5)/W_l, (i + 0.5)/H_l); outside the map samples are zero
    attention_weights: [B,Q,M,L,P] (normalised by the caller)
    impl: "gathered" | "grid_sample" (``DEFORMABLE_SAMPLERS``); None: ``default_sampler``
    returns [B,Q,M*D]
    """
    if impl is None:
        needs_grad = torch.is_grad_enabled() and any(
            t.requires_grad for t in (value, sampling_locations, attention_weights))
        impl = default_sampler(needs_grad)
    if impl not in DEFORMABLE_SAMPLERS:
        raise InputError(f"impl: expected one of {sorted(DEFORMABLE_SAMPLERS)}, got {impl!r}")
    return DEFORMABLE_SAMPLERS[impl](value, spatial_shapes, sampling_locations, attention_weights)


class MSDeformAttn(nn.Module):
    """Multi-scale deformable attention module.

    forward(query [B,Q,d], reference_points [B,Q,L,2] (x, y) in [0,1], value_input [B,S,d],
    spatial_shapes: L pairs (H_l, W_l)) -> [B,Q,d]. Offsets are in pixels of each level
    (normalised by that level's W, H before sampling). ``impl`` names the sampler
    (``DEFORMABLE_SAMPLERS``); None picks it per call (``default_sampler``).
    """

    def __init__(
        self, *, dim: int = 256, num_levels: int = 3, num_heads: int = 8, num_points: int = 4,
        impl: str | None = None,
    ) -> None:
        super().__init__()
        if dim % num_heads:
            raise InputError(f"deformable attention: dim {dim} not divisible by {num_heads} heads")
        if impl is not None and impl not in DEFORMABLE_SAMPLERS:
            raise InputError(f"impl: expected one of {sorted(DEFORMABLE_SAMPLERS)}, got {impl!r}")
        self.impl = impl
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
        out = ms_deform_attn_sample(value, spatial_shapes, locations, weights, impl=self.impl)
        return self.output_proj(out)

"""Mask2Former's multi-scale deformable-attention pixel decoder, split for ODIN.

``forward_encoder`` projects res5/res4/res3 to ``dim`` (1x1 conv + GroupNorm), adds a 2D sine
position encoding plus a learned level embedding and runs the deformable encoder over the
three scales jointly; it returns the maps at strides 32, 16, 8. ``forward_output`` fuses the
(upsampled) stride-8 map with res2 at stride 4: lateral 1x1 conv + GN on res2, sum, output
conv, then the 1x1 ``mask_features`` conv. ODIN puts its 3D layers and the 3D (IDW)
upsampling between the two calls; ``forward`` chains them with bilinear upsampling (2D mode).
Everything runs in fp32 with autocast disabled (as Mask2Former / ODIN).

Parameter names: ``input_proj.res{5,4,3}.{0,1}``, ``level_embed`` (rows res5, res4, res3),
``encoder.{i}.self_attn.*`` / ``norm1`` / ``linear1`` / ``linear2`` / ``norm2``,
``lateral.{0,1}``, ``output_conv.{0,1}``, ``mask_features``; ``odinseg.model.convert`` maps
Mask2Former and ODIN checkpoints onto them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from odinseg.errors import InputError
from odinseg.model.deformable_attention import MSDeformAttn

ENCODER_LEVELS = ("res5", "res4", "res3")  # strides 32, 16, 8


def _at_least_float32(tensor: torch.Tensor) -> torch.Tensor:
    """float32 for low-precision (AMP) tensors; float64 stays float64 (reference tests)."""
    return tensor.to(torch.promote_types(tensor.dtype, torch.float32))


@dataclass
class PixelDecoderConfig:
    """dim: width d of every map; mask_dim: channels of mask_features.
    num_layers / num_heads / num_points / ffn_dim / dropout: the deformable encoder.
    norm_groups: GroupNorm groups (must divide dim).
    output_conv_kernel: 1 (ODIN's 3D configs: 1x1 conv with bias + GN + ReLU) or 3
        (Mask2Former: 3x3 conv without bias + GN + ReLU, loads from COCO checkpoints).
    """

    dim: int = 256
    mask_dim: int = 256
    num_layers: int = 6
    num_heads: int = 8
    num_points: int = 4
    ffn_dim: int = 1024
    dropout: float = 0.0
    norm_groups: int = 32
    output_conv_kernel: int = 1


def sine_position_encoding_2d(
    batch: int, height: int, width: int, dim: int, *, device=None, dtype=torch.float32,
    temperature: float = 10000.0,
) -> torch.Tensor:
    """DETR / Mask2Former normalised sine encoding -> [B,dim,H,W] (first half y, second x).

    Row i has y = (i + 1) / H * 2*pi (x likewise); channel pairs (2k, 2k+1) hold
    sin / cos of y / temperature^(2k/(dim/2)). Computed in float32, or float64 for float64.
    """
    if dim % 4:
        raise InputError(f"sine position encoding: dim must be a multiple of 4, got {dim}")
    half = dim // 2
    eps = 1e-6
    work = torch.promote_types(dtype, torch.float32)
    y = torch.arange(1, height + 1, device=device, dtype=work) / (height + eps)
    x = torch.arange(1, width + 1, device=device, dtype=work) / (width + eps)
    index = torch.arange(half, device=device, dtype=work)
    frequencies = temperature ** (2 * torch.div(index, 2, rounding_mode="floor") / half)

    def encode(positions: torch.Tensor) -> torch.Tensor:  # [n] -> [n, half]
        phase = positions[:, None] * (2 * math.pi) / frequencies
        return torch.stack([phase[:, 0::2].sin(), phase[:, 1::2].cos()], dim=-1).flatten(1)

    pos_y = encode(y)[:, None, :].expand(height, width, half)
    pos_x = encode(x)[None, :, :].expand(height, width, half)
    pos = torch.cat([pos_y, pos_x], dim=-1).permute(2, 0, 1)  # [dim, H, W]
    return pos.to(dtype).unsqueeze(0).expand(batch, -1, -1, -1)


def encoder_reference_points(
    spatial_shapes: list[tuple[int, int]], *, device=None, dtype=torch.float32
) -> torch.Tensor:
    """Pixel centres of every level, normalised to [0,1] as (x, y) -> [S, 2]."""
    points = []
    for h, w in spatial_shapes:
        y = (torch.arange(h, device=device, dtype=dtype) + 0.5) / h
        x = (torch.arange(w, device=device, dtype=dtype) + 0.5) / w
        grid_y, grid_x = torch.meshgrid(y, x, indexing="ij")
        points.append(torch.stack([grid_x.reshape(-1), grid_y.reshape(-1)], -1))
    return torch.cat(points, 0)


class DeformableEncoderLayer(nn.Module):
    """Post-norm layer: deformable self-attention over all levels, then a ReLU FFN."""

    def __init__(
        self, *, dim: int, ffn_dim: int, num_levels: int, num_heads: int, num_points: int,
        dropout: float,
    ) -> None:
        super().__init__()
        self.self_attn = MSDeformAttn(
            dim=dim, num_levels=num_levels, num_heads=num_heads, num_points=num_points
        )
        self.norm1 = nn.LayerNorm(dim)
        self.linear1 = nn.Linear(dim, ffn_dim)
        self.linear2 = nn.Linear(ffn_dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.dropout = nn.Dropout(dropout)

    def forward(
        self, src: torch.Tensor, pos: torch.Tensor, reference_points: torch.Tensor,
        spatial_shapes: list[tuple[int, int]],
    ) -> torch.Tensor:
        """src, pos: [B,S,d]; reference_points: [B,S,L,2] -> [B,S,d]"""
        attended = self.self_attn(src + pos, reference_points, src, spatial_shapes)
        src = self.norm1(src + self.dropout(attended))
        hidden = self.dropout(F.relu(self.linear1(src)))
        return self.norm2(src + self.dropout(self.linear2(hidden)))


class PixelDecoder(nn.Module):
    """PixelDecoder(cfg, in_channels=backbone.out_channels) (channels of res2..res5)."""

    def __init__(self, cfg: PixelDecoderConfig, in_channels: Mapping[str, int]) -> None:
        super().__init__()
        missing = [name for name in ("res2", *ENCODER_LEVELS) if name not in in_channels]
        if missing:
            raise InputError(f"pixel decoder in_channels: missing {missing}")
        if cfg.dim % cfg.norm_groups:
            raise InputError(
                f"pixel decoder: dim {cfg.dim} not divisible by norm_groups {cfg.norm_groups}"
            )
        if cfg.output_conv_kernel not in (1, 3):
            raise InputError(
                f"pixel decoder output_conv_kernel: expected 1 or 3, got {cfg.output_conv_kernel}"
            )
        self.cfg = cfg
        self.in_channels = dict(in_channels)
        d = cfg.dim
        self.input_proj = nn.ModuleDict({
            name: nn.Sequential(nn.Conv2d(in_channels[name], d, 1), nn.GroupNorm(cfg.norm_groups, d))
            for name in ENCODER_LEVELS
        })
        self.level_embed = nn.Parameter(torch.empty(len(ENCODER_LEVELS), d))
        self.encoder = nn.ModuleList(
            DeformableEncoderLayer(
                dim=d, ffn_dim=cfg.ffn_dim, num_levels=len(ENCODER_LEVELS),
                num_heads=cfg.num_heads, num_points=cfg.num_points, dropout=cfg.dropout,
            )
            for _ in range(cfg.num_layers)
        )
        self.lateral = nn.Sequential(
            nn.Conv2d(in_channels["res2"], d, 1, bias=False), nn.GroupNorm(cfg.norm_groups, d)
        )
        kernel = cfg.output_conv_kernel
        self.output_conv = nn.Sequential(
            nn.Conv2d(d, d, kernel, padding=kernel // 2, bias=kernel == 1),
            nn.GroupNorm(cfg.norm_groups, d),
            nn.ReLU(inplace=True),
        )
        self.mask_features = nn.Conv2d(d, cfg.mask_dim, 1)
        self._init_weights()

    def _init_weights(self) -> None:
        for layer in self.encoder:  # Deformable-DETR: Xavier on every matrix, then MSDeformAttn's
            for parameter in layer.parameters():
                if parameter.dim() > 1:
                    nn.init.xavier_uniform_(parameter)
            layer.self_attn.reset_parameters()
        nn.init.normal_(self.level_embed)
        for projection in self.input_proj.values():
            nn.init.xavier_uniform_(projection[0].weight)
            nn.init.zeros_(projection[0].bias)
        for conv in (self.lateral[0], self.output_conv[0], self.mask_features):
            nn.init.kaiming_uniform_(conv.weight, a=1)  # detectron2's c2_xavier_fill
            if conv.bias is not None:
                nn.init.zeros_(conv.bias)

    def _check_features(self, features: Mapping[str, torch.Tensor]) -> None:
        batch = None
        for name in ENCODER_LEVELS:
            if name not in features:
                raise InputError(f"pixel decoder features: missing {name!r}")
            feat = features[name]
            if feat.dim() != 4 or feat.shape[1] != self.in_channels[name]:
                raise InputError(
                    f"pixel decoder features[{name!r}]: expected [B,{self.in_channels[name]},h,w], "
                    f"got {list(feat.shape)}"
                )
            if batch is not None and feat.shape[0] != batch:
                raise InputError("pixel decoder features: batch sizes differ between levels")
            batch = feat.shape[0]

    def forward_encoder(self, features: Mapping[str, torch.Tensor]) -> list[torch.Tensor]:
        """features: {"res3": [B,C3,H/8,W/8], "res4": .., "res5": ..} ->
        [[B,d,H/32,W/32], [B,d,H/16,W/16], [B,d,H/8,W/8]] after the deformable encoder."""
        self._check_features(features)
        device = features["res5"].device
        with torch.autocast(device_type=device.type, enabled=False):
            srcs, pos = [], []
            spatial_shapes: list[tuple[int, int]] = []
            for level, name in enumerate(ENCODER_LEVELS):
                feat = _at_least_float32(features[name])
                B, _, h, w = feat.shape
                spatial_shapes.append((h, w))
                srcs.append(self.input_proj[name](feat).flatten(2).transpose(1, 2))  # [B,hw,d]
                level_pos = sine_position_encoding_2d(B, h, w, self.cfg.dim, device=device, dtype=feat.dtype)
                pos.append(level_pos.flatten(2).transpose(1, 2) + self.level_embed[level])
            src = torch.cat(srcs, 1)  # [B,S,d]
            pos_flat = torch.cat(pos, 1)
            reference = encoder_reference_points(spatial_shapes, device=device, dtype=src.dtype)  # [S,2]
            reference = reference[None, :, None, :].expand(B, -1, len(ENCODER_LEVELS), -1)
            for layer in self.encoder:
                src = layer(src, pos_flat, reference, spatial_shapes)
            maps = src.split([h * w for h, w in spatial_shapes], dim=1)
            return [
                level_map.transpose(1, 2).reshape(B, self.cfg.dim, h, w)
                for level_map, (h, w) in zip(maps, spatial_shapes)
            ]

    def forward_output(self, res2: torch.Tensor, upsampled: torch.Tensor) -> torch.Tensor:
        """res2: [B,C2,H/4,W/4]; upsampled: [B,d,H/4,W/4] (the stride-8 map brought to stride 4)
        -> mask_features [B,mask_dim,H/4,W/4]."""
        if res2.dim() != 4 or res2.shape[1] != self.in_channels["res2"]:
            raise InputError(
                f"pixel decoder res2: expected [B,{self.in_channels['res2']},h,w], got {list(res2.shape)}"
            )
        if upsampled.shape != (res2.shape[0], self.cfg.dim, *res2.shape[2:]):
            raise InputError(
                f"pixel decoder upsampled: expected {[res2.shape[0], self.cfg.dim, *res2.shape[2:]]}, "
                f"got {list(upsampled.shape)}"
            )
        with torch.autocast(device_type=res2.device.type, enabled=False):
            fused = self.lateral(_at_least_float32(res2)) + _at_least_float32(upsampled)
            return self.mask_features(self.output_conv(fused))

    def forward(
        self, features: Mapping[str, torch.Tensor]
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """2D mode: -> (mask_features [B,mask_dim,H/4,W/4], [maps at strides 32, 16, 8])."""
        multi_scale = self.forward_encoder(features)
        res2 = features["res2"]
        upsampled = F.interpolate(
            _at_least_float32(multi_scale[-1]), size=res2.shape[-2:], mode="bilinear",
            align_corners=False
        )
        return self.forward_output(res2, upsampled), multi_scale

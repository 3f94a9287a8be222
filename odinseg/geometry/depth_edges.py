"""Depth-edge pixels: readings at a depth discontinuity (the "flying pixels" a depth sensor
mixes from a foreground and a background surface, which lie on neither)."""

from __future__ import annotations

import math

import torch


def depth_edge_pixels(depth: torch.Tensor, intrinsics: torch.Tensor, *, max_incidence_deg: float = 80.0,
                      min_ratio: float = 0.03) -> torch.Tensor:
    """Pixels whose depth jumps to a 4-neighbour by more than a surface could.

    depth [V,H,W] metres (<= 0 = no reading), intrinsics [V,3,3]. On a plane seen at incidence
    theta, neighbouring pixels differ in depth by about d * tan(theta) / fx; a pixel is an
    edge when some valid neighbour differs by more than d * max(tan(max_incidence) / fx,
    min_ratio) (``min_ratio`` keeps sensor noise from counting as a jump). Pixels without a
    reading are never edges and never neighbours. Returns [V,H,W] bool.
    """
    depth = depth.to(torch.float64)
    valid = depth > 0
    slope = math.tan(math.radians(max_incidence_deg)) / intrinsics[:, 0, 0].to(torch.float64)
    ratio = torch.clamp(slope, min=min_ratio)[:, None, None]  # [V,1,1]
    edge = torch.zeros_like(valid)
    for dim in (1, 2):  # rows, then columns: each pair of neighbours once
        near = depth.narrow(dim, 0, depth.shape[dim] - 1)
        far = depth.narrow(dim, 1, depth.shape[dim] - 1)
        both = valid.narrow(dim, 0, depth.shape[dim] - 1) & valid.narrow(dim, 1, depth.shape[dim] - 1)
        jump = (near - far).abs()
        near_edge = both & (jump > ratio * near)
        far_edge = both & (jump > ratio * far)
        edge.narrow(dim, 0, depth.shape[dim] - 1).logical_or_(near_edge)
        edge.narrow(dim, 1, depth.shape[dim] - 1).logical_or_(far_edge)
    return edge

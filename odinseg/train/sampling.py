"""Where the mask losses are evaluated: sampled image points (2D) and token subsets (3D).

2D (Mask2Former / PointRend): matching on ``num_points`` uniform points shared by all masks
of an image; the loss on ``num_points`` points per matched mask, ``importance`` of them the
most uncertain (|logit| smallest) among ``oversample * num_points`` uniform candidates, the
rest uniform. 3D (ODIN): matching and loss each on their own random subset of at most
``max_tokens`` target tokens.

Every random draw takes an explicit ``torch.Generator`` (on the CPU; results are moved to the
data's device), one per sample, so that the draws of a sample do not depend on which other
samples share its batch or its process (exact DDP equivalence and resume).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def point_sample(maps: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of maps at normalised points (``grid_sample``, align_corners=False).

    maps: [N, C, H, W]; coords: [N, P, 2] as (x, y) in [0, 1] over the map's full extent
    (so maps of different resolutions covering the same image agree) -> [N, C, P].
    Points within half a cell of the edge take the edge value (ours: PointRend pads with
    zeros, which pulls border logits towards 0).
    """
    grid = 2.0 * coords[:, None] - 1.0  # [N,1,P,2] in [-1, 1]
    return F.grid_sample(maps, grid.to(maps.dtype), mode="bilinear", padding_mode="border",
                         align_corners=False)[:, :, 0]


def uniform_coords(shape: tuple[int, ...], generator: torch.Generator,
                   device: torch.device | str = "cpu") -> torch.Tensor:
    """Uniform random points [*shape, 2] in [0, 1)^2."""
    return torch.rand(*shape, 2, generator=generator).to(device)


def importance_sample_coords(
    logits: torch.Tensor,
    num_points: int,
    oversample_ratio: float,
    importance_sample_ratio: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """Points where mask predictions are uncertain, plus uniform ones (PointRend training).

    logits: [N, h, w] mask logits -> coords [N, num_points, 2]: the first
    ``int(importance_sample_ratio * num_points)`` are the candidates with the smallest |logit|
    among ``int(oversample_ratio * num_points)`` uniform candidates, the rest are uniform.
    """
    num_masks = logits.shape[0]
    num_candidates = max(int(num_points * oversample_ratio), 1)
    num_uncertain = min(int(importance_sample_ratio * num_points), num_candidates)
    num_random = num_points - num_uncertain
    with torch.no_grad():
        candidates = uniform_coords((num_masks, num_candidates), generator, logits.device)
        values = point_sample(logits[:, None].detach(), candidates)[:, 0]  # [N, candidates]
        # the smallest |logit| first-k set, unsorted (the loss does not depend on the order);
        # the same comparisons as the largest of -|logit|, so ties resolve alike
        index = torch.topk(values.abs(), k=num_uncertain, dim=1, largest=False,
                           sorted=False).indices  # [N, uncertain]
        coords = torch.gather(candidates, 1, index[..., None].expand(-1, -1, 2))
        if num_random > 0:
            extra = uniform_coords((num_masks, num_random), generator, logits.device)
            coords = torch.cat([coords, extra], dim=1)
    return coords


def random_token_subset(num_tokens: int, max_tokens: int, generator: torch.Generator,
                        device: torch.device | str = "cpu") -> torch.Tensor | None:
    """Indices of at most ``max_tokens`` distinct random tokens, or None when all fit.

    Returns [min(num_tokens, max_tokens)] int64 (random order) or None (use every token).
    """
    if num_tokens <= max_tokens:
        return None
    return torch.randperm(num_tokens, generator=generator)[:max_tokens].to(device)

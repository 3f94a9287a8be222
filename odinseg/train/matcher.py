"""Hungarian matching of predicted queries to ground-truth instances (Mask2Former / ODIN).

The cost of assigning query q to target g is
``weight_class * (-softmax(class_logits)[q, class_g]) + weight_mask * BCE(q, g) + weight_dice * dice(q, g)``
with the mask terms computed on a set of sampled points (2D) or target tokens (3D) shared
by all masks of one sample. Costs of every decoder layer are computed in one batched einsum;
only the assignment itself (scipy ``linear_sum_assignment``) runs per layer.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from odinseg.errors import InputError


def pairwise_sigmoid_bce_reference(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean binary cross-entropy of every (prediction, target) pair of masks, term by term
    (Mask2Former's formulation).

    logits: [..., Q, P] mask logits; targets: [..., G, P] in [0, 1]  ->  [..., Q, G]
    (mean over the P points of BCE(sigmoid(logit), target)).
    """
    num_points = logits.shape[-1]
    pos = F.softplus(-logits)  # -log sigmoid(x): loss where the target is 1
    neg = F.softplus(logits)  # -log(1 - sigmoid(x)): loss where the target is 0
    cost = torch.einsum("...qp,...gp->...qg", pos, targets) + torch.einsum(
        "...qp,...gp->...qg", neg, 1.0 - targets
    )
    return cost / max(num_points, 1)


def pairwise_sigmoid_bce_fast(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """:func:`pairwise_sigmoid_bce_reference` with one softplus and one matrix product:
    softplus(-x) = softplus(x) - x, so sum_p [t softplus(-x) + (1 - t) softplus(x)]
    = sum_p softplus(x) - sum_p t x. Same shapes."""
    num_points = logits.shape[-1]
    cost = F.softplus(logits).sum(-1)[..., :, None] - torch.einsum("...qp,...gp->...qg", logits,
                                                                    targets)
    return cost / max(num_points, 1)


# The one place that picks the implementation ("fast" is the default).
PAIRWISE_BCE = {"fast": pairwise_sigmoid_bce_fast, "reference": pairwise_sigmoid_bce_reference}


def pairwise_sigmoid_bce(logits: torch.Tensor, targets: torch.Tensor, *,
                         impl: str = "fast") -> torch.Tensor:
    """Mean binary cross-entropy of every (prediction, target) pair of masks.

    logits: [..., Q, P] mask logits; targets: [..., G, P] in [0, 1]  ->  [..., Q, G]
    (mean over the P points of BCE(sigmoid(logit), target)). ``impl``: "fast" | "reference"
    (``PAIRWISE_BCE``).
    """
    if impl not in PAIRWISE_BCE:
        raise InputError(f"impl: expected one of {sorted(PAIRWISE_BCE)}, got {impl!r}")
    return PAIRWISE_BCE[impl](logits, targets)


def pairwise_dice(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Dice loss ``1 - (2|p.t| + 1) / (|p| + |t| + 1)`` of every pair; shapes as
    :func:`pairwise_sigmoid_bce` (p = sigmoid(logits))."""
    probs = logits.sigmoid()
    numerator = 2.0 * torch.einsum("...qp,...gp->...qg", probs, targets)
    denominator = probs.sum(-1)[..., :, None] + targets.sum(-1)[..., None, :]
    return 1.0 - (numerator + 1.0) / (denominator + 1.0)


@torch.no_grad()
def match_cost(
    class_logits: torch.Tensor,
    mask_logits: torch.Tensor,
    target_classes: torch.Tensor,
    target_masks: torch.Tensor,
    *,
    weight_class: float,
    weight_mask: float,
    weight_dice: float,
) -> torch.Tensor:
    """Assignment cost of every query to every target, for any number of leading (layer) dims.

    class_logits: [..., Q, C+1] (last column = no-object); mask_logits: [..., Q, P];
    target_classes: [G] model class indices; target_masks: [..., G, P] in [0, 1]
    -> cost [..., Q, G], computed outside autocast in float32 (float64 inputs stay float64).
    """
    dtype = torch.promote_types(mask_logits.dtype, torch.float32)
    with torch.autocast(device_type=class_logits.device.type, enabled=False):
        probs = class_logits.to(dtype).softmax(-1)  # [..., Q, C+1]
        cost_class = -probs[..., target_classes]  # [..., Q, G]
        mask_logits = mask_logits.to(dtype)
        target_masks = target_masks.to(dtype)
        cost = weight_class * cost_class
        if weight_mask:
            cost = cost + weight_mask * pairwise_sigmoid_bce(mask_logits, target_masks)
        if weight_dice:
            cost = cost + weight_dice * pairwise_dice(mask_logits, target_masks)
    return cost


def hungarian_match(cost: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Minimum-cost one-to-one assignment of a cost matrix [Q, G].

    Returns (query_index [K], target_index [K]) int64 on the CPU, K = min(Q, G), sorted by
    query index.
    """
    num_queries, num_targets = cost.shape
    if num_queries == 0 or num_targets == 0:
        empty = torch.zeros(0, dtype=torch.int64)
        return empty, empty.clone()
    matrix = cost.detach().to("cpu", torch.float64).numpy()
    if not np.isfinite(matrix).all():
        raise RuntimeError(
            "matching cost is not finite (NaN/inf in the model's class or mask logits: training diverged)"
        )
    rows, cols = linear_sum_assignment(matrix)
    return torch.as_tensor(rows, dtype=torch.int64), torch.as_tensor(cols, dtype=torch.int64)


def hungarian_match_layers(cost: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """:func:`hungarian_match` for each layer of a batched cost [L, Q, G]."""
    matrices = cost.detach().to("cpu", torch.float64)
    return [hungarian_match(matrices[layer]) for layer in range(matrices.shape[0])]

"""Set-prediction losses of ODIN / Mask2Former, with deep supervision.

For every supervised decoder output (all L of them with deep supervision, else the last):
match queries to ground-truth instances (:mod:`odinseg.train.matcher`), then

- classification: cross-entropy over C+1 classes, matched queries -> their instance's class,
  the rest -> no-object (weight ``no_object_weight``), normalised by the sum of weights;
- masks of matched pairs: sigmoid BCE (mean over points) + dice, summed over masks and
  divided by the number of ground-truth masks,

computed on sampled points in 2D and on random token subsets in 3D
(:mod:`odinseg.train.sampling`). Total = sum over layers of
``class_weight * ce + mask_weight * bce + dice_weight * dice``.

Distributed training: both normalisers (mask count and class-weight sum) are summed over all
processes (``all_reduce``) and divided by the world size, so that DDP's gradient averaging
gives exactly the gradient of one process on the concatenated batch (ours; the official code
normalises the classification term per process).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from odinseg.errors import InputError
from odinseg.train.matcher import hungarian_match_layers, match_cost
from odinseg.train.sampling import (
    importance_sample_coords,
    point_sample,
    random_token_subset,
    uniform_coords,
)


@dataclass
class LossConfig:
    """Loss and matching weights and the point/token sampling of the mask losses."""

    class_weight: float = 2.0
    mask_weight: float = 15.0  # sigmoid BCE (5.0 in Mask2Former's COCO runs)
    dice_weight: float = 6.0  # (5.0 in Mask2Former's COCO runs)
    no_object_weight: float = 0.1
    deep_supervision: bool = True
    num_points: int = 12544  # 2D points for matching and for the loss
    oversample_ratio: float = 3.0
    importance_sample_ratio: float = 0.75
    max_tokens: int = 50000  # 3D tokens for matching and (another subset) for the loss


@dataclass
class Targets:
    """Ground truth of one sample (model class indices, not dataset label ids).

    classes: [G] int64 in [0, C). 2D samples: ``masks [G,H,W]`` bool at the model input's
    resolution (the criterion pads them to the padded input). 3D samples:
    ``point_instance [M]`` int64, the index into ``classes`` of every target point's
    instance (-1 = none); token masks follow from ``ODINOutput.point_to_token`` (and its
    ``point_to_voxel`` / ``voxel_to_token`` when present, see :func:`token_masks`).
    """

    classes: torch.Tensor
    masks: torch.Tensor | None = None
    point_instance: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> Targets:
        return Targets(
            classes=self.classes.to(device),
            masks=None if self.masks is None else self.masks.to(device),
            point_instance=None if self.point_instance is None else self.point_instance.to(device),
        )


@dataclass
class LossOutput:
    """``loss``: the scalar to back-propagate; ``terms``: detached floats for logging."""

    loss: torch.Tensor
    terms: dict[str, float] = field(default_factory=dict)


def sigmoid_bce_loss(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Per-mask mean BCE. logits, targets: [K, P] -> [K]."""
    return F.binary_cross_entropy_with_logits(logits, targets, reduction="none").mean(-1)


def dice_loss(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Per-mask dice loss ``1 - (2 sum(p t) + 1) / (sum p + sum t + 1)``. [K, P] -> [K]."""
    probs = logits.sigmoid()
    numerator = 2.0 * (probs * targets).sum(-1)
    denominator = probs.sum(-1) + targets.sum(-1)
    return 1.0 - (numerator + 1.0) / (denominator + 1.0)


def _majority_masks(members: torch.Tensor, groups: torch.Tensor, num_groups: int,
                    num_instances: int) -> torch.Tensor:
    """[G, num_groups] float: group j belongs to instance g when more than half of its members do.

    members: [N] instance index of every member (-1 = none); groups: [N] group of every member.
    """
    per_group = torch.bincount(groups, minlength=num_groups)  # [num_groups]
    labelled = members >= 0
    flat = members[labelled] * num_groups + groups[labelled]
    counts = torch.bincount(flat, minlength=num_instances * num_groups)[: num_instances * num_groups]
    return (2 * counts.view(num_instances, num_groups) > per_group[None]).to(torch.float32)


def token_masks(point_instance: torch.Tensor, point_to_token: torch.Tensor, num_tokens: int,
                num_instances: int, *, point_to_voxel: torch.Tensor | None = None,
                voxel_to_token: torch.Tensor | None = None) -> torch.Tensor:
    """Ground-truth token masks from per-point instances (docs/design.md#segments).

    With the 2 cm target voxels (``point_to_voxel [M]``, ``voxel_to_token [Tv]``): a voxel
    belongs to instance g when more than half of its points do, and a token (segment) when
    more than half of its voxels do (the segment's mean of the voxel masks, thresholded at
    0.5). Without them, a token belongs to g when more than half of its points do.
    point_instance: [M] in [-1, G); point_to_token: [M] in [0, T) -> masks [G, T] float (0/1).
    """
    device = point_to_token.device
    point_instance = point_instance.to(device)
    if point_to_voxel is None or voxel_to_token is None:
        return _majority_masks(point_instance, point_to_token, num_tokens, num_instances)
    num_voxels = voxel_to_token.shape[0]
    voxel_masks = _majority_masks(point_instance, point_to_voxel.to(device), num_voxels, num_instances)
    # the voxel's instance (-1 = none): at most one instance holds a strict majority
    voxel_instance = torch.where(voxel_masks.any(0), voxel_masks.argmax(0), -1)
    return _majority_masks(voxel_instance, voxel_to_token.to(device), num_tokens, num_instances)


def _loss_dtype(tensor: torch.Tensor) -> torch.dtype:
    """float32 for low-precision (AMP) tensors; float64 stays float64 (reference tests)."""
    return torch.promote_types(tensor.dtype, torch.float32)


class SetCriterion:
    """Matching + losses for ODIN outputs (see the module docstring).

    ``all_reduce``: sums a tensor over processes in place (None: single process);
    ``world_size``: the number of processes.
    """

    def __init__(self, config: LossConfig, num_classes: int, *,
                 all_reduce: Callable[[torch.Tensor], None] | None = None, world_size: int = 1):
        self.config = config
        self.num_classes = num_classes
        self.all_reduce = all_reduce
        self.world_size = world_size

    def __call__(self, output, targets: Sequence[Targets], sample_seeds: Sequence[int]) -> LossOutput:
        """output: an ODINOutput (class_logits [L,B,Q,C+1]; mask_logits [L,B,Q,h,w] in 2D or a
        list of [L,Q,T_b] in 3D with point_to_token); targets, sample_seeds: one per sample."""
        cfg = self.config
        class_logits = output.class_logits
        num_layers, batch_size, num_queries, num_logits = class_logits.shape
        if num_logits != self.num_classes + 1:
            raise InputError(f"class_logits: expected {self.num_classes + 1} classes (incl. no-object), "
                             f"got {num_logits}")
        if len(targets) != batch_size or len(sample_seeds) != batch_size:
            raise InputError(f"targets/sample_seeds: expected {batch_size} (one per sample), "
                             f"got {len(targets)}/{len(sample_seeds)}")
        # supervised layers as a slice (a view): indexing with a list would copy, and its
        # backward would allocate a zero gradient of the whole tensor per sample
        layers = slice(0 if cfg.deep_supervision else num_layers - 1, num_layers)
        class_logits = class_logits[layers]
        num_supervised = class_logits.shape[0]
        dtype = _loss_dtype(class_logits)
        class_logits = class_logits.to(dtype)
        is_3d = isinstance(output.mask_logits, (list, tuple))
        if not is_3d:  # per-sample views whose backward is one stack, [L', Q, h, w] each
            sample_logits = output.mask_logits[layers].to(dtype).unbind(1)

        target_classes = torch.full((num_supervised, batch_size, num_queries), self.num_classes,
                                    dtype=torch.int64, device=class_logits.device)
        bce_sum = class_logits.new_zeros(num_supervised)
        dice_sum = class_logits.new_zeros(num_supervised)
        num_masks = 0
        for b, (target, seed) in enumerate(zip(targets, sample_seeds)):
            generator = torch.Generator().manual_seed(int(seed))
            if is_3d:
                logits = output.mask_logits[b][layers].to(dtype)  # [L', Q, T]
                voxels = [getattr(output, name, None) for name in ("point_to_voxel", "voxel_to_token")]
                classes, masks = self._targets_3d(target, output.point_to_token[b], logits.shape[-1],
                                                  *(None if v is None else v[b] for v in voxels))
                matches, bce, dice = self._masks_3d(class_logits[:, b], logits, classes, masks, generator)
            else:
                logits = sample_logits[b]  # [L', Q, h, w]
                classes, masks = self._targets_2d(target, logits.shape[-2:])
                matches, bce, dice = self._masks_2d(class_logits[:, b], logits, classes, masks, generator)
            bce_sum = bce_sum + bce
            dice_sum = dice_sum + dice
            num_masks += int(classes.numel())
            for layer, (query_index, target_index) in enumerate(matches):
                target_classes[layer, b, query_index.to(target_classes.device)] = classes[
                    target_index.to(classes.device)]

        class_weights = torch.ones(self.num_classes + 1, dtype=dtype, device=class_logits.device)
        class_weights[-1] = cfg.no_object_weight
        # Weighted NLL summed per layer; normalised below by the (global) sum of weights.
        nll = F.cross_entropy(class_logits.flatten(0, 2), target_classes.flatten(), weight=class_weights,
                              reduction="none").view(num_supervised, -1).sum(-1)
        weight_sum = class_weights[target_classes[-1]].sum().detach()

        stats = torch.stack([weight_sum.to(torch.float64).cpu(), torch.tensor(float(num_masks),
                                                                           dtype=torch.float64)])
        if self.all_reduce is not None:
            stats = stats.to(class_logits.device)
            self.all_reduce(stats)
            stats = stats.cpu()
        weight_norm = float(stats[0]) / self.world_size
        mask_norm = max(float(stats[1]), 1.0) / self.world_size

        loss_ce = nll / weight_norm
        loss_mask = bce_sum / mask_norm
        loss_dice = dice_sum / mask_norm
        per_layer = cfg.class_weight * loss_ce + cfg.mask_weight * loss_mask + cfg.dice_weight * loss_dice
        loss = per_layer.sum()
        terms = {
            "loss": float(loss.detach()),
            "loss_ce": float(loss_ce[-1].detach()),
            "loss_mask": float(loss_mask[-1].detach()),
            "loss_dice": float(loss_dice[-1].detach()),
            "num_masks": float(num_masks),
        }
        return LossOutput(loss=loss, terms=terms)

    # ------------------------------------------------------------------ targets

    def _check_classes(self, classes: torch.Tensor) -> torch.Tensor:
        classes = classes.to(torch.int64).flatten()
        if classes.numel() and (int(classes.min()) < 0 or int(classes.max()) >= self.num_classes):
            raise InputError(f"target classes: expected model class indices in [0, {self.num_classes}), "
                             f"got values in [{int(classes.min())}, {int(classes.max())}]")
        return classes

    def _targets_3d(self, target: Targets, point_to_token: torch.Tensor, num_tokens: int,
                    point_to_voxel: torch.Tensor | None = None, voxel_to_token: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(classes [G], token masks [G, T]) with instances that own no token dropped."""
        if target.point_instance is None:
            raise InputError("targets: 3D samples need point_instance (per target point), got None")
        classes = self._check_classes(target.classes).to(point_to_token.device)
        if target.point_instance.shape != point_to_token.shape:
            raise InputError(f"point_instance: expected shape {list(point_to_token.shape)} "
                             f"(one per target point), got {list(target.point_instance.shape)}")
        masks = token_masks(target.point_instance, point_to_token, num_tokens, classes.numel(),
                            point_to_voxel=point_to_voxel, voxel_to_token=voxel_to_token)
        keep = masks.any(-1)
        return classes[keep], masks[keep]

    def _targets_2d(self, target: Targets, mask_hw: torch.Size) -> tuple[torch.Tensor, torch.Tensor]:
        """(classes [G], masks [G, 4h, 4w] float) padded to the padded input; empty masks dropped."""
        if target.masks is None:
            raise InputError("targets: 2D samples need masks [G,H,W], got None")
        classes = self._check_classes(target.classes).to(target.masks.device)
        masks = target.masks
        if masks.dim() != 3 or masks.shape[0] != classes.numel():
            raise InputError(f"target masks: expected shape [G={classes.numel()},H,W], got {list(masks.shape)}")
        padded_h, padded_w = 4 * mask_hw[0], 4 * mask_hw[1]
        height, width = masks.shape[-2:]
        if height > padded_h or width > padded_w:
            raise InputError(f"target masks: {height}x{width} is larger than the padded input "
                             f"{padded_h}x{padded_w}")
        masks = F.pad(masks.to(torch.float32), (0, padded_w - width, 0, padded_h - height))
        keep = masks.flatten(1).any(-1)
        return classes[keep], masks[keep]

    # ------------------------------------------------------------------ mask losses

    def _masks_3d(self, class_logits: torch.Tensor, logits: torch.Tensor, classes: torch.Tensor,
                  masks: torch.Tensor, generator: torch.Generator):
        """Matching and mask losses on token subsets. class_logits [L,Q,C+1]; logits [L,Q,T];
        masks [G,T] -> (matches per layer, bce sum [L], dice sum [L])."""
        cfg = self.config
        num_layers, _, num_tokens = logits.shape
        device = logits.device
        masks = masks.to(device=device, dtype=logits.dtype)
        subsets = [random_token_subset(num_tokens, cfg.max_tokens, generator, device)
                   for _ in range(num_layers)]
        subset_logits = torch.stack([logits[layer] if index is None else logits[layer][:, index]
                                     for layer, index in enumerate(subsets)])  # [L, Q, S]
        subset_masks = torch.stack([masks if index is None else masks[:, index]
                                    for index in subsets])  # [L, G, S]
        cost = match_cost(class_logits, subset_logits, classes.to(device), subset_masks,
                          weight_class=cfg.class_weight, weight_mask=cfg.mask_weight,
                          weight_dice=cfg.dice_weight)
        matches = hungarian_match_layers(cost)
        bce = logits.new_zeros(num_layers)
        dice = logits.new_zeros(num_layers)
        if classes.numel() == 0:
            # no instance: keep the mask head in the graph with a zero loss
            return matches, bce + 0.0 * logits.sum(), dice
        preds, gts = [], []
        for layer, (query_index, target_index) in enumerate(matches):
            index = random_token_subset(num_tokens, cfg.max_tokens, generator, device)
            pred = logits[layer][query_index.to(device)]  # [K, T]
            gt = masks[target_index.to(device)]
            preds.append(pred if index is None else pred[:, index])
            gts.append(gt if index is None else gt[:, index])
        preds = torch.stack(preds)  # [L, K, S]
        gts = torch.stack(gts)
        bce = sigmoid_bce_loss(preds.flatten(0, 1), gts.flatten(0, 1)).view(num_layers, -1).sum(-1)
        dice = dice_loss(preds.flatten(0, 1), gts.flatten(0, 1)).view(num_layers, -1).sum(-1)
        return matches, bce, dice

    def _masks_2d(self, class_logits: torch.Tensor, logits: torch.Tensor, classes: torch.Tensor,
                  masks: torch.Tensor, generator: torch.Generator):
        """Matching on uniform points, losses on importance-sampled points. class_logits
        [L,Q,C+1]; logits [L,Q,h,w]; masks [G,H,W] -> (matches, bce sum [L], dice sum [L])."""
        cfg = self.config
        num_layers = logits.shape[0]
        device = logits.device
        masks = masks.to(device=device, dtype=logits.dtype)
        num_targets = masks.shape[0]
        with torch.no_grad():
            coords = uniform_coords((num_layers, cfg.num_points), generator, device)  # [L, P, 2]
            pred_points = point_sample(logits.detach(), coords)  # [L, Q, P]
            # one grid of all layers' points: [1, G, L*P] -> [L, G, P]
            gt_points = point_sample(masks[None], coords.reshape(1, -1, 2))[0]
            gt_points = gt_points.view(num_targets, num_layers, cfg.num_points).transpose(0, 1)
        cost = match_cost(class_logits, pred_points, classes.to(device), gt_points,
                          weight_class=cfg.class_weight, weight_mask=cfg.mask_weight,
                          weight_dice=cfg.dice_weight)
        matches = hungarian_match_layers(cost)
        bce = logits.new_zeros(num_layers)
        dice = logits.new_zeros(num_layers)
        if num_targets == 0:
            return matches, bce + 0.0 * logits.sum(), dice
        query_index = torch.stack([q for q, _ in matches]).to(device)  # [L, K]
        target_index = torch.stack([t for _, t in matches]).to(device)
        num_matched = query_index.shape[1]
        layer_index = torch.arange(num_layers, device=device)[:, None].expand(-1, num_matched)
        pred_maps = logits[layer_index, query_index].flatten(0, 1)  # [L*K, h, w]
        gt_maps = masks[target_index.flatten()]  # [L*K, H, W]
        coords = importance_sample_coords(pred_maps, cfg.num_points, cfg.oversample_ratio,
                                          cfg.importance_sample_ratio, generator)
        pred_points = point_sample(pred_maps[:, None], coords)[:, 0]  # [L*K, P]
        with torch.no_grad():
            gt_points = point_sample(gt_maps[:, None], coords)[:, 0]
        bce = sigmoid_bce_loss(pred_points, gt_points).view(num_layers, num_matched).sum(-1)
        dice = dice_loss(pred_points, gt_points).view(num_layers, num_matched).sum(-1)
        return matches, bce, dice

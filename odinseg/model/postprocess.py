"""From one scene's (or image's) final logits to instances and a semantic map (docs/design.md#postprocess).

Instances: softmax over C+1 classes, the no-object column dropped (and any ignored class
columns, e.g. wall/floor for ScanNet-20 instances); the top-k (k = Q by default) of the
flattened query x class scores; mask = logit > 0; score = class probability x mean sigmoid
inside the mask. No NMS and no score threshold (deployment options belong to the API).
Semantic: argmax_c sum_q p(q, c) * sigmoid(m_q).

Tokens ``T`` are whatever the masks are predicted on (pixels, target voxels or segments);
broadcast to points with ``odinseg.geometry.segment_broadcast`` / ``point_to_token``.

:func:`decode_scene` and :func:`decode_image` take a model output (``ODINOutput``) to
instances on its target points / image pixels: the one decoder of the API and of
validation. How a model wants its outputs read travels with the output
(``ODINOutput.scores_over_points`` and ``skips_classes_2d``, set by the model's token mode).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from odinseg.errors import InputError


def _check_logits(class_logits: torch.Tensor, mask_logits: torch.Tensor) -> None:
    if class_logits.dim() != 2 or class_logits.shape[1] < 2:
        raise InputError(f"class_logits: expected shape [Q,C+1] with C >= 1, got {list(class_logits.shape)}")
    if mask_logits.dim() != 2 or mask_logits.shape[0] != class_logits.shape[0]:
        raise InputError(f"mask_logits: expected shape [Q,T] with Q = {class_logits.shape[0]}, "
                         f"got {list(mask_logits.shape)}")
    for name, tensor in (("class_logits", class_logits), ("mask_logits", mask_logits)):
        if not torch.isfinite(tensor).all():
            raise InputError(f"{name}: expected finite values, got NaN/inf")


def _at_least_float32(x: torch.Tensor) -> torch.Tensor:
    """Half and bfloat16 logits in float32 for scoring; float32 and float64 stay as they are."""
    return x.to(torch.promote_types(x.dtype, torch.float32))


def _class_probabilities(class_logits: torch.Tensor, ignore_classes: Sequence[int]) -> torch.Tensor:
    """Softmax over C+1, no-object column dropped: [Q,C]; ignored columns are validated."""
    num_classes = class_logits.shape[1] - 1
    for c in ignore_classes:
        if not 0 <= int(c) < num_classes:
            raise InputError(f"ignore_classes: expected model class indices in [0, {num_classes}), got {c}")
    return _at_least_float32(class_logits).softmax(-1)[:, :-1]


def instances_from_logits(
    class_logits: torch.Tensor,
    mask_logits: torch.Tensor,
    *,
    topk: int | None = None,
    ignore_classes: Sequence[int] = (),
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Instance masks, classes and scores from one prediction.

    class_logits: [Q,C+1] (last column = no object); mask_logits: [Q,T].
    topk: how many (query, class) pairs to keep (default Q, at most the number of scored pairs).
    ignore_classes: model class indices that never become instances.
    Returns masks bool [K,T], classes [K] int64 (model class index), scores [K] float32 (float64
    for float64 logits), in descending order of class probability (ties: lower query, then lower class first).
    """
    _check_logits(class_logits, mask_logits)
    probs = _class_probabilities(class_logits, ignore_classes)  # [Q,C]
    num_queries, num_classes = probs.shape
    keep = torch.ones(num_classes, dtype=torch.bool, device=probs.device)
    keep[list(ignore_classes)] = False
    kept_classes = torch.nonzero(keep).flatten()  # [C']
    if kept_classes.numel() == 0:
        raise InputError("ignore_classes: expected at least one class left to predict")
    flat = probs[:, kept_classes].flatten()  # [Q*C'], query-major
    k = num_queries if topk is None else int(topk)
    if k < 0:
        raise InputError(f"topk: expected a non-negative count, got {k}")
    k = min(k, flat.numel())
    order = torch.sort(flat, descending=True, stable=True).indices[:k]
    query = order // kept_classes.numel()
    classes = kept_classes[order % kept_classes.numel()]
    class_scores = flat[order]
    logits = _at_least_float32(mask_logits[query])  # [K,T]
    masks = logits > 0
    mask_scores = (logits.sigmoid() * masks).sum(1) / (masks.sum(1).to(logits.dtype) + 1e-6)
    return masks, classes, class_scores * mask_scores


def image_mask_logits(mask_logits: torch.Tensor, padded_hw: Sequence[int], image_hw: Sequence[int]) -> torch.Tensor:
    """2D mask logits at the image's pixels: mask_logits [Q,h,w] (stride 4 of the padded input)
    -> bilinear to ``padded_hw``, cropped to ``image_hw`` -> [Q,H,W]."""
    padded = tuple(int(s) for s in padded_hw)
    logits = torch.nn.functional.interpolate(mask_logits[None], size=padded, mode="bilinear", align_corners=False)
    return logits[0, :, :int(image_hw[0]), :int(image_hw[1])]


def semantic_scores(class_logits: torch.Tensor, mask_logits: torch.Tensor) -> torch.Tensor:
    """Per-class semantic scores [C,T] = sum_q p(q, c) * sigmoid(m_q) (no-object dropped).
    class_logits: [Q,C+1]; mask_logits: [Q,T]."""
    probs = _at_least_float32(class_logits).softmax(-1)[:, :-1]  # [Q,C]
    return torch.einsum("qc,qt->ct", probs, _at_least_float32(mask_logits).sigmoid())


def semantic_from_logits(
    class_logits: torch.Tensor,
    mask_logits: torch.Tensor,
    *,
    ignore_classes: Sequence[int] = (),
) -> torch.Tensor:
    """Per-token model class index [T]: argmax_c sum_q p(q, c) * sigmoid(m_q).

    class_logits: [Q,C+1]; mask_logits: [Q,T]; ``ignore_classes`` are never predicted.
    """
    _check_logits(class_logits, mask_logits)
    _class_probabilities(class_logits, ignore_classes)  # validates ignore_classes
    scores = semantic_scores(class_logits, mask_logits)  # [C,T]
    if ignore_classes:
        if len(set(int(c) for c in ignore_classes)) >= scores.shape[0]:
            raise InputError("ignore_classes: expected at least one class left to predict")
        scores[list(ignore_classes)] = -1.0
    return scores.argmax(0)


@dataclass
class Decoded:
    """Instances of one scene or image. masks [K,M] bool over the M target points (3D) or the
    H*W pixels (2D, row-major); classes [K] model class indices; scores [K] float32, in
    descending class probability; semantic [C,M] per-class semantic scores (None unless asked)."""

    masks: torch.Tensor
    classes: torch.Tensor
    scores: torch.Tensor
    semantic: torch.Tensor | None = None


def decode_scene(output, scene: int = 0, *, topk: int | None = None, ignore_classes: Sequence[int] = (),
                 device: str | torch.device | None = None) -> Decoded:
    """The final prediction of scene ``scene`` of a 3D model output, on its target points.

    ``ignore_classes`` (e.g. ``ClassList.stuff_classes``) never become instances; ``device``:
    where to decode (None: where the output is). An output whose ``scores_over_points`` is set
    (official token mode) scores masks over target points instead of tokens."""
    class_logits = output.class_logits[-1, scene].float().to(device)  # [Q,C+1]
    token_logits = output.mask_logits[scene][-1].float().to(device)  # [Q,T]
    point_to_token = output.point_to_token[scene].to(device)  # [M]
    if getattr(output, "scores_over_points", False):
        token_logits = token_logits[:, point_to_token]
        point_to_token = torch.arange(point_to_token.numel(), device=point_to_token.device)
    masks, classes, scores = instances_from_logits(class_logits, token_logits, topk=topk,
                                                   ignore_classes=ignore_classes)
    semantic = semantic_scores(class_logits, token_logits)[:, point_to_token]
    return Decoded(masks[:, point_to_token], classes, scores.float(), semantic)


def decode_image(output, image_hw: Sequence[int], image: int = 0, *, topk: int | None = None,
                 ignore_classes: Sequence[int] = (), semantic: bool = True,
                 device: str | torch.device | None = None) -> Decoded:
    """The final prediction of image ``image`` of a 2D model output at ``image_hw`` (the
    unpadded input size): masks bilinearly upsampled from stride 4 (see
    :func:`image_mask_logits`). ``ignore_classes`` apply unless the output's
    ``skips_classes_2d`` is False (official token mode skips none in 2D); ``semantic``: also
    the per-pixel semantic scores."""
    class_logits = output.class_logits[-1, image].float().to(device)  # [Q,C+1]
    logits = image_mask_logits(output.mask_logits[-1, image].float(), output.padded_hw, image_hw)
    logits = logits.to(device).flatten(1)  # [Q,H*W]
    ignore = ignore_classes if getattr(output, "skips_classes_2d", True) else ()
    masks, classes, scores = instances_from_logits(class_logits, logits, topk=topk, ignore_classes=ignore)
    return Decoded(masks, classes, scores.float(), semantic_scores(class_logits, logits) if semantic else None)

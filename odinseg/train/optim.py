"""AdamW with ODIN's parameter groups, warm-up + step learning-rate drops, gradient clipping.

Groups (Mask2Former / ODIN): no weight decay on normalisation layers, embeddings (learned
queries, level / position embeddings, Swin's relative position tables) and biases; the 2D
backbone trains at ``backbone_lr_multiplier`` x lr, except the new 3D fusion layers
interleaved into it, which train at the full lr.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import torch
from torch import nn

from odinseg.errors import InputError

# Parameters with these names are embeddings (no weight decay) even when not in nn.Embedding.
EMBEDDING_NAMES = ("relative_position_bias_table", "absolute_pos_embed", "pos_embed", "level_embed",
                   "query_embed", "query_feat", "token_embed")


@dataclass
class OptimConfig:
    """Optimiser and schedule. Step drops: lr *= ``lr_drop_factor`` at each step in ``lr_drops``."""

    lr: float = 1e-4
    weight_decay: float = 0.05
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    backbone_lr_multiplier: float = 0.1
    backbone_prefix: str = "backbone."  # parameter-name prefix of the 2D backbone
    fusion_keywords: tuple[str, ...] = ("fusion",)  # names of new 3D layers inside the backbone
    warmup_steps: int = 10
    warmup_factor: float = 1.0  # lr factor at step 0, rising linearly to 1 at warmup_steps
    lr_drops: tuple[int, ...] = ()
    lr_drop_factor: float = 0.1
    grad_clip_norm: float = 0.01  # full-model L2 norm; 0 disables


def _is_norm(module: nn.Module) -> bool:
    norm_types = (nn.modules.batchnorm._NormBase, nn.LayerNorm, nn.GroupNorm, nn.LocalResponseNorm)
    return isinstance(module, norm_types) or "norm" in type(module).__name__.lower()


def parameter_groups(model: nn.Module, config: OptimConfig) -> list[dict]:
    """AdamW groups: {params, lr, weight_decay, name} for (backbone or not) x (decay or not).

    Every trainable parameter lands in exactly one group; frozen ones are left out.
    """
    groups: dict[tuple[bool, bool], dict] = {}
    seen: set[int] = set()
    for module_name, module in model.named_modules():
        for param_name, param in module.named_parameters(recurse=False):
            if not param.requires_grad or id(param) in seen:
                continue
            seen.add(id(param))
            name = f"{module_name}.{param_name}" if module_name else param_name
            no_decay = (_is_norm(module) or isinstance(module, nn.Embedding) or param_name == "bias"
                        or param_name in EMBEDDING_NAMES)
            in_backbone = name.startswith(config.backbone_prefix) and not any(
                key in name for key in config.fusion_keywords)
            key = (in_backbone, no_decay)
            if key not in groups:
                groups[key] = {
                    "params": [],
                    "lr": config.lr * (config.backbone_lr_multiplier if in_backbone else 1.0),
                    "weight_decay": 0.0 if no_decay else config.weight_decay,
                    "name": f"{'backbone' if in_backbone else 'head'}_{'no_decay' if no_decay else 'decay'}",
                }
            groups[key]["params"].append(param)
    for group in groups.values():
        group["base_lr"] = group["lr"]
    return [groups[key] for key in sorted(groups)]


# The one place that picks the AdamW implementation: "fused" (one kernel over all tensors of a
# group; several times faster on CPU, the same update up to float rounding) is the default,
# "reference" is PyTorch's per-tensor loop.
ADAMW_IMPLEMENTATIONS = {"fused": {"fused": True, "foreach": False},
                         "reference": {"fused": False, "foreach": False}}


def build_optimizer(model: nn.Module, config: OptimConfig, *, impl: str = "fused") -> torch.optim.AdamW:
    """AdamW over :func:`parameter_groups`; ``impl``: "fused" | "reference"
    (``ADAMW_IMPLEMENTATIONS``)."""
    if impl not in ADAMW_IMPLEMENTATIONS:
        raise InputError(f"impl: expected one of {sorted(ADAMW_IMPLEMENTATIONS)}, got {impl!r}")
    return torch.optim.AdamW(parameter_groups(model, config), lr=config.lr, betas=config.betas,
                             eps=config.eps, **ADAMW_IMPLEMENTATIONS[impl])


def load_optimizer_state(optimizer: torch.optim.Optimizer, state: dict) -> None:
    """``optimizer.load_state_dict(state)`` keeping the optimiser's own implementation flags
    (a saved state carries those of the code that wrote it, e.g. an unfused AdamW's)."""
    flags = {key: optimizer.defaults[key] for key in ("fused", "foreach") if key in optimizer.defaults}
    optimizer.load_state_dict(state)
    for group in optimizer.param_groups:
        group.update(flags)


def lr_factor(step: int, config: OptimConfig) -> float:
    """Learning-rate multiplier at optimiser step ``step`` (0-based): linear warm-up, step drops."""
    factor = config.lr_drop_factor ** bisect.bisect_right(sorted(config.lr_drops), step)
    if step < config.warmup_steps:
        alpha = step / config.warmup_steps
        factor *= config.warmup_factor * (1.0 - alpha) + alpha
    return factor


def set_learning_rate(optimizer: torch.optim.Optimizer, step: int, config: OptimConfig) -> float:
    """Set every group's lr for ``step``; returns the head (full) learning rate."""
    factor = lr_factor(step, config)
    for group in optimizer.param_groups:
        group["lr"] = group["base_lr"] * factor
    return config.lr * factor

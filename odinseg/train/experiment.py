"""The training configuration: one YAML file of typed sections, plus ``key=value`` overrides.

::

    preset: odin_tiny          # a registered odinseg.model.presets name giving the ODINConfig
    model: {decoder: {...}}    # partial ODINConfig keys applied on top of the preset
    data: {...}                # DataConfig
    augment: {...}             # AugmentConfig
    loss: {...}                # LossConfig
    optim: {...}               # OptimConfig
    train: {...}               # LoopConfig

The run folder keeps the fully resolved file (``RUN/config.yaml``: the preset expanded into
every model key), so a run can be reproduced from it alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from odinseg.config import apply_overrides, config_from_dict, config_to_dict, load_config
from odinseg.errors import InputError
from odinseg.train.augment import AugmentConfig
from odinseg.train.criterion import LossConfig
from odinseg.train.data import DataConfig
from odinseg.train.optim import OptimConfig


@dataclass
class LoopConfig:
    """Steps, precision, logging, checkpoints and validation."""

    max_steps: int = 1000
    # also stop once training (validation and checkpoints excluded) has run this many seconds of
    # ``budget_clock``: "wall" (elapsed), or "cpu" (this process's CPU time: immune to time
    # slices lost to other jobs on a shared machine when single-threaded); 0: no time limit
    max_seconds: float = 0.0
    budget_clock: Literal["wall", "cpu"] = "wall"
    grad_accum: int = 1  # micro-batches per optimiser step
    amp: Literal["off", "bf16", "fp16"] = "bf16"  # CUDA only; CPU runs in fp32
    device: Literal["auto", "cpu", "cuda"] = "auto"
    seed: int = 0
    deterministic: bool = True  # CPU: deterministic algorithms (bit-exact resume); CUDA: cuDNN
    num_threads: int = 0  # torch intra-op threads (0: torch's default)
    # training steps' kNN without the exactness pass (odinseg.geometry.fast_knn); false: the
    # exact, certified kNN of evaluation and inference
    fast_knn: bool = True
    log_every: int = 10
    checkpoint_every: int = 500
    keep_checkpoints: int = 3
    val_every: int = 0  # 0: validate only at the end (when validation scenes exist)
    validate: bool = True
    tensorboard: bool = True  # when the tensorboard package is installed
    init_weights: str = ""  # fresh runs: start from this checkpoint folder / .safetensors (by name)
    init_2d_only: bool = False  # copy only init_weights' 2D parts (the 3D layers keep their initialisation)
    # > 0: keep an exponential moving average of the weights (odinseg.train.ema); checkpoints
    # then hold the average as their model (validation and export use it) and the raw weights
    # for resuming
    ema_decay: float = 0.0


@dataclass
class ExperimentConfig:
    """Everything a training run needs (see the module docstring)."""

    preset: str = "odin_tiny"
    model: dict[str, Any] = field(default_factory=dict)
    data: DataConfig = field(default_factory=DataConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: LoopConfig = field(default_factory=LoopConfig)


def load_experiment(path: str | Path | None, overrides: list[str] | tuple[str, ...] = ()) -> ExperimentConfig:
    """The config file (or the defaults) with ``key=value`` overrides applied."""
    config = load_config(path, ExperimentConfig) if path is not None else ExperimentConfig()
    return apply_overrides(config, list(overrides))


def build_model_config(config: ExperimentConfig, num_classes: int):
    """The ODINConfig of a run: ``preset(num_classes)`` updated with the ``model`` keys."""
    from odinseg.model.odin import ODINConfig
    from odinseg.model.presets import build_preset

    try:
        base = build_preset(config.preset, num_classes=num_classes)
    except InputError as error:
        raise InputError(f"config key 'preset': {error}") from None
    return config_from_dict(ODINConfig, config.model, base=base, prefix="model")


def resolved(config: ExperimentConfig, model_config: Any) -> ExperimentConfig:
    """The experiment with its model section expanded to every key of ``model_config``."""
    data = config_to_dict(config)
    data["model"] = config_to_dict(model_config)
    return config_from_dict(ExperimentConfig, data)

"""The training loop: data, forward/backward and optimisation in :class:`Trainer`; logging,
checkpoints, validation and the time budget in its hooks (:mod:`odinseg.train.hooks`).

Run folder::

    RUN/config.yaml           the fully resolved ExperimentConfig
    RUN/metrics.jsonl         one JSON object per logged step / validation
    RUN/curves.png            loss and validation curves (matplotlib)
    RUN/tensorboard/          when the tensorboard package is installed
    RUN/checkpoints/step_<N>/ see odinseg.train.checkpoint

Reproducibility: every step reseeds python / numpy / torch from (seed, step, rank) and every
sample draws from its own seed, so the state at a step boundary is the model, the optimiser,
the step and the number of batches consumed. Resuming from a checkpoint therefore continues
the exact same computation (bit-identical weights on CPU).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import random
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from odinseg.config import config_to_dict, save_config
from odinseg.data.classes import ClassList
from odinseg.data.splits import has_split, list_scenes
from odinseg.errors import InputError
from odinseg.geometry import fast_knn
from odinseg.train import checkpoint as ckpt
from odinseg.train.criterion import SetCriterion
from odinseg.train.data import (
    CocoImageDataset,
    ImageDataset,
    SceneDataset,
    TrainBatch,
    category_pairs,
    class_list,
    coco_categories,
    collate,
    repeat_factors,
    repeated_scenes,
    scene_classes,
    seen_classes,
)
from odinseg.train.distributed import (
    DistributedContext,
    GlobalBatchSampler,
    all_reduce_sum,
    derive_seed,
    init_distributed,
    shutdown_distributed,
    wrap_model,
)
from odinseg.train.ema import WeightAverageHook
from odinseg.train.experiment import ExperimentConfig, build_model_config, resolved
from odinseg.train.hooks import (
    CheckpointHook,
    HookBase,
    LoggingHook,
    TimeBudgetHook,
    ValidationHook,
)
from odinseg.train.optim import build_optimizer, load_optimizer_state, set_learning_rate
from odinseg.train.validation import scene_frames_as_coco, validate, validate_2d

log = logging.getLogger("odinseg.train")

# Seed-stream tags (derive_seed's first key after the run seed).
_STEP_RNG, _MODALITY_RNG, _SAMPLER_3D, _SAMPLER_2D, _WORKER_RNG, _REPEAT_RNG = 11, 12, 13, 14, 15, 16

ModelBuilder = Callable[[ExperimentConfig, ClassList], tuple[torch.nn.Module, Any]]


def build_odin(config: ExperimentConfig, classes: ClassList) -> tuple[torch.nn.Module, Any]:
    """The ODIN model of a run and its ODINConfig (an open-vocabulary head's default label
    set: the names of ``classes``, the label set it trains on)."""
    from odinseg.model.odin import ODIN

    model_config = build_model_config(config, len(classes))
    head = model_config.class_head
    if head.kind == "text" and not head.class_names:
        model_config = dataclasses.replace(model_config,
                                           class_head=dataclasses.replace(head, class_names=tuple(classes.names)))
    return ODIN(model_config), model_config


def is_open_vocabulary(model_config: Any) -> bool:
    """Whether a model config has the text class head (its label set is an input)."""
    return getattr(getattr(model_config, "class_head", None), "kind", "linear") == "text"


@dataclass
class LabelSets:
    """What a run trains on: the 3D label set (also the checkpoint's), the class names of the
    2D batches, and how a COCO training set's category ids map onto 2D model classes."""

    train_3d: ClassList
    names_2d: tuple[str, ...]
    coco_category_to_class: dict[int, int]


def label_sets(config: ExperimentConfig, classes: ClassList, open_vocabulary: bool) -> LabelSets:
    """What each modality trains on: the 3D scenes ``classes`` minus ``data.holdout_classes``;
    2D batches the same list, or with ``data.coco_train`` its categories (closed vocabulary:
    they must be classes of ``classes``; open vocabulary: any names)."""
    data = config.data
    if data.holdout_classes and not open_vocabulary:
        raise InputError("data.holdout_classes: held-out classes can only be scored by the open-vocabulary "
                         "head (model.class_head.kind=text)")
    train_3d = seen_classes(classes, data.holdout_classes)
    names_2d, mapping = train_3d.names, {}
    if data.coco_train:
        categories = coco_categories(data.coco_train)
        if open_vocabulary:
            kept = [(cid, name) for cid, name in categories if name not in data.holdout_classes]
            names_2d = tuple(name for _, name in kept)
            mapping = {cid: index for index, (cid, _) in enumerate(kept)}
        else:
            unknown = [f"{name} ({cid})" for cid, name in categories if cid not in classes.ids]
            if unknown:
                raise InputError(f"data.coco_train: categories {unknown[:5]} are not in class list "
                                 f"{classes.name!r} (a closed-vocabulary head trains one label space; "
                                 "use model.class_head.kind=text for another)")
            mapping = {cid: train_3d.ids.index(cid) for cid, _ in categories}
    return LabelSets(train_3d=train_3d, names_2d=names_2d, coco_category_to_class=mapping)


@dataclass
class TrainResult:
    """What a finished run reports."""

    run_dir: Path
    step: int
    last_checkpoint: Path | None
    metrics: dict[str, float]


# ----------------------------------------------------------------------------- RNG state


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (1 << 32))
    torch.manual_seed(seed)


def rng_state() -> tuple[dict[str, Any], dict[str, Any]]:
    """(tensors, JSON) of the python, numpy and torch RNG states."""
    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    tensors = {"torch": torch.get_rng_state(), "numpy_keys": torch.from_numpy(keys.astype(np.int64))}
    if torch.cuda.is_available():
        tensors["cuda"] = torch.cuda.get_rng_state_all()
    state = {"python": [version, list(internal), gauss], "numpy": [kind, int(pos), int(has_gauss), float(cached)]}
    return tensors, state


def set_rng_state(tensors: dict[str, Any], state: dict[str, Any]) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, tensors["numpy_keys"].numpy().astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(tensors["torch"].cpu())
    if "cuda" in tensors and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([t.cpu() for t in tensors["cuda"]])


# ----------------------------------------------------------------------------- metrics


@dataclass
class TrainingClock:
    """Seconds spent in training steps (validation and checkpoints excluded), kept across resumes.

    ``wall_seconds`` is elapsed time; ``cpu_seconds`` this process's CPU time, which a shared
    machine's other jobs do not inflate (one thread, in-process data loading).
    """

    wall_seconds: float = 0.0
    cpu_seconds: float = 0.0

    def start(self) -> None:
        self._started = (time.perf_counter(), time.process_time())

    def stop(self) -> None:
        wall, cpu = self._started
        self.wall_seconds += time.perf_counter() - wall
        self.cpu_seconds += time.process_time() - cpu

    def spent(self, budget: float, clock: str) -> bool:
        return budget > 0 and (self.cpu_seconds if clock == "cpu" else self.wall_seconds) >= budget

    def record(self) -> dict[str, float]:
        return {"train_seconds": self.wall_seconds, "train_cpu_seconds": self.cpu_seconds}


class MetricsLog:
    """RUN/metrics.jsonl (+ TensorBoard when installed); rank 0 only."""

    def __init__(self, run_dir: Path, *, enabled: bool, tensorboard: bool):
        self.path = run_dir / "metrics.jsonl"
        self.enabled = enabled
        self.writer = None
        if enabled and tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is optional
                SummaryWriter = None
            if SummaryWriter is not None:
                self.writer = SummaryWriter(str(run_dir / "tensorboard"))

    def truncate_after(self, step: int) -> None:
        """Drop records past ``step`` (written by a run that was killed before its next checkpoint)."""
        if not self.enabled or not self.path.is_file():
            return
        kept = [line for line in self.path.read_text().splitlines()
                if line.strip() and json.loads(line).get("step", 0) <= step]
        self.path.write_text("".join(line + "\n" for line in kept))

    def write(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        with open(self.path, "a", encoding="utf-8") as handle:
            handle.write(json.dumps(record, allow_nan=True) + "\n")
        if self.writer is not None:
            for key, value in record.items():
                if key != "step" and isinstance(value, (int, float)) and math.isfinite(value):
                    self.writer.add_scalar(key, value, record["step"])

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def plot_curves(metrics_path: Path, out_path: Path) -> Path | None:
    """PNG of the training loss (raw and smoothed) and the validation metrics per step; None
    (with one log line) when matplotlib, an optional extra, is missing."""
    if not metrics_path.is_file():
        return None
    try:
        import matplotlib
    except ImportError:
        log.info("%s skipped: matplotlib is not installed (pip install 'odinseg[plot]')", out_path.name)
        return None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
    train = [(r["step"], r["loss"]) for r in records if "loss" in r]
    val_keys = ("val/mAP", "val/AP50", "val/AP25", "val/mIoU", "val/unseen_AP50", "val2d/AP", "val2d/AP50")
    val = {key: [(r["step"], r[key]) for r in records if isinstance(r.get(key), (int, float))] for key in val_keys}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    if train:
        steps, losses = zip(*train)
        axes[0].plot(steps, losses, alpha=0.35, label="loss")
        window = max(1, len(losses) // 20)
        smooth = np.convolve(losses, np.ones(window) / window, mode="valid")
        axes[0].plot(steps[window - 1:], smooth, label=f"mean of {window}")
        axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].set_title("training loss")
    axes[0].legend()
    for key, points in val.items():
        if points:
            steps, values = zip(*points)
            axes[1].plot(steps, values, marker="o", label=key.removeprefix("val/"))
    axes[1].set_xlabel("step")
    axes[1].set_title("validation")
    axes[1].set_ylim(0, 1)
    if any(val.values()):
        axes[1].legend()
    fig.tight_layout()
    fig.savefig(out_path, dpi=100)
    plt.close(fig)
    return out_path


def initialise_from(model: torch.nn.Module, path: str | Path, *, only_2d: bool = False) -> int:
    """Copy the weights of a checkpoint folder or ``.safetensors`` file whose names and shapes
    match ``model`` (e.g. 2D-pretrained weights into a model with new 3D layers); returns how
    many tensors were copied. Nothing matching is an error. ``only_2d``: leave the modules only
    3D mode uses (``three_d_modules()``: fusion layers, 3D position encoding) at their
    initialisation, so a checkpoint with trained 3D layers gives a 2D-pretrained start."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    file = path / "model.safetensors" if path.is_dir() else path
    if not file.is_file():
        raise InputError(f"train.init_weights {path}: no model.safetensors found")
    try:
        weights = load_file(str(file))
    except (SafetensorError, OSError) as error:
        raise InputError(f"train.init_weights {file}: not a readable safetensors file ({error})") from None
    own, kept_3d = model.state_dict(), set()
    if only_2d:
        if not hasattr(model, "three_d_modules"):
            raise InputError(f"train.init_2d_only: {type(model).__name__} names no 3D modules to leave out")
        three_d = {id(module) for module in model.three_d_modules()}
        kept_3d = {f"{prefix}.{name}" for prefix, module in model.named_modules() if id(module) in three_d
                   for name in module.state_dict()}
        own = {name: tensor for name, tensor in own.items() if name not in kept_3d}
    matching = {name: tensor for name, tensor in weights.items()
                if name in own and tuple(tensor.shape) == tuple(own[name].shape)}
    if not matching:
        raise InputError(f"train.init_weights {file}: no tensor matches this model by name and shape")
    skipped = sorted(set(weights) - set(matching) - kept_3d)
    if kept_3d:
        log.info("init_weights: %d tensors of the 3D layers keep their initialisation (train.init_2d_only)",
                 len(kept_3d & set(weights)))
    missing = sorted(set(own) - set(matching))
    if skipped:
        log.warning("init_weights: %d tensors do not fit the model (e.g. %s)", len(skipped), skipped[0])
    if missing:
        log.info("init_weights: %d model tensors keep their initialisation (e.g. %s)", len(missing), missing[0])
    with torch.no_grad():
        for name, tensor in matching.items():
            own[name].copy_(tensor.to(own[name].dtype))
    return len(matching)


# ----------------------------------------------------------------------------- the loop


def _worker_init(seed: int):
    def init(worker_id: int) -> None:
        # Samples draw from their own seeds; this only makes stray global draws reproducible.
        seed_everything(derive_seed(seed, _WORKER_RNG, worker_id))

    return init


def _loader(dataset, sampler: GlobalBatchSampler, num_workers: int, seed: int):
    from torch.utils.data import DataLoader

    return iter(DataLoader(dataset, batch_sampler=sampler, collate_fn=collate, num_workers=num_workers,
                           worker_init_fn=_worker_init(seed) if num_workers > 0 else None,
                           persistent_workers=num_workers > 0, pin_memory=False))


def _autocast_factory(amp: str, device: torch.device) -> Callable[[], Any]:
    if device.type != "cuda" or amp == "off":
        return nullcontext
    dtype = torch.bfloat16 if amp == "bf16" else torch.float16
    return lambda: torch.autocast(device_type="cuda", dtype=dtype)


def _configure_torch(config: ExperimentConfig, context: DistributedContext) -> None:
    if config.train.num_threads > 0:
        torch.set_num_threads(config.train.num_threads)
    if not config.train.deterministic:
        return
    if context.device.type == "cpu":
        torch.use_deterministic_algorithms(True, warn_only=True)
    else:  # CUDA scatter/index_add kernels have no deterministic variant; keep cuDNN reproducible
        torch.backends.cudnn.benchmark = False
        torch.backends.cudnn.deterministic = True


def train(config: ExperimentConfig, run_dir: str | Path, *, resume: bool = False,
          build_model: ModelBuilder = build_odin, show_progress: bool = True) -> TrainResult:
    """Train (or resume) a run into ``run_dir``; see the module docstring."""
    run_dir = Path(run_dir)
    context = init_distributed(config.train.device)
    # process-wide torch settings changed by the run are restored afterwards
    saved = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
             torch.get_num_threads(), torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic)
    try:
        trainer = Trainer(config, run_dir, context, resume=resume, build_model=build_model)
        trainer.hooks = default_hooks(trainer, show_progress=show_progress)
        return trainer.train()
    finally:
        torch.use_deterministic_algorithms(saved[0], warn_only=saved[1])
        torch.set_num_threads(saved[2])
        torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic = saved[3], saved[4]
        shutdown_distributed()


def _check_config(config: ExperimentConfig) -> None:
    loop = config.train
    if loop.max_steps < 0 or loop.grad_accum < 1:
        raise InputError(f"train.max_steps / train.grad_accum: expected >= 0 / >= 1, "
                         f"got {loop.max_steps} / {loop.grad_accum}")
    if not loop.max_seconds >= 0:
        raise InputError(f"train.max_seconds: expected >= 0 (0: no time limit), got {loop.max_seconds}")
    if not 0.0 <= config.data.prob_3d <= 1.0:
        raise InputError(f"config key 'data.prob_3d': expected a probability in [0, 1], got {config.data.prob_3d}")
    if not config.data.root:
        raise InputError("data root: not set (pass --data DIR or data.root=DIR)")


@dataclass
class StepResult:
    """One optimiser step: its modality, learning rate, gradient norm, loss terms (averaged
    over micro-batches) and the samples it consumed on all ranks."""

    mode: str
    lr: float
    grad_norm: float
    terms: dict[str, float]
    samples: int


class Trainer:
    """One run: the model, optimiser, data and state of the loop, and the hooks that do the
    rest (:mod:`odinseg.train.hooks`: logging, checkpoints, validation, the time budget).

    Constructing it reads the config, builds the model and data, and restores a checkpoint
    with ``resume``; :meth:`train` runs the loop. State the hooks read and write: ``step``,
    ``consumed`` (batches per modality), ``clock``, ``stop`` (the time budget is spent),
    ``last_step`` (a :class:`StepResult`), ``last_checkpoint``, ``last_val``, ``metrics``.
    """

    def __init__(self, config: ExperimentConfig, run_dir: Path, context: DistributedContext, *, resume: bool,
                 build_model: ModelBuilder) -> None:
        _check_config(config)
        loop = config.train
        _configure_torch(config, context)
        self.run_dir, self.context, self.device, self.loop = run_dir, context, context.device, loop
        self.classes = class_list(config.data.classes)
        train_folders = list_scenes(config.data.root, config.data.train_split)
        if config.data.repeat_threshold > 0:
            factors = repeat_factors([scene_classes(f, self.classes, config.data.label_column)
                                      for f in train_folders], config.data.repeat_threshold)
            train_folders = repeated_scenes(train_folders, factors, derive_seed(loop.seed, _REPEAT_RNG))
            log.info("repeat-factor sampling: %d training scenes as %d (largest factor %.2f)",
                     len(factors), len(train_folders), float(factors.max()))
        self.val_folders = _validation_folders(config) if loop.validate else []
        existing = ckpt.latest_checkpoint(run_dir)
        if existing is not None and not resume:
            raise InputError(f"run folder {run_dir}: already has checkpoints ({existing.name}); "
                             "pass --resume to continue it or choose a new --out")
        seed_everything(derive_seed(loop.seed))  # the same initial weights on every rank
        self.model, self.model_config = build_model(config, seen_classes(self.classes, config.data.holdout_classes))
        self.open_vocabulary = is_open_vocabulary(self.model_config)
        self.labels = label_sets(config, self.classes, self.open_vocabulary)
        self.names = {"3d": self.labels.train_3d.names, "2d": self.labels.names_2d}
        datasets = self._datasets(config, train_folders)
        self.config = resolved(config, self.model_config) if dataclass_like(self.model_config) else config
        self.model.to(self.device)
        self.optimizer = build_optimizer(self.model, self.config.optim)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.device.type == "cuda" and loop.amp == "fp16")
        self.autocast = _autocast_factory(loop.amp, self.device)

        self.step, self.consumed, self.clock = 0, {"3d": 0, "2d": 0}, TrainingClock()
        self.stop = False
        self.hooks: list[HookBase] = []
        self.last_step: StepResult | None = None
        self.last_val: dict[str, float] = {}
        self.resumed_from = ckpt.latest_checkpoint(run_dir) if resume else None
        self.last_checkpoint = self.resumed_from
        if self.resumed_from is None and loop.init_weights:
            loaded_names = initialise_from(self.model, loop.init_weights, only_2d=loop.init_2d_only)
            log.info("initialised %d tensors from %s", loaded_names, loop.init_weights)
        self._loaded = self._restore(config) if self.resumed_from is not None else None
        if context.is_main:
            run_dir.mkdir(parents=True, exist_ok=True)
            ckpt.remove_partial(run_dir)
            save_config(self.config, run_dir / "config.yaml")
        self.metrics = MetricsLog(run_dir, enabled=context.is_main, tensorboard=loop.tensorboard)
        if self.resumed_from is not None:
            self.metrics.truncate_after(self.step)
            log.info("resumed from %s at step %d", self.resumed_from, self.step)

        self.net = wrap_model(self.model, context)
        self.criteria = {mode: SetCriterion(self.config.loss, len(self.names[mode]), world_size=context.world_size,
                                            all_reduce=all_reduce_sum if context.distributed else None)
                         for mode in datasets}
        self.batch_sizes = {"3d": self.config.data.batch_size, "2d": self.config.data.batch_size_2d}  # per rank
        self.loaders = self._loaders(datasets)

    # ------------------------------------------------------------------ setup

    def _datasets(self, config: ExperimentConfig, train_folders: list[Path]) -> dict[str, Any]:
        data, labels = config.data, self.labels
        datasets: dict[str, Any] = {}
        if data.prob_3d > 0:
            datasets["3d"] = SceneDataset(train_folders, labels.train_3d, data, config.augment)
        if data.prob_3d < 1:
            datasets["2d"] = (CocoImageDataset(data.coco_train, labels.coco_category_to_class, config.augment)
                              if data.coco_train else ImageDataset(train_folders, labels.train_3d, data,
                                                                   config.augment))
        return datasets

    def _loaders(self, datasets: dict[str, Any]) -> dict[str, Any]:
        data, seed, context = self.config.data, self.loop.seed, self.context
        loaders = {}
        for mode, dataset in datasets.items():
            camera_drop = (data.camera_drop_prob, data.num_frames) if mode == "3d" else (0.0, 0)
            sampler = GlobalBatchSampler(len(dataset), self.batch_sizes[mode],
                                         seed=derive_seed(seed, _SAMPLER_3D if mode == "3d" else _SAMPLER_2D),
                                         rank=context.rank, world_size=context.world_size,
                                         start=self.consumed[mode], camera_drop=camera_drop)
            loaders[mode] = _loader(dataset, sampler, data.num_workers, seed)
        return loaders

    def _restore(self, config: ExperimentConfig) -> ckpt.Checkpoint:
        """Model, optimiser, scaler, RNG, step, consumed batches and clock of the checkpoint
        resumed from (the RNG only when the number of processes is unchanged)."""
        checkpoint = self.resumed_from
        loaded = ckpt.load_checkpoint(checkpoint)
        ckpt.check_model_state(checkpoint, loaded.model_state, self.model)
        # a run with a weight average saved the average as the model and its own weights apart
        self.model.load_state_dict(loaded.tensors.get("train_model", loaded.model_state))
        try:
            load_optimizer_state(self.optimizer, loaded.tensors["optimizer"])
        except (ValueError, KeyError) as error:
            raise InputError(f"checkpoint {checkpoint}: optimizer state does not fit this model ({error})") from None
        if loaded.state.get("scaler"):
            self.scaler.load_state_dict(loaded.state["scaler"])
        if self.context.world_size == loaded.state.get("world_size", 1):
            set_rng_state(loaded.tensors["rng"], loaded.state["rng"])
        self.step = loaded.step
        self.consumed = dict(loaded.state["consumed"])
        self.clock = TrainingClock(**loaded.state.get("clock", {}))
        changed = _changed_keys(loaded.state.get("config", {}), config_to_dict(self.config))
        if changed:
            log.warning("resuming with a changed config: %s", ", ".join(changed[:10]))
        return loaded

    # ------------------------------------------------------------------ the loop

    def train(self) -> TrainResult:
        if self._loaded is not None:
            for hook in self.hooks:
                hook.on_resume(self, self._loaded)
            self._loaded = None
        for hook in self.hooks:
            hook.before_train(self)
        self.model.train()
        while self.step < self.loop.max_steps and not self.stop:
            for hook in self.hooks:
                hook.before_step(self)
            self.clock.start()
            self.last_step = self.run_step()
            self.step += 1
            self.clock.stop()
            for hook in self.hooks:
                hook.after_step(self)
        for hook in self.hooks:
            hook.after_train(self)
        if self.context.is_main:
            plot_curves(self.metrics.path, self.run_dir / "curves.png")
        self.metrics.close()
        return TrainResult(run_dir=self.run_dir, step=self.step, last_checkpoint=self.last_checkpoint,
                           metrics=self.last_val)

    def run_step(self) -> StepResult:
        """One optimiser step over ``train.grad_accum`` micro-batches of one modality."""
        loop, context, optimizer = self.loop, self.context, self.optimizer
        # Everything random in this step derives from (seed, step, rank).
        seed_everything(derive_seed(loop.seed, _STEP_RNG, self.step, context.rank))
        modality_rng = np.random.default_rng(derive_seed(loop.seed, _MODALITY_RNG, self.step))
        mode = "3d" if "2d" not in self.loaders or ("3d" in self.loaders
                                                    and modality_rng.random() < self.config.data.prob_3d) else "2d"
        lr = set_learning_rate(optimizer, self.step, self.config.optim)
        terms: dict[str, float] = {}
        samples = 0
        for micro in range(loop.grad_accum):
            batch: TrainBatch = next(self.loaders[mode])
            self.consumed[mode] += 1
            batch = batch.to(self.device)
            sync = micro == loop.grad_accum - 1 or not context.distributed
            with (nullcontext() if sync else self.net.no_sync()), self.autocast(), fast_knn(loop.fast_knn):
                output = (self.net(batch.inputs, class_names=list(self.names[mode])) if self.open_vocabulary
                          else self.net(batch.inputs))
                losses = self.criteria[mode](output, batch.targets, batch.seeds)
            self.scaler.scale(losses.loss / loop.grad_accum).backward()
            samples += len(batch.seeds) * context.world_size
            for key, value in losses.terms.items():
                terms[key] = terms.get(key, 0.0) + value / loop.grad_accum
        if not math.isfinite(terms["loss"]):
            raise RuntimeError(f"step {self.step}: loss is {terms['loss']} (training diverged; lower optim.lr "
                               "or resume from an earlier checkpoint)")
        self.scaler.unscale_(optimizer)
        params = [p for group in optimizer.param_groups for p in group["params"]]
        clip = self.config.optim.grad_clip_norm
        grad_norm = torch.nn.utils.clip_grad_norm_(params, clip if clip > 0 else float("inf"))
        self.scaler.step(optimizer)
        self.scaler.update()
        optimizer.zero_grad(set_to_none=True)
        return StepResult(mode=mode, lr=lr, grad_norm=float(grad_norm), terms=terms, samples=samples)


def default_hooks(trainer: Trainer, *, show_progress: bool = True) -> list[HookBase]:
    """The hooks of a run, in order: time budget, logging, the weight average (with
    ``train.ema_decay``), checkpoints, validation."""
    average = [WeightAverageHook(trainer.loop.ema_decay)] if trainer.loop.ema_decay > 0 else []
    return [TimeBudgetHook(), LoggingHook(show_progress), *average, CheckpointHook(), validation_hook(trainer)]


def validation_hook(trainer: Trainer) -> ValidationHook:
    """The validation passes a run's config asks for: 3D on the validation scenes, 2D on
    ``data.coco_val`` or frames of those scenes (``data.val_2d``; default: when training in 2D)."""
    cfg, classes, context = trainer.config, trainer.classes, trainer.context
    validate_3d = validate_2d_pass = None
    if trainer.val_folders:
        def validate_3d(t: Trainer) -> dict[str, float]:
            return validate(t.model, t.val_folders, classes, cfg, t.device, t.autocast, context,
                            class_names=classes.names if t.open_vocabulary else None,
                            holdout=cfg.data.holdout_classes)
    run_2d = cfg.data.val_2d if cfg.data.val_2d is not None else "2d" in trainer.loaders
    val_2d_set = (_validation_2d_set(cfg, classes, trainer.val_folders, trainer.open_vocabulary)
                  if trainer.loop.validate and run_2d else None)
    if val_2d_set is not None:
        def validate_2d_pass(t: Trainer) -> dict[str, float]:
            return validate_2d(t.model, val_2d_set.gt, val_2d_set.images, val_2d_set.category_ids, t.device,
                               t.autocast, context, class_names=val_2d_set.class_names,
                               ignore_classes=val_2d_set.ignore_classes)
    return ValidationHook(validate_3d, validate_2d_pass)


def _changed_keys(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two config dicts."""
    if isinstance(old, dict) and isinstance(new, dict):
        keys = sorted(set(old) | set(new))
        return [k for key in keys for k in _changed_keys(old.get(key), new.get(key), f"{prefix}{key}.")]
    return [] if old == new else [prefix.rstrip(".")]


def dataclass_like(value: Any) -> bool:
    return dataclasses.is_dataclass(value) and not isinstance(value, type)


@dataclass
class Validation2DSet:
    """A 2D validation set: COCO ground truth, its images (or loaders), the COCO category of
    each model class, the prompt (open vocabulary) and the classes never scored as instances."""

    gt: dict
    images: list[Any]
    category_ids: list[int]
    class_names: tuple[str, ...] | None
    ignore_classes: tuple[int, ...]


def _validation_2d_set(config: ExperimentConfig, classes: ClassList, val_folders: list[Path],
                       open_vocabulary: bool) -> Validation2DSet | None:
    """``data.coco_val`` or, without it, frames of the validation scenes (None when neither)."""
    stuff = classes.stuff_classes
    if not config.data.coco_val:
        if not val_folders:
            return None
        gt, images = scene_frames_as_coco(val_folders, classes, config, config.data.val_2d_frames)
        return Validation2DSet(gt, images, list(classes.ids), classes.names if open_vocabulary else None, stuff)
    import json

    from odinseg.data.coco import CocoInstances

    dataset = CocoInstances(config.data.coco_val)
    gt = json.loads(Path(config.data.coco_val).read_text())
    gt["images"] = dataset.images  # CocoInstances' order (by id)
    images = [lambda index=index: dataset[index][0] for index in range(len(dataset))]
    categories = category_pairs(gt["categories"])
    if open_vocabulary:  # the validation set's own label space
        return Validation2DSet(gt, images, [cid for cid, _ in categories], tuple(name for _, name in categories), ())
    unknown = [f"{name} ({cid})" for cid, name in categories if cid not in classes.ids]
    if unknown:
        raise InputError(f"data.coco_val: categories {unknown[:5]} are not in class list {classes.name!r}")
    return Validation2DSet(gt, images, list(classes.ids), None, stuff)


def _validation_folders(config: ExperimentConfig) -> list[Path]:
    if not has_split(config.data.root, config.data.val_split):
        return []
    folders = list_scenes(config.data.root, config.data.val_split)
    return folders[: config.data.val_max_scenes] if config.data.val_max_scenes else folders

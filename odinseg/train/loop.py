"""The training loop: data, forward/backward, optimisation, logging, checkpoints, validation.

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
    has_split,
    list_scenes,
    repeat_factors,
    repeated_scenes,
    scene_classes,
    seen_classes,
)
from odinseg.train.distributed import (
    DistributedContext,
    GlobalBatchSampler,
    all_reduce_sum,
    barrier,
    derive_seed,
    init_distributed,
    shutdown_distributed,
    wrap_model,
)
from odinseg.train.ema import WeightAverage
from odinseg.train.experiment import ExperimentConfig, build_model_config, resolved
from odinseg.train.optim import build_optimizer, load_optimizer_state, lr_factor, set_learning_rate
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


def initialise_from(model: torch.nn.Module, path: str | Path) -> int:
    """Copy the weights of a checkpoint folder or ``.safetensors`` file whose names and shapes
    match ``model`` (e.g. 2D-pretrained weights into a model with new 3D layers); returns how
    many tensors were copied. Nothing matching is an error."""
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
    own = model.state_dict()
    matching = {name: tensor for name, tensor in weights.items()
                if name in own and tuple(tensor.shape) == tuple(own[name].shape)}
    if not matching:
        raise InputError(f"train.init_weights {file}: no tensor matches this model by name and shape")
    skipped = sorted(set(weights) - set(matching))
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
        return _train(config, run_dir, context, resume=resume, build_model=build_model,
                      show_progress=show_progress)
    finally:
        torch.use_deterministic_algorithms(saved[0], warn_only=saved[1])
        torch.set_num_threads(saved[2])
        torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic = saved[3], saved[4]
        shutdown_distributed()


def _train(config: ExperimentConfig, run_dir: Path, context: DistributedContext, *, resume: bool,
           build_model: ModelBuilder, show_progress: bool) -> TrainResult:
    cfg = config
    loop = cfg.train
    if loop.max_steps < 0 or loop.grad_accum < 1:
        raise InputError(f"train.max_steps / train.grad_accum: expected >= 0 / >= 1, "
                         f"got {loop.max_steps} / {loop.grad_accum}")
    if not loop.max_seconds >= 0:
        raise InputError(f"train.max_seconds: expected >= 0 (0: no time limit), got {loop.max_seconds}")
    if not 0.0 <= cfg.data.prob_3d <= 1.0:
        raise InputError(f"config key 'data.prob_3d': expected a probability in [0, 1], got {cfg.data.prob_3d}")
    if not cfg.data.root:
        raise InputError("data root: not set (pass --data DIR or data.root=DIR)")
    _configure_torch(cfg, context)
    device = context.device
    classes = class_list(cfg.data.classes)
    train_folders = list_scenes(cfg.data.root, cfg.data.train_split)
    if cfg.data.repeat_threshold > 0:
        factors = repeat_factors([scene_classes(f, classes, cfg.data.label_column) for f in train_folders],
                                 cfg.data.repeat_threshold)
        train_folders = repeated_scenes(train_folders, factors, derive_seed(loop.seed, _REPEAT_RNG))
        log.info("repeat-factor sampling: %d training scenes as %d (largest factor %.2f)",
                 len(factors), len(train_folders), float(factors.max()))
    val_folders = _validation_folders(cfg) if loop.validate else []

    existing = ckpt.latest_checkpoint(run_dir)
    if existing is not None and not resume:
        raise InputError(f"run folder {run_dir}: already has checkpoints ({existing.name}); "
                         "pass --resume to continue it or choose a new --out")
    seed_everything(derive_seed(loop.seed))  # the same initial weights on every rank
    open_vocabulary = is_open_vocabulary(build_model_config(cfg, len(classes)))
    labels = label_sets(cfg, classes, open_vocabulary)
    model, model_config = build_model(cfg, labels.train_3d)
    datasets: dict[str, Any] = {}
    names = {"3d": labels.train_3d.names, "2d": labels.names_2d}
    if cfg.data.prob_3d > 0:
        datasets["3d"] = SceneDataset(train_folders, labels.train_3d, cfg.data, cfg.augment)
    if cfg.data.prob_3d < 1:
        datasets["2d"] = (CocoImageDataset(cfg.data.coco_train, labels.coco_category_to_class, cfg.augment)
                          if cfg.data.coco_train else ImageDataset(train_folders, labels.train_3d, cfg.data,
                                                                   cfg.augment))
    cfg = resolved(cfg, model_config) if dataclass_like(model_config) else cfg
    model.to(device)
    optimizer = build_optimizer(model, cfg.optim)
    scaler = torch.amp.GradScaler("cuda", enabled=device.type == "cuda" and loop.amp == "fp16")
    autocast = _autocast_factory(loop.amp, device)

    step, consumed = 0, {"3d": 0, "2d": 0}
    clock = TrainingClock()
    checkpoint = ckpt.latest_checkpoint(run_dir) if resume else None
    if checkpoint is None and loop.init_weights:
        loaded_names = initialise_from(model, loop.init_weights)
        log.info("initialised %d tensors from %s", loaded_names, loop.init_weights)
    average = WeightAverage(model, loop.ema_decay) if loop.ema_decay > 0 else None
    if checkpoint is not None:
        loaded = ckpt.load_checkpoint(checkpoint)
        ckpt.check_model_state(checkpoint, loaded.model_state, model)
        # with a weight average the checkpoint's model is the average; the raw weights go apart
        raw_weights = loaded.tensors.get("train_model")
        if average is not None and raw_weights is None:
            raise InputError(f"checkpoint {checkpoint}: written without train.ema_decay; resume it "
                             "with train.ema_decay=0 or start a new run from it (train.init_weights)")
        model.load_state_dict(raw_weights if raw_weights is not None else loaded.model_state)
        if average is not None:
            average.load(loaded.model_state, loaded.state.get("ema_updates", 0))
        try:
            load_optimizer_state(optimizer, loaded.tensors["optimizer"])
        except (ValueError, KeyError) as error:
            raise InputError(f"checkpoint {checkpoint}: optimizer state does not fit this model ({error})") from None
        if loaded.state.get("scaler"):
            scaler.load_state_dict(loaded.state["scaler"])
        if context.world_size == loaded.state.get("world_size", 1):
            set_rng_state(loaded.tensors["rng"], loaded.state["rng"])
        step = loaded.step
        consumed = dict(loaded.state["consumed"])
        clock = TrainingClock(**loaded.state.get("clock", {}))
        changed = _changed_keys(loaded.state.get("config", {}), config_to_dict(cfg))
        if changed:
            log.warning("resuming with a changed config: %s", ", ".join(changed[:10]))
    if context.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        ckpt.remove_partial(run_dir)
        save_config(cfg, run_dir / "config.yaml")
    metrics = MetricsLog(run_dir, enabled=context.is_main, tensorboard=loop.tensorboard)
    if checkpoint is not None:
        metrics.truncate_after(step)
        log.info("resumed from %s at step %d", checkpoint, step)

    net = wrap_model(model, context)
    criteria = {mode: SetCriterion(cfg.loss, len(names[mode]), world_size=context.world_size,
                                   all_reduce=all_reduce_sum if context.distributed else None)
                for mode in datasets}
    validate_2d_run = cfg.data.val_2d if cfg.data.val_2d is not None else "2d" in datasets
    val_2d_set = _validation_2d_set(cfg, classes, val_folders, open_vocabulary) \
        if loop.validate and validate_2d_run else None

    loaders: dict[str, Any] = {}
    batch_sizes = {"3d": cfg.data.batch_size, "2d": cfg.data.batch_size_2d}  # per rank: scenes / images
    for mode, dataset in datasets.items():
        camera_drop = (cfg.data.camera_drop_prob, cfg.data.num_frames) if mode == "3d" else (0.0, 0)
        sampler = GlobalBatchSampler(len(dataset), batch_sizes[mode],
                                     seed=derive_seed(loop.seed, _SAMPLER_3D if mode == "3d" else _SAMPLER_2D),
                                     rank=context.rank, world_size=context.world_size, start=consumed[mode],
                                     camera_drop=camera_drop)
        loaders[mode] = _loader(dataset, sampler, cfg.data.num_workers, loop.seed)

    def save(at_step: int) -> Path | None:
        path = None
        if context.is_main:
            tensors, state = rng_state()
            # the schedule is a pure function of the step (odinseg.train.optim.lr_factor)
            state_json = {"step": at_step, "consumed": consumed, "world_size": context.world_size,
                          "scheduler": {"step": at_step, "lr_factor": lr_factor(at_step, cfg.optim)},
                          "scaler": scaler.state_dict() if scaler.is_enabled() else None,
                          "clock": dataclasses.asdict(clock), "rng": state, "config": config_to_dict(cfg)}
            extra = {}
            model_state = model.state_dict()
            if average is not None:
                extra, model_state = {"train_model": model_state}, average.state_dict(model)
                state_json["ema_updates"] = average.updates
            path = ckpt.save_checkpoint(run_dir, at_step, model_state=model_state,
                                        model_config=config_to_dict(model_config), classes=labels.train_3d.to_json(),
                                        tensors={"optimizer": optimizer.state_dict(), "rng": tensors, **extra},
                                        state=state_json, keep_last=loop.keep_checkpoints)
        barrier()
        return path

    def run_validation(at_step: int) -> dict[str, float]:
        with average.applied(model) if average is not None else nullcontext():
            return validation_pass(at_step)

    def validation_pass(at_step: int) -> dict[str, float]:
        started = time.perf_counter()
        results = validate(model, val_folders, classes, cfg, device, autocast, context,
                           class_names=classes.names if open_vocabulary else None,
                           holdout=cfg.data.holdout_classes) if val_folders else {}
        if val_2d_set is not None:
            results.update(validate_2d(model, val_2d_set.gt, val_2d_set.images, val_2d_set.category_ids,
                                       device, autocast, context, class_names=val_2d_set.class_names,
                                       ignore_classes=val_2d_set.ignore_classes))
        if context.is_main:
            metrics.write({"step": at_step, **results, **clock.record(),
                           "val_seconds": time.perf_counter() - started})
            log.info("step %d validation: %s", at_step,
                     ", ".join(f"{k.removeprefix('val/')} {v:.3f}" for k, v in results.items()))
        return results

    from tqdm import tqdm

    progress = tqdm(total=loop.max_steps, initial=step, desc="train", unit="step", dynamic_ncols=True,
                    disable=not (context.is_main and show_progress))
    model.train()
    last_checkpoint = checkpoint
    last_val: dict[str, float] = {}
    window_start, window_samples = time.perf_counter(), 0

    def out_of_time() -> bool:
        spent = clock.spent(loop.max_seconds, loop.budget_clock)
        if context.distributed and loop.max_seconds > 0:  # every rank stops at the same step
            flag = torch.tensor([float(spent)], device=device)
            all_reduce_sum(flag)
            spent = flag.item() > 0
        return spent

    budget_spent = out_of_time()
    while step < loop.max_steps and not budget_spent:
        clock.start()
        # Everything random in this step derives from (seed, step, rank).
        seed_everything(derive_seed(loop.seed, _STEP_RNG, step, context.rank))
        modality_rng = np.random.default_rng(derive_seed(loop.seed, _MODALITY_RNG, step))
        mode = "3d" if "2d" not in loaders or ("3d" in loaders and modality_rng.random() < cfg.data.prob_3d) else "2d"
        lr = set_learning_rate(optimizer, step, cfg.optim)
        terms: dict[str, float] = {}
        for micro in range(loop.grad_accum):
            batch: TrainBatch = next(loaders[mode])
            consumed[mode] += 1
            batch = batch.to(device)
            sync = micro == loop.grad_accum - 1 or not context.distributed
            with (nullcontext() if sync else net.no_sync()), autocast(), fast_knn(loop.fast_knn):
                output = net(batch.inputs, class_names=list(names[mode])) if open_vocabulary else net(batch.inputs)
                losses = criteria[mode](output, batch.targets, batch.seeds)
            scaler.scale(losses.loss / loop.grad_accum).backward()
            window_samples += len(batch.seeds) * context.world_size
            for key, value in losses.terms.items():
                terms[key] = terms.get(key, 0.0) + value / loop.grad_accum
        if not math.isfinite(terms["loss"]):
            raise RuntimeError(f"step {step}: loss is {terms['loss']} (training diverged; lower optim.lr "
                               "or resume from an earlier checkpoint)")
        scaler.unscale_(optimizer)
        params = [p for group in optimizer.param_groups for p in group["params"]]
        grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.optim.grad_clip_norm if cfg.optim.grad_clip_norm > 0
                                                   else float("inf"))
        scaler.step(optimizer)
        scaler.update()
        optimizer.zero_grad(set_to_none=True)
        if average is not None:
            average.update(model)
        step += 1
        clock.stop()
        budget_spent = out_of_time()
        progress.update(1)

        if step % loop.log_every == 0 or step == loop.max_steps or budget_spent:
            elapsed = max(time.perf_counter() - window_start, 1e-9)
            record = {"step": step, "mode": mode, "lr": lr, "grad_norm": float(grad_norm), **terms,
                      "samples_per_s": window_samples / elapsed, **clock.record(),
                      "samples": {mode: count * batch_sizes[mode] * context.world_size
                                  for mode, count in consumed.items()}}
            if device.type == "cuda":
                record["max_memory_gb"] = torch.cuda.max_memory_allocated(device) / 2**30
            metrics.write(record)
            progress.set_postfix(loss=f"{terms['loss']:.3f}", rate=f"{window_samples / elapsed:.2f}/s")
            window_start, window_samples = time.perf_counter(), 0
        if loop.checkpoint_every > 0 and step % loop.checkpoint_every == 0 and step < loop.max_steps \
                and not budget_spent:
            last_checkpoint = save(step) or last_checkpoint
        if loop.val_every > 0 and step % loop.val_every == 0 and step < loop.max_steps \
                and not budget_spent:
            last_val = run_validation(step)
    progress.close()
    if checkpoint is None or step > checkpoint_step(checkpoint):
        last_checkpoint = save(step) or last_checkpoint
    if val_folders or val_2d_set is not None:
        last_val = run_validation(step)
    if context.is_main:
        plot_curves(metrics.path, run_dir / "curves.png")
    metrics.close()
    return TrainResult(run_dir=run_dir, step=step, last_checkpoint=last_checkpoint, metrics=last_val)


def _changed_keys(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two config dicts."""
    if isinstance(old, dict) and isinstance(new, dict):
        keys = sorted(set(old) | set(new))
        return [k for key in keys for k in _changed_keys(old.get(key), new.get(key), f"{prefix}{key}.")]
    return [] if old == new else [prefix.rstrip(".")]


def checkpoint_step(path: Path) -> int:
    return int(path.name.removeprefix("step_"))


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
    stuff = tuple(i for i, label in enumerate(classes.ids) if label not in classes.instance_ids)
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

"""The training loop's concerns, one small class each, in the spirit of detectron2's ``HookBase``.

:class:`odinseg.train.loop.Trainer` runs::

    hook.before_train(trainer)                   for every hook, in order
    while steps remain and not trainer.stop:
        hook.before_step(trainer)
        trainer.run_step()                       one optimiser step; trainer.step += 1
        hook.after_step(trainer)
    hook.after_train(trainer)

Order matters: :class:`TimeBudgetHook` comes first (it sets ``trainer.stop``, which the
others read), then :class:`LoggingHook`, :class:`CheckpointHook`, :class:`ValidationHook`.
Besides the four calls, a hook may take part in checkpoints and in evaluation:
``on_save(trainer, payload)`` may change what a checkpoint holds (``payload``: a
:class:`CheckpointPayload`), ``on_resume(trainer, loaded)`` reads it back (after the model,
optimiser and step are restored), and ``evaluation_weights(trainer)`` returns the context
manager validation runs in. A weight average (EMA), for example, is one hook: ``after_step``
updates the average, ``on_save`` stores the average as the checkpoint's model (the raw
weights as an extra tensor), ``on_resume`` loads both, ``evaluation_weights`` swaps the
average in; placed before the checkpoint and validation hooks.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from odinseg.config import config_to_dict
from odinseg.train import checkpoint as ckpt
from odinseg.train.distributed import all_reduce_sum, barrier
from odinseg.train.optim import lr_factor

if TYPE_CHECKING:
    from odinseg.train.loop import Trainer

log = logging.getLogger("odinseg.train")


@dataclass
class CheckpointPayload:
    """What a checkpoint holds (``odinseg.train.checkpoint.save_checkpoint``): the model state,
    extra tensors and the JSON state."""

    model_state: dict[str, torch.Tensor]
    tensors: dict[str, Any] = field(default_factory=dict)
    state: dict[str, Any] = field(default_factory=dict)


class HookBase:
    """A concern of the training loop; every method does nothing unless overridden (see the
    module docstring for when each runs)."""

    def before_train(self, trainer: Trainer) -> None:
        pass

    def before_step(self, trainer: Trainer) -> None:
        pass

    def after_step(self, trainer: Trainer) -> None:
        pass

    def after_train(self, trainer: Trainer) -> None:
        pass

    def on_save(self, trainer: Trainer, payload: CheckpointPayload) -> None:
        pass

    def on_resume(self, trainer: Trainer, loaded: ckpt.Checkpoint) -> None:
        pass

    def evaluation_weights(self, trainer: Trainer) -> contextlib.AbstractContextManager:
        return contextlib.nullcontext()


def interim(trainer: Trainer, every: int) -> bool:
    """Whether a periodic action (every ``every`` steps; 0 = never) is due after this step: not
    at the last step nor once the time budget is spent (``after_train`` does those)."""
    return every > 0 and trainer.step % every == 0 and trainer.step < trainer.loop.max_steps and not trainer.stop


class TimeBudgetHook(HookBase):
    """Stops the run once ``train.max_seconds`` of training (``train.budget_clock``) are spent;
    under DDP every rank stops at the same step."""

    def before_train(self, trainer: Trainer) -> None:
        trainer.stop = self.spent(trainer)

    def after_step(self, trainer: Trainer) -> None:
        trainer.stop = self.spent(trainer)

    @staticmethod
    def spent(trainer: Trainer) -> bool:
        loop = trainer.loop
        spent = trainer.clock.spent(loop.max_seconds, loop.budget_clock)
        if trainer.context.distributed and loop.max_seconds > 0:
            flag = torch.tensor([float(spent)], device=trainer.device)
            all_reduce_sum(flag)
            spent = flag.item() > 0
        return spent


class LoggingHook(HookBase):
    """The progress bar and a ``metrics.jsonl`` record every ``train.log_every`` steps, at the
    last step and when the time budget stops the run (rank 0 writes)."""

    def __init__(self, show_progress: bool = True) -> None:
        self.show_progress = show_progress
        self.progress = None
        self.window_start, self.window_samples = 0.0, 0

    def before_train(self, trainer: Trainer) -> None:
        from tqdm import tqdm

        self.progress = tqdm(total=trainer.loop.max_steps, initial=trainer.step, desc="train", unit="step",
                             dynamic_ncols=True, disable=not (trainer.context.is_main and self.show_progress))
        self.window_start, self.window_samples = time.perf_counter(), 0

    def after_step(self, trainer: Trainer) -> None:
        result = trainer.last_step
        self.window_samples += result.samples
        self.progress.update(1)
        if trainer.step % trainer.loop.log_every and trainer.step != trainer.loop.max_steps and not trainer.stop:
            return
        elapsed = max(time.perf_counter() - self.window_start, 1e-9)
        world = trainer.context.world_size
        record = {"step": trainer.step, "mode": result.mode, "lr": result.lr, "grad_norm": result.grad_norm,
                  **result.terms, "samples_per_s": self.window_samples / elapsed, **trainer.clock.record(),
                  "samples": {mode: count * trainer.batch_sizes[mode] * world
                              for mode, count in trainer.consumed.items()}}
        if trainer.device.type == "cuda":
            record["max_memory_gb"] = torch.cuda.max_memory_allocated(trainer.device) / 2**30
        trainer.metrics.write(record)
        self.progress.set_postfix(loss=f"{result.terms['loss']:.3f}", rate=f"{self.window_samples / elapsed:.2f}/s")
        self.window_start, self.window_samples = time.perf_counter(), 0

    def after_train(self, trainer: Trainer) -> None:
        self.progress.close()


class CheckpointHook(HookBase):
    """An atomic checkpoint (``odinseg.train.checkpoint``) every ``train.checkpoint_every``
    steps and at the end (unless the run resumed at its last step and did none)."""

    def after_step(self, trainer: Trainer) -> None:
        if interim(trainer, trainer.loop.checkpoint_every):
            self.save(trainer)

    def after_train(self, trainer: Trainer) -> None:
        resumed = trainer.resumed_from
        if resumed is None or trainer.step > checkpoint_step(resumed):
            self.save(trainer)

    def save(self, trainer: Trainer) -> Path | None:
        """Rank 0 writes the checkpoint of ``trainer.step`` (every rank waits); its path, or None
        on the other ranks."""
        path = None
        if trainer.context.is_main:
            payload = self.payload(trainer)
            for hook in trainer.hooks:
                hook.on_save(trainer, payload)
            path = ckpt.save_checkpoint(trainer.run_dir, trainer.step, model_state=payload.model_state,
                                        model_config=config_to_dict(trainer.model_config),
                                        classes=trainer.labels.train_3d.to_json(), tensors=payload.tensors,
                                        state=payload.state, keep_last=trainer.loop.keep_checkpoints)
            trainer.last_checkpoint = path
        barrier()
        return path

    @staticmethod
    def payload(trainer: Trainer) -> CheckpointPayload:
        from odinseg.train.loop import rng_state

        tensors, rng = rng_state()
        step, scaler = trainer.step, trainer.scaler
        # the schedule is a pure function of the step (odinseg.train.optim.lr_factor)
        state = {"step": step, "consumed": trainer.consumed, "world_size": trainer.context.world_size,
                 "scheduler": {"step": step, "lr_factor": lr_factor(step, trainer.config.optim)},
                 "scaler": scaler.state_dict() if scaler.is_enabled() else None,
                 "clock": dataclasses.asdict(trainer.clock), "rng": rng, "config": config_to_dict(trainer.config)}
        return CheckpointPayload(model_state=trainer.model.state_dict(),
                                 tensors={"optimizer": trainer.optimizer.state_dict(), "rng": tensors}, state=state)


def checkpoint_step(path: Path) -> int:
    return int(path.name.removeprefix("step_"))


class ValidationHook(HookBase):
    """3D (and 2D) validation every ``train.val_every`` steps and at the end; rank 0 writes the
    results to ``metrics.jsonl`` and they become ``trainer.last_val``.

    ``validate_3d(trainer) -> dict`` and ``validate_2d(trainer) -> dict`` run the passes
    (None: that pass is off); see :func:`odinseg.train.loop.validation_hook`."""

    def __init__(self, validate_3d=None, validate_2d=None) -> None:
        self.validate_3d, self.validate_2d = validate_3d, validate_2d

    @property
    def enabled(self) -> bool:
        return self.validate_3d is not None or self.validate_2d is not None

    def after_step(self, trainer: Trainer) -> None:
        if interim(trainer, trainer.loop.val_every):
            self.run(trainer)

    def after_train(self, trainer: Trainer) -> None:
        if self.enabled:
            self.run(trainer)

    def run(self, trainer: Trainer) -> dict[str, float]:
        with contextlib.ExitStack() as stack:
            for hook in trainer.hooks:
                stack.enter_context(hook.evaluation_weights(trainer))
            started = time.perf_counter()
            results = self.validate_3d(trainer) if self.validate_3d is not None else {}
            if self.validate_2d is not None:
                results.update(self.validate_2d(trainer))
        if trainer.context.is_main:
            trainer.metrics.write({"step": trainer.step, **results, **trainer.clock.record(),
                                   "val_seconds": time.perf_counter() - started})
            log.info("step %d validation: %s", trainer.step,
                     ", ".join(f"{k.removeprefix('val/')} {v:.3f}" for k, v in results.items()))
        trainer.last_val = results
        return results

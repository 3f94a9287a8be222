"""Each training hook alone, on a stand-in trainer (no model, no data): when it acts, what it
writes, and how it hands over to the others (``trainer.stop``, ``on_save``, evaluation weights)."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from types import SimpleNamespace

import torch

from odinseg.data.classes import scannet20
from odinseg.train import checkpoint as ckpt
from odinseg.train.distributed import DistributedContext
from odinseg.train.experiment import ExperimentConfig
from odinseg.train.hooks import (
    CheckpointHook,
    HookBase,
    LoggingHook,
    TimeBudgetHook,
    ValidationHook,
)
from odinseg.train.loop import MetricsLog, StepResult, TrainingClock


def stand_in_trainer(tmp_path: Path, **loop) -> SimpleNamespace:
    """What the hooks read of a Trainer: loop config, context, clock, metrics, step state."""
    config = ExperimentConfig()
    for key, value in loop.items():
        setattr(config.train, key, value)
    model = torch.nn.Linear(2, 2)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    return SimpleNamespace(
        config=config, loop=config.train, context=DistributedContext(), device=torch.device("cpu"),
        run_dir=tmp_path, model=model, model_config={"stand_in": True}, optimizer=optimizer,
        scaler=torch.amp.GradScaler("cuda", enabled=False), labels=SimpleNamespace(train_3d=scannet20()),
        clock=TrainingClock(), metrics=MetricsLog(tmp_path, enabled=True, tensorboard=False), hooks=[],
        step=0, consumed={"3d": 0, "2d": 0}, batch_sizes={"3d": 1, "2d": 4}, stop=False, resumed_from=None,
        last_checkpoint=None, last_val={},
        last_step=StepResult(mode="3d", lr=1e-4, grad_norm=0.5, terms={"loss": 1.5}, samples=1))


def steps(trainer, hook: HookBase, count: int) -> None:
    hook.before_train(trainer)
    for _ in range(count):
        trainer.step += 1
        trainer.consumed["3d"] += 1
        hook.after_step(trainer)
    hook.after_train(trainer)


def records(trainer) -> list[dict]:
    return [json.loads(line) for line in trainer.metrics.path.read_text().splitlines()]


def test_time_budget_stops_once_spent(tmp_path):
    trainer = stand_in_trainer(tmp_path, max_seconds=10.0, budget_clock="wall")
    hook = TimeBudgetHook()
    hook.before_train(trainer)
    assert trainer.stop is False
    trainer.clock.wall_seconds = 10.0
    hook.after_step(trainer)
    assert trainer.stop is True
    unlimited = stand_in_trainer(tmp_path, max_seconds=0.0)
    unlimited.clock.wall_seconds = 1e9
    hook.after_step(unlimited)
    assert unlimited.stop is False


def test_logging_writes_every_n_steps_and_the_last(tmp_path):
    trainer = stand_in_trainer(tmp_path, max_steps=5, log_every=2)
    steps(trainer, LoggingHook(show_progress=False), 5)
    logged = records(trainer)
    assert [r["step"] for r in logged] == [2, 4, 5]
    assert logged[-1]["samples"] == {"3d": 5, "2d": 0}
    assert {"mode", "lr", "grad_norm", "loss", "samples_per_s", "train_seconds", "train_cpu_seconds"} <= set(logged[0])


def test_logging_writes_when_the_budget_stops_the_run(tmp_path):
    trainer = stand_in_trainer(tmp_path, max_steps=100, log_every=50)
    hook = LoggingHook(show_progress=False)
    hook.before_train(trainer)
    trainer.step, trainer.stop = 3, True
    hook.after_step(trainer)
    assert [r["step"] for r in records(trainer)] == [3]


def test_checkpoint_every_n_steps_and_at_the_end(tmp_path):
    trainer = stand_in_trainer(tmp_path, max_steps=5, checkpoint_every=2, keep_checkpoints=10)
    steps(trainer, CheckpointHook(), 5)
    assert [step for step, _ in ckpt.list_checkpoints(tmp_path)] == [2, 4, 5]
    assert trainer.last_checkpoint == ckpt.latest_checkpoint(tmp_path)
    loaded = ckpt.load_checkpoint(trainer.last_checkpoint)
    assert loaded.state["consumed"] == {"3d": 5, "2d": 0} and "optimizer" in loaded.tensors


def test_no_final_checkpoint_when_resumed_at_the_last_step(tmp_path):
    trainer = stand_in_trainer(tmp_path, max_steps=4, checkpoint_every=0)
    trainer.step = 4
    trainer.resumed_from = CheckpointHook().save(trainer)
    CheckpointHook().after_train(trainer)
    assert [step for step, _ in ckpt.list_checkpoints(tmp_path)] == [4]


def test_other_hooks_shape_the_checkpoint(tmp_path):
    class AddsATensor(HookBase):
        def on_save(self, trainer, payload):
            payload.tensors["extra"] = torch.ones(1)
            payload.state["extra_updates"] = 7

    trainer = stand_in_trainer(tmp_path, max_steps=1)
    trainer.hooks = [AddsATensor(), CheckpointHook()]
    trainer.step = 1
    path = trainer.hooks[1].save(trainer)
    loaded = ckpt.load_checkpoint(path)
    assert torch.equal(loaded.tensors["extra"], torch.ones(1)) and loaded.state["extra_updates"] == 7


def test_validation_every_n_steps_at_the_end_under_the_hooks_weights(tmp_path):
    entered = []

    class SwapsWeights(HookBase):
        @contextlib.contextmanager
        def evaluation_weights(self, trainer):
            entered.append(trainer.step)
            yield

    calls = []
    trainer = stand_in_trainer(tmp_path, max_steps=5, val_every=2)
    hook = ValidationHook(lambda t: calls.append(("3d", t.step)) or {"val/mAP": 0.25},
                          lambda t: calls.append(("2d", t.step)) or {"val2d/AP": 0.5})
    trainer.hooks = [SwapsWeights(), hook]
    steps(trainer, hook, 5)
    assert calls == [("3d", 2), ("2d", 2), ("3d", 4), ("2d", 4), ("3d", 5), ("2d", 5)]
    assert entered == [2, 4, 5]
    assert trainer.last_val == {"val/mAP": 0.25, "val2d/AP": 0.5}
    assert [(r["step"], r["val/mAP"]) for r in records(trainer)] == [(2, 0.25), (4, 0.25), (5, 0.25)]


def test_no_validation_pass_means_no_final_validation(tmp_path):
    trainer = stand_in_trainer(tmp_path, max_steps=2)
    steps(trainer, ValidationHook(), 2)
    assert trainer.last_val == {} and not trainer.metrics.path.exists()

"""An exponential moving average of the weights (Polyak averaging), the copy that is evaluated.

After every optimiser step ``average = d * average + (1 - d) * weights`` for every
floating-point tensor of the model's state (parameters and BatchNorm statistics), with the
warm-up ``d_t = min(decay, (1 + t) / (10 + t))`` so that the first updates are not pinned to
the starting weights (as timm's ``ModelEmaV3`` and the Mean Teacher papers do). Integer buffers
are copied. The average is kept in float32 whatever the model's dtype.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager

import torch

from odinseg.errors import InputError
from odinseg.train.hooks import HookBase

log = logging.getLogger("odinseg.train")


def check_decay(decay: float) -> float:
    """``decay`` as a float, or the one-line refusal of a value outside (0, 1)."""
    if not 0.0 < decay < 1.0:
        raise InputError(f"train.ema_decay: expected a value in (0, 1) (0 turns it off), got {decay}")
    return float(decay)


class WeightAverage:
    """The running average of ``model``'s state; ``decay`` in (0, 1)."""

    def __init__(self, model: torch.nn.Module, decay: float) -> None:
        self.decay = check_decay(decay)
        self.updates = 0
        self.average = {name: value.detach().clone().float() if value.is_floating_point()
                        else value.detach().clone() for name, value in model.state_dict().items()}

    def current_decay(self) -> float:
        return min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        decay = self.current_decay()
        for name, value in model.state_dict().items():
            average = self.average[name]
            if value.is_floating_point():
                average.mul_(decay).add_(value.detach().to(average), alpha=1.0 - decay)
            else:
                average.copy_(value)
        self.updates += 1

    def state_dict(self, like: torch.nn.Module) -> dict[str, torch.Tensor]:
        """The average in the dtypes of ``like``'s state (what a checkpoint stores)."""
        own = like.state_dict()
        return {name: value.to(own[name].dtype) for name, value in self.average.items()}

    def load(self, state: dict[str, torch.Tensor], updates: int) -> None:
        missing = sorted(set(self.average) - set(state))
        if missing:
            raise InputError(f"weight average: the checkpoint lacks {len(missing)} tensors (e.g. {missing[0]})")
        for name, average in self.average.items():
            average.copy_(state[name])
        self.updates = int(updates)

    @contextmanager
    def applied(self, model: torch.nn.Module) -> Iterator[None]:
        """Run ``model`` with the averaged weights inside the block, its own weights after."""
        own = {name: value.detach().clone() for name, value in model.state_dict().items()}
        model.load_state_dict(self.state_dict(model))
        try:
            yield
        finally:
            model.load_state_dict(own)


class WeightAverageHook(HookBase):
    """The training loop's weight average (``train.ema_decay``): updated after every step, the
    checkpoint's model (the raw weights go in its ``train_model`` tensors, which resume loads
    back into the model), and the weights validation runs with. Placed before the checkpoint
    and validation hooks. A run resumed from a checkpoint without an average gains one,
    started at the resumed weights."""

    def __init__(self, decay: float) -> None:
        self.decay = check_decay(decay)  # refused when the hooks are built, before any step
        self.average: WeightAverage | None = None
        self._resumed: tuple[dict[str, torch.Tensor], int] | None = None

    def on_resume(self, trainer, loaded) -> None:
        # a checkpoint written without an average (no "train_model"): the average starts at
        # the resumed weights with its warm-up from the first update, as a fresh run's does
        if "train_model" in loaded.tensors:
            self._resumed = (loaded.model_state, int(loaded.state.get("ema_updates", 0)))
        else:
            log.info("checkpoint %s has no weight average: it starts at the resumed weights",
                     trainer.resumed_from)

    def before_train(self, trainer) -> None:
        self.average = WeightAverage(trainer.model, self.decay)
        if self._resumed is not None:
            self.average.load(*self._resumed)
            self._resumed = None

    def after_step(self, trainer) -> None:
        self.average.update(trainer.model)

    def on_save(self, trainer, payload) -> None:
        payload.tensors["train_model"] = payload.model_state
        payload.model_state = self.average.state_dict(trainer.model)
        payload.state["ema_updates"] = self.average.updates

    def evaluation_weights(self, trainer):
        return self.average.applied(trainer.model)

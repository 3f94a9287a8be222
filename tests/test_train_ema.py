"""The weight average (odinseg.train.ema) against a float64 recurrence, and in the loop: the
checkpoint's model is the average, resume continues it bit-exactly, and repeat-factor sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _train_fixtures import build_stand_in, write_dataset

from odinseg.data.classes import scannet20
from odinseg.data.splits import list_scenes
from odinseg.errors import InputError
from odinseg.train import checkpoint as ckpt
from odinseg.train.data import repeat_factors, repeated_scenes, scene_classes
from odinseg.train.ema import WeightAverage
from odinseg.train.experiment import load_experiment
from odinseg.train.loop import train

BASE = ["data.num_frames=3", "data.batch_size=2", "data.num_workers=0", "augment.crop_size=32",
        "train.log_every=1", "train.tensorboard=false", "loss.num_points=200", "data.batch_size_2d=2"]


def test_average_follows_the_recurrence_in_float64():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.BatchNorm1d(3))
    average = WeightAverage(model, decay=0.9)
    reference = {k: v.double().clone() for k, v in model.state_dict().items() if v.is_floating_point()}
    for t in range(30):
        with torch.no_grad():
            for p in model.parameters():
                p.add_(torch.randn_like(p))
        model(torch.randn(8, 4))  # moves the BatchNorm statistics and its integer counter
        d = min(0.9, (1 + t) / (10 + t))
        for k, v in model.state_dict().items():
            if v.is_floating_point():
                reference[k] = d * reference[k] + (1 - d) * v.double()
        average.update(model)
    for k, v in average.state_dict(model).items():
        if v.is_floating_point():
            torch.testing.assert_close(v.double(), reference[k], rtol=1e-5, atol=1e-6)
        else:
            assert torch.equal(v, model.state_dict()[k])  # num_batches_tracked is copied
    own = {k: v.clone() for k, v in model.state_dict().items()}
    with average.applied(model):
        assert torch.equal(model[0].weight, average.state_dict(model)["0.weight"])
    assert all(torch.equal(own[k], v) for k, v in model.state_dict().items())


@pytest.mark.parametrize("decay", [0.0, 1.0, -0.5, float("nan")])
def test_bad_decay_is_refused(decay):
    with pytest.raises(InputError, match="train.ema_decay"):
        WeightAverage(torch.nn.Linear(2, 2), decay)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("data"), num_train=2, num_val=1, hw=(24, 32))


def test_checkpoint_holds_the_average_and_resume_is_exact(data, tmp_path):
    overrides = [f"data.root={data}", "train.checkpoint_every=2", "train.keep_checkpoints=5",
                 "train.ema_decay=0.8", "train.validate=false", *BASE]
    straight = train(load_experiment(None, [*overrides, "train.max_steps=4"]), tmp_path / "a",
                     build_model=build_stand_in, show_progress=False)
    loaded = ckpt.load_checkpoint(straight.last_checkpoint)
    raw = loaded.tensors["train_model"]
    assert any(not torch.equal(loaded.model_state[k], raw[k]) for k in raw if raw[k].is_floating_point())
    assert loaded.state["ema_updates"] == 4

    train(load_experiment(None, [*overrides, "train.max_steps=2"]), tmp_path / "b",
          build_model=build_stand_in, show_progress=False)
    resumed = train(load_experiment(None, [*overrides, "train.max_steps=4"]), tmp_path / "b", resume=True,
                    build_model=build_stand_in, show_progress=False)
    again = ckpt.load_checkpoint(resumed.last_checkpoint)
    for name, value in loaded.model_state.items():
        assert torch.equal(value, again.model_state[name]), name
        assert torch.equal(raw[name], again.tensors["train_model"][name]), name


def test_a_run_resumed_without_an_average_gains_one_at_the_resumed_weights(data, tmp_path):
    plain = [f"data.root={data}", "train.checkpoint_every=1", "train.keep_checkpoints=5",
             "train.validate=false", *BASE]
    twin = train(load_experiment(None, [*plain, "train.max_steps=4"]), tmp_path / "plain",
                 build_model=build_stand_in, show_progress=False)
    raw = {step: ckpt.load_checkpoint(twin.run_dir / "checkpoints" / f"step_{step}").model_state
           for step in (2, 3, 4)}
    train(load_experiment(None, [*plain, "train.max_steps=2"]), tmp_path / "gained",
          build_model=build_stand_in, show_progress=False)
    gained = train(load_experiment(None, [*plain, "train.ema_decay=0.8", "train.max_steps=4"]),
                   tmp_path / "gained", resume=True, build_model=build_stand_in, show_progress=False)
    loaded = ckpt.load_checkpoint(gained.last_checkpoint)
    assert loaded.state["ema_updates"] == 2
    assert any(not torch.equal(loaded.model_state[k], v) for k, v in raw[4].items() if v.is_floating_point())
    for name, value in raw[4].items():
        # the average leaves training alone: the raw weights are the plain run's
        assert torch.equal(loaded.tensors["train_model"][name], value), name
        if not value.is_floating_point():
            continue
        # from the step-2 weights, two updates with the warm-up's d_0 = 1/10 and d_1 = 2/11
        expected = raw[2][name].double()
        for t, step in enumerate((3, 4)):
            d = min(0.8, (1 + t) / (10 + t))
            expected = d * expected + (1 - d) * raw[step][name].double()
        torch.testing.assert_close(loaded.model_state[name].double(), expected, rtol=1e-5, atol=1e-6)


def test_repeat_factors_follow_the_lvis_formula():
    # 4 scenes: class 1 in all, class 2 in one (f = 0.25), class 3 in two (f = 0.5)
    sets = [{1, 2}, {1, 3}, {1, 3}, {1}]
    factors = repeat_factors(sets, threshold=0.5)
    expected = [max(1.0, math.sqrt(0.5 / 0.25)), 1.0, 1.0, 1.0]
    np.testing.assert_allclose(factors, expected, rtol=1e-12)
    # a scene without classes keeps 1; class 4 in half the scenes at threshold 1: sqrt(2)
    np.testing.assert_allclose(repeat_factors([set(), {4}], 1.0), [1.0, math.sqrt(2.0)], rtol=1e-12)
    with pytest.raises(InputError, match="repeat_threshold"):
        repeat_factors(sets, 0.0)


def test_repeated_scenes_keep_the_expected_count(tmp_path):
    folders = [tmp_path / f"s{i}" for i in range(2000)]
    factors = np.full(2000, 1.25)
    factors[:1000] = 3.0
    chosen = repeated_scenes(folders, factors, seed=0)
    counts = {f: chosen.count(f) for f in folders[:1000:250]}
    assert set(counts.values()) == {3}  # integer factors repeat exactly
    extra = len(chosen) - 3000 - 1000
    assert abs(extra - 250) < 4 * math.sqrt(1000 * 0.25 * 0.75)  # binomial(1000, 0.25)
    assert chosen == repeated_scenes(folders, factors, seed=0)


def test_scene_classes_read_the_annotation(data):
    classes = scannet20()
    folders = list_scenes(data, "train")
    found = scene_classes(folders[0], classes)
    assert found and found <= set(classes.ids)
    assert found == {5, 7, 3, 2}  # the stand-in floor: chair, table, cabinet regions and the floor

"""The training loop with a stand-in model: run folder, logging, checkpoints, modes, CLI errors."""

from __future__ import annotations

import json
import logging
import sys

import pytest
from _train_fixtures import build_stand_in, write_dataset

from odinseg.cli import main
from odinseg.config import load_config
from odinseg.errors import InputError
from odinseg.train.experiment import ExperimentConfig, load_experiment
from odinseg.train.loop import train

BASE = ["data.num_frames=3", "data.batch_size=2", "data.num_workers=0", "augment.crop_size=32",
        "train.log_every=1", "train.tensorboard=false", "loss.num_points=200", "data.batch_size_2d=2"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("data"), num_train=2, num_val=1, hw=(24, 32))


def test_run_folder_logs_checkpoints_and_validation(data, tmp_path):
    config = load_experiment(None, [f"data.root={data}", "train.max_steps=3", "train.checkpoint_every=2",
                                    "train.keep_checkpoints=1", *BASE])
    run = tmp_path / "run"
    result = train(config, run, build_model=build_stand_in, show_progress=False)
    assert result.step == 3 and result.last_checkpoint == run / "checkpoints" / "step_3"
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["step_3"]  # keep last 1
    saved = load_config(run / "config.yaml", ExperimentConfig)
    assert saved.train.max_steps == 3 and saved.data.root == str(data)
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    train_records = [r for r in records if "loss" in r]
    assert [r["step"] for r in train_records] == [1, 2, 3]
    assert all(r["mode"] == "3d" and r["lr"] > 0 and r["samples_per_s"] > 0 for r in train_records)
    assert {"loss_ce", "loss_mask", "loss_dice", "grad_norm", "num_masks"} <= set(train_records[0])
    val = [r for r in records if "val/mAP" in r]
    assert len(val) == 1 and set(result.metrics) == {"val/mAP", "val/AP50", "val/AP25", "val/mIoU"}
    assert (run / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    with pytest.raises(InputError, match="already has checkpoints"):
        train(config, run, build_model=build_stand_in, show_progress=False)
    again = train(config, run, resume=True, build_model=build_stand_in, show_progress=False)
    assert again.step == 3  # nothing left to do


def test_trains_without_matplotlib(data, tmp_path, monkeypatch, caplog):
    # the base install has no matplotlib: training finishes, curves.png is skipped with one line
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # makes `import matplotlib` raise ImportError
    config = load_experiment(None, [f"data.root={data}", "train.max_steps=2", "train.validate=false",
                                    "train.checkpoint_every=0", *BASE])
    with caplog.at_level(logging.INFO, logger="odinseg.train"):
        result = train(config, tmp_path / "run", build_model=build_stand_in, show_progress=False)
    assert result.step == 2 and (tmp_path / "run" / "checkpoints" / "step_2").is_dir()
    assert not (tmp_path / "run" / "curves.png").exists()
    assert any("curves.png skipped: matplotlib is not installed" in r.getMessage() for r in caplog.records)


def test_joint_2d_and_3d_batches(data, tmp_path):
    config = load_experiment(None, [f"data.root={data}", "train.max_steps=6", "data.prob_3d=0.5",
                                    "train.validate=false", "train.checkpoint_every=0", "train.grad_accum=2",
                                    *BASE])
    train(config, tmp_path / "run", build_model=build_stand_in, show_progress=False)
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert {r["mode"] for r in records} == {"2d", "3d"}
    state = json.loads((tmp_path / "run" / "checkpoints" / "step_6" / "state.json").read_text())
    modes = [r["mode"] for r in records]
    # grad_accum 2: two batches of the step's modality per step
    assert state["consumed"] == {"3d": 2 * modes.count("3d"), "2d": 2 * modes.count("2d")}


@pytest.mark.parametrize("clock", ["cpu", "wall"])
def test_time_budget_stops_and_the_clock_survives_resume(data, tmp_path, clock):
    # a budget below one step's time: exactly one step, then the usual final checkpoint
    budget = ["train.max_seconds=1e-6", f"train.budget_clock={clock}"]
    config = load_experiment(None, [f"data.root={data}", "train.max_steps=50", "train.validate=false",
                                    "train.checkpoint_every=0", *budget, *BASE])
    run = tmp_path / "run"
    assert train(config, run, build_model=build_stand_in, show_progress=False).step == 1
    state = json.loads((run / "checkpoints" / "step_1" / "state.json").read_text())
    assert state["clock"]["wall_seconds"] > 0 and state["clock"]["cpu_seconds"] > 0
    (first,) = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert first["step"] == 1 and first["train_seconds"] == state["clock"]["wall_seconds"]
    assert first["samples"] == {"3d": 2, "2d": 0}  # batch_size 2

    # no budget: resuming continues both the steps and the clock where the checkpoint left them
    more = load_experiment(None, [f"data.root={data}", "train.max_steps=3", "train.validate=false",
                                  "train.checkpoint_every=0", *BASE])
    assert train(more, run, resume=True, build_model=build_stand_in, show_progress=False).step == 3
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3]
    seconds = [r["train_seconds"] for r in records]
    assert seconds == sorted(seconds) and seconds[0] < seconds[1]
    assert records[-1]["samples"] == {"3d": 6, "2d": 0}


def test_cli_errors_are_one_line(data, tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("optim:\n  learning_rate: 1.0\n")
    assert main(["train", "--config", str(bad), "--data", str(data), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("odinseg train: error:") and "unknown config key 'optim.learning_rate'" in err
    assert "\n" not in err
    good = tmp_path / "good.yaml"
    good.write_text("train:\n  max_steps: 1\n")
    assert main(["train", "--config", str(good), "--out", str(tmp_path / "r"), "data.batch_size=two"]) == 2
    assert "config key 'data.batch_size': expected int, got 'two'" in capsys.readouterr().err
    assert main(["train", "--config", str(good), "--out", str(tmp_path / "r")]) == 2
    assert "data root: not set" in capsys.readouterr().err
    assert main(["train", "--config", str(good), "--out", str(tmp_path / "r"), "--data", str(tmp_path / "nope")]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["train", "--config", str(good), "--out", str(tmp_path / "r"), "--data", str(data),
                 "train.max_seconds=-5"]) == 2
    assert "train.max_seconds: expected >= 0" in capsys.readouterr().err
    assert main(["train", "--config", str(good), "--out", str(tmp_path / "r"), "--data", str(data),
                 "train.budget_clock=gpu"]) == 2
    assert "train.budget_clock" in capsys.readouterr().err


def test_shipped_configs_load():
    from pathlib import Path

    from odinseg.train.data import class_list
    from odinseg.train.experiment import build_model_config

    configs = sorted((Path(__file__).parents[1] / "configs").glob("*.yaml"))
    assert {c.stem for c in configs} >= {"odin_tiny_synthetic", "odin_r50_scannet", "odin_swin_b_scannet",
                                          "odin_swin_b_scannet200"}
    for path in configs:
        config = load_experiment(path)
        model = build_model_config(config, len(class_list(config.data.classes)))
        assert model.num_classes == len(class_list(config.data.classes))
    r50 = load_experiment(configs[[c.stem for c in configs].index("odin_r50_scannet")])
    assert (r50.data.num_frames, r50.optim.lr_drops, r50.augment.crop_size) == (25, (32000,), 256)
    with pytest.raises(InputError, match="unknown model preset 'odin_big'"):
        build_model_config(load_experiment(None, ["preset=odin_big"]), 20)
    with pytest.raises(InputError, match="unknown config key 'model.decoder.layerz'"):
        build_model_config(load_experiment(None, ["model.decoder.layerz=3"]), 20)


def test_init_weights_copies_matching_tensors(tmp_path):
    import torch
    from _train_fixtures import StandIn
    from safetensors.torch import save_file

    from odinseg.train.loop import initialise_from

    source = StandIn()
    weights = {k: v for k, v in source.state_dict().items() if not k.startswith("heads.")}
    weights["extra.weight"] = torch.zeros(2)
    save_file(weights, str(tmp_path / "w.safetensors"))
    target = StandIn()
    assert initialise_from(target, tmp_path / "w.safetensors") == len(weights) - 1
    assert torch.equal(target.query_feat.weight, source.query_feat.weight)
    assert not torch.equal(target.heads[0].weight, source.heads[0].weight)
    save_file({"other": torch.zeros(1)}, str(tmp_path / "x.safetensors"))
    with pytest.raises(InputError, match="no tensor matches this model"):
        initialise_from(target, tmp_path / "x.safetensors")
    (tmp_path / "bad.safetensors").write_bytes(b"garbage")
    with pytest.raises(InputError, match="not a readable safetensors file"):
        initialise_from(target, tmp_path / "bad.safetensors")


def test_init_weights_2d_only_leaves_every_3d_layer_at_its_initialisation(tmp_path):
    """A checkpoint with trained 3D layers as a 2D-pretrained start (the ablation grid's "2d"
    variants): every tensor of ``three_d_modules()`` keeps the target's own initialisation,
    every other tensor is the source's."""
    import torch
    from _train_fixtures import StandIn
    from safetensors.torch import save_file
    from test_model_odin import tiny_model

    from odinseg.train.loop import initialise_from

    source, target = tiny_model(seed=1), tiny_model(seed=2)
    save_file({k: v.contiguous() for k, v in source.state_dict().items()}, str(tmp_path / "w.safetensors"))
    before = {k: v.clone() for k, v in target.state_dict().items()}
    three_d = {f"{prefix}.{name}" for prefix, module in target.named_modules()
               if any(module is m for m in target.three_d_modules()) for name in module.state_dict()}
    assert any(n.startswith("backbone_fusion.") for n in three_d)
    assert any(n.startswith("decoder_fusion.") for n in three_d)
    assert any(n.startswith("mask_decoder.pe_layer.") for n in three_d)
    copied = initialise_from(target, tmp_path / "w.safetensors", only_2d=True)
    after = target.state_dict()
    assert copied == len(after) - len(three_d)
    differs = {n for n in after if not torch.equal(before[n], source.state_dict()[n])}
    for name, tensor in after.items():
        expected = before[name] if name in three_d else source.state_dict()[name]
        assert torch.equal(tensor, expected), name
    assert three_d & differs, "the two seeds must differ in the 3D layers for the test to tell"
    with pytest.raises(InputError, match="init_2d_only: StandIn names no 3D modules"):
        initialise_from(StandIn(), tmp_path / "w.safetensors", only_2d=True)

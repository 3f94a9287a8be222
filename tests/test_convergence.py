"""benchmarks/convergence.py: variants, the curves read from the training loop's logs, a real study."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from _benchmark_scripts import load_benchmark

from odinseg.train.experiment import load_experiment

cv = load_benchmark("convergence")


def _args(tmp_path, *extra):
    return cv.parser().parse_args(["--data", str(tmp_path / "data"), "--out", str(tmp_path / "out"), *extra])


@pytest.mark.parametrize("name", sorted(cv.VARIANTS))
def test_every_variant_is_a_valid_config(tmp_path, name):
    args = _args(tmp_path, "--extra-data", str(tmp_path / "more"))
    command = cv.train_command(args, name)
    overrides = command[command.index("--resume") + 1:]
    config = load_experiment(args.config, overrides)
    assert config.train.max_seconds == 1200 and config.train.budget_clock == "cpu"
    assert config.optim.lr_drops == () and config.data.num_workers == 0
    data = command[command.index("--data") + 1]
    assert data == str(tmp_path / ("more" if name == "more_scenes" else "data"))
    init = cv.train_command(args, cv.INIT_RUN)
    assert "train.max_steps=0" in init and init[-1] == "train.max_seconds=0"  # scores the start only


def _write_log(run: Path, records: list[dict]) -> None:
    run.mkdir(parents=True)
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))


def _val(step, cpu, ap50):
    return {"step": step, "val/AP50": ap50, "val/mIoU": 0.2, "val2d/AP50": 0.1, "train_seconds": 2 * cpu,
            "train_cpu_seconds": cpu, "val_seconds": 1.0}


def test_curves_tables_and_figure_from_training_logs(tmp_path):
    out = tmp_path / "out"
    _write_log(out / "init", [_val(0, 0.0, 0.10)])
    train = {"loss": 1.0, "mode": "3d"}
    _write_log(out / "base", [{"step": 10, **train, "samples": {"3d": 20, "2d": 0}, "train_cpu_seconds": 30},
                              _val(10, 30.0, 0.12),
                              {"step": 20, **train, "samples": {"3d": 24, "2d": 64}, "train_cpu_seconds": 61},
                              _val(20, 61.0, 0.13),
                              _val(20, 61.0, 0.14)])  # resumed: the later record of a step wins
    _write_log(out / "lr_1e-3", [_val(10, 20.0, 0.01)])
    args = _args(tmp_path, "--cpu-budget", "60", "--report")
    results = cv.collect(args, ["base", "lr_1e-3", "lr_3e-4"])
    assert set(results) == {"_meta", "base", "lr_1e-3"}  # a variant without a run is left out
    base = results["base"]["curve"]
    assert [p["step"] for p in base] == [0, 10, 20] and [p["val/AP50"] for p in base] == [0.10, 0.12, 0.14]
    assert base[1]["samples_3d"] == 20 and base[2]["images_2d"] == 64 and base[2]["cpu_s"] == 61.0
    assert results["_meta"]["shared_overrides"][0] == "train.init_weights=odinseg/resources/odin_tiny_synthetic"
    lines = cv.table(results).splitlines()
    assert lines[2].startswith("| start (--init) | 0 |") and "| 10.0 |" in lines[2]
    assert lines[3].startswith("| base | 20 | 1.0 | 24 | 64 | 14.0 | 20.0 | 10.0 |")
    assert lines[4].startswith("| lr_1e-3 (stopped) | 10 |")  # 20 of the 60 CPU-seconds
    pytest.importorskip("matplotlib")
    figure = cv.figure(results, tmp_path / "curves.png")
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_arguments_stop_before_anything_runs(tmp_path, capsys):
    data = tmp_path / "data"
    with pytest.raises(SystemExit):
        cv.main(["--data", str(data), "--out", str(tmp_path / "out")])
    assert "expected an odinseg synth folder with splits/val.txt" in capsys.readouterr().err
    (data / "splits").mkdir(parents=True)
    (data / "splits" / "val.txt").write_text("scene0001_00\n")
    with pytest.raises(SystemExit):
        cv.main(["--data", str(data), "--out", str(tmp_path / "out"), "--variants", "more_scenes"])
    assert "more_scenes: expected --extra-data DIR" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cv.main(["--data", str(data), "--out", str(tmp_path / "out"), "--cpu-budget", "0"])
    assert "expected positive numbers" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_a_tiny_study_end_to_end(tmp_path, checkpoint):
    from _train_fixtures import write_dataset

    data = write_dataset(tmp_path / "data", num_train=2, num_val=1, hw=(24, 32))
    (data / "splits").mkdir()
    for split in ("train", "val"):
        (data / "splits" / f"{split}.txt").write_text((data / f"{split}.txt").read_text())
    tiny = ["data.num_frames=2", "data.batch_size=1", "data.batch_size_2d=2", "augment.crop_size=32",
            "loss.num_points=64", "data.val_max_frames=3", "optim.warmup_steps=1"]
    out = tmp_path / "out"
    code = cv.main(["--data", str(data), "--out", str(out), "--init", str(checkpoint), "--variants", "base",
                    "lr_3e-4", "--cpu-budget", "4", "--val-every", "2", "--json", str(tmp_path / "c.json"),
                    "--figure", str(tmp_path / "c.png"), "--set", *tiny])
    assert code == 0
    results = json.loads((tmp_path / "c.json").read_text())
    for name in ("base", "lr_3e-4"):
        curve = results[name]["curve"]
        assert curve[0]["step"] == 0 and curve[-1]["cpu_s"] >= 4  # ran its whole CPU budget
        assert all(isinstance(p["val/mIoU"], float) for p in curve)
    saved = load_experiment(out / "lr_3e-4" / "config.yaml")
    assert saved.optim.lr == 3e-4 and saved.train.budget_clock == "cpu"

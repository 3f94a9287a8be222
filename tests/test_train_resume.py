"""Bit-exact resume on CPU: N steps straight == N/2 steps, kill -9 during a checkpoint write, resume."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _train_fixtures import write_dataset
from safetensors.torch import load_file

CHILD = Path(__file__).parent / "_train_child.py"
COMMON = ["data.num_frames=3", "data.batch_size=2", "data.num_workers=1", "augment.crop_size=32",
          "train.checkpoint_every=2", "train.log_every=1", "train.tensorboard=false", "train.validate=false",
          "loss.num_points=500", "train.seed=5"]
ODIN_SMALL = ["model.decoder.num_queries=8", "model.decoder.layers=2", "model.pixel_decoder.num_layers=1",
              "data.batch_size=1", "data.num_frames=2"]


def child(run: Path, data: Path, model: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(CHILD), str(run), str(data), "4", model, *COMMON, *args],
                          capture_output=True, text=True, timeout=600)


def losses(run: Path) -> list[tuple[int, float]]:
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [(r["step"], r["loss"]) for r in records if "loss" in r]


def check_resume(tmp_path: Path, model: str, extra: list[str]) -> None:
    data = write_dataset(tmp_path / "data", num_train=3, num_val=0, hw=(24, 32))
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    result = child(straight, data, model, *extra)
    assert result.returncode == 0, result.stderr[-2000:]
    result = child(killed, data, model, "--kill-at-checkpoint", "4", *extra)
    assert result.returncode == -9, result.stderr[-2000:]  # SIGKILL
    names = sorted(p.name for p in (killed / "checkpoints").iterdir())
    assert names[0].startswith(".tmp-step_4-") and names[1:] == ["step_2"]  # the partial write and the last good one
    result = child(killed, data, model, "--resume", *extra)
    assert result.returncode == 0, result.stderr[-2000:]
    assert not any(p.name.startswith(".tmp") for p in (killed / "checkpoints").iterdir())

    a = load_file(str(straight / "checkpoints" / "step_4" / "model.safetensors"))
    b = load_file(str(killed / "checkpoints" / "step_4" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    opt_a = torch.load(straight / "checkpoints" / "step_4" / "state.pt", weights_only=True)["optimizer"]
    opt_b = torch.load(killed / "checkpoints" / "step_4" / "state.pt", weights_only=True)["optimizer"]
    assert all(torch.equal(opt_a["state"][i][key], opt_b["state"][i][key])
               for i in opt_a["state"] for key in opt_a["state"][i])
    # the killed run's metrics past its checkpoint were dropped and rewritten identically
    assert losses(killed) == losses(straight) and [s for s, _ in losses(killed)] == list(range(1, 5))


def test_resume_is_bit_exact_after_kill_during_checkpoint(tmp_path):
    check_resume(tmp_path, "stand_in", [])


@pytest.mark.slow
def test_resume_is_bit_exact_with_odin_tiny(tmp_path):
    check_resume(tmp_path, "odin_tiny", ODIN_SMALL)

"""``odinseg segment`` with the deployment and streaming flags (issue 18) on a random odin_tiny:
the extra files appear only when asked, --stream writes a map with persistent ids, and bad
values are one-line errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from odinseg.cli import main

sys.path.insert(0, str(Path(__file__).parent))
from test_inference_cli import one_line_error, scene, write_plain_folder  # noqa: E402, F401


def test_deployment_flags_and_stream(tmp_path, checkpoint, scene, capsys):  # noqa: F811
    folder = write_plain_folder(scene, tmp_path / "scan")
    common = ["--checkpoint", str(checkpoint), "--short-edge", "0", "--min-score", "0"]
    assert main(["segment", str(folder), "--out", str(tmp_path / "plain"), *common]) == 0
    assert not (tmp_path / "plain" / "instances").exists() and not (tmp_path / "plain" / "panoptic.txt").exists()
    out = tmp_path / "deployed"
    assert main(["segment", str(folder), "--out", str(out), *common, "--non-overlapping", "--min-points", "5",
                 "--instance-plys", "--panoptic", "--stream"]) == 0
    printed = capsys.readouterr().out
    assert "keyframes" in printed and "model passes" in printed
    data = json.loads((out / "predictions.json").read_text())
    assert data["version"] == 3
    assert all(item["num_points"] >= 5 for item in data["instances"])
    assert len({item["id"] for item in data["instances"]}) == len(data["instances"])
    plys = list((out / "instances").glob("*.ply"))
    assert len(plys) == len(data["instances"])
    panoptic = np.loadtxt(out / "panoptic.txt", dtype=np.int64)
    assert panoptic.shape == (data["num_points"],)
    assert sum(s["num_points"] for s in data["panoptic"]) == int((panoptic > 0).sum())


def test_bad_deployment_values_are_one_line(tmp_path, checkpoint, scene, capsys, monkeypatch):  # noqa: F811
    folder = write_plain_folder(scene, tmp_path / "scan")
    common = ["--checkpoint", str(checkpoint), "--short-edge", "0"]
    assert main(["segment", str(folder), "--out", str(tmp_path / "a"), *common, "--min-points", "-1"]) != 0
    assert "--min-points" in one_line_error(capsys)
    monkeypatch.setitem(sys.modules, "rerun", None)
    assert main(["segment", str(folder), "--out", str(tmp_path / "b"), *common, "--rerun",
                 str(tmp_path / "x.rrd")]) != 0
    assert "rerun-sdk" in one_line_error(capsys)
    assert not (tmp_path / "b").exists()


def test_rerun_flag_writes_a_recording(tmp_path, checkpoint, scene):  # noqa: F811
    pytest.importorskip("rerun")
    folder = write_plain_folder(scene, tmp_path / "scan")
    rrd = tmp_path / "scan.rrd"
    assert main(["segment", str(folder), "--out", str(tmp_path / "o"), "--checkpoint", str(checkpoint),
                 "--short-edge", "0", "--rerun", str(rrd)]) == 0
    assert rrd.is_file() and rrd.stat().st_size > 1000

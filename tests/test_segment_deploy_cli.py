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


def test_stream_outputs_say_what_they_hold(tmp_path, checkpoint, scene, capsys, monkeypatch):  # noqa: F811
    """--stream: the map's points are named as the targets, no ScanNet files of the map's length,
    instances.ply holds the persistent ids, the summary counts what predictions.json holds after
    --min-points, a --rerun file inside OUT survives the staging, OUT gets the umask's mode."""
    import os

    from plyfile import PlyData

    import odinseg.inference.rerun_export as rerun_export

    recorded = {}

    def fake_write_rerun(result, path, **options):  # rerun-sdk is optional; the path handling is ours
        recorded["instances"] = result.num_instances
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_bytes(b"rrd")
        return Path(path)

    monkeypatch.setattr(rerun_export, "require_rerun", lambda what="rerun": None)
    monkeypatch.setattr(rerun_export, "write_rerun", fake_write_rerun)
    folder = write_plain_folder(scene, tmp_path / "scan")
    out = tmp_path / "streamed"
    old_umask = os.umask(0o022)
    try:
        assert main(["segment", str(folder), "--out", str(out), "--checkpoint", str(checkpoint),
                     "--short-edge", "0", "--min-score", "0", "--min-points", "5", "--stream",
                     "--rerun", str(out / "rec" / "map.rrd")]) == 0
    finally:
        os.umask(old_umask)
    printed = capsys.readouterr().out
    assert (out.stat().st_mode & 0o777) == 0o755
    assert (out / "rec" / "map.rrd").read_bytes() == b"rrd"
    data = json.loads((out / "predictions.json").read_text())
    assert [line for line in printed.splitlines() if line.startswith("targets:")] == [
        f"targets: the stream's map, {data['num_points']} points (2 cm voxels of the keyframes' depth)"]
    assert not (out / "scannet").exists() and "scannet/: not written" in printed
    assert f"({len(data['instances'])} in predictions.json)" in printed
    assert recorded["instances"] == len(data["instances"])
    assert main(["segment", str(folder), "--out", str(tmp_path / "c"), "--checkpoint", str(checkpoint),
                 "--rerun", str(tmp_path / "c")]) != 0
    assert "--rerun: expected a file" in one_line_error(capsys) and not (tmp_path / "c").exists()
    instance_field = PlyData.read(str(out / "instances.ply"))["vertex"]["instance"]
    assert set(np.unique(instance_field).tolist()) <= {0} | {item["id"] for item in data["instances"]}


def test_summary_lists_the_written_ids():
    """The terminal's id column is the id of predictions.json / instances.ply: k + 1, or a
    stream's persistent id."""
    import dataclasses

    import torch
    from test_inference_outputs import random_result

    from odinseg.cli.segment import summarize_scene

    result = random_result()
    result = result.select(torch.argsort(-result.scores, stable=True))  # descending, as results are
    persistent = dataclasses.replace(result, instance_ids=torch.tensor([41, 7, 3, 19, 5, 2]))
    for shown, ids in ((result, list(range(1, 7))), (persistent, [41, 7, 3, 19, 5, 2])):
        rows = [line.split() for line in summarize_scene(shown, 0.0)[2:]]
        assert [int(row[0]) for row in rows] == ids

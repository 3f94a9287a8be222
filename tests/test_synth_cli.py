"""``odinseg synth``: ScanNet layout on disk, round trip through the reader, determinism, flags."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from odinseg.cli import main
from odinseg.cli.synth import add_arguments, config_from_args
from odinseg.data.scannet import read_label_tsv, read_scannet_scene
from odinseg.data.synthetic import generate

TINY = ["--frames", "3", "--height", "48", "--width", "64", "--room-size", "3", "3.5",
        "--objects", "4", "6", "--spacing", "0.05", "--no-progress"]


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "data"
    assert main(["synth", "--out", str(out), "--scenes", "2", "--seed", "4", *TINY]) == 0
    return out


def test_writes_the_scannet_layout(dataset):
    names = ["scene0000_00", "scene0001_00"]
    assert (dataset / "splits" / "train.txt").read_text() == "scene0000_00\n"
    assert (dataset / "splits" / "val.txt").read_text() == "scene0001_00\n"
    tsv = read_label_tsv(dataset / "scannetv2-labels.combined.tsv")
    assert tsv["chair"] == 5 and tsv["shower curtain"] == 28 and len(tsv) == 20
    for name in names:
        folder = dataset / name
        for sub in ("color", "depth", "pose", "label-filt", "instance-filt"):
            assert sorted(p.name for p in (folder / sub).iterdir())[0] in ("0.png", "0.txt")
            assert len(list((folder / sub).iterdir())) == 3
        for suffix in ("_vh_clean_2.ply", "_vh_clean_2.0.010000.segs.json", ".aggregation.json"):
            assert (folder / f"{name}{suffix}").is_file()
        assert (folder / "intrinsic" / "intrinsic_depth.txt").is_file()
        gt_instance = np.loadtxt(dataset / "gt_instance" / f"{name}.txt", dtype=np.int64)
        gt_semantic = np.loadtxt(dataset / "gt_semantic" / f"{name}.txt", dtype=np.int64)
        segments = json.loads((folder / f"{name}_vh_clean_2.0.010000.segs.json").read_text())["segIndices"]
        assert len(gt_instance) == len(gt_semantic) == len(segments)
        labelled = gt_instance > 0
        np.testing.assert_array_equal(gt_instance[labelled] // 1000, gt_semantic[labelled])
    meta = json.loads((dataset / "synth.json").read_text())
    assert meta["seed"] == 4 and meta["config"]["num_frames"] == 3


def test_reading_back_gives_the_generated_tensors(dataset):
    args = argparse.ArgumentParser()
    add_arguments(args)
    config = config_from_args(args.parse_args(["--out", "x", *TINY]))
    expected = generate(1, 4, config).scene
    scene = read_scannet_scene(dataset / "scene0001_00")
    for name in ("rgb", "depth", "intrinsics", "cam_to_world", "semantic", "instance", "points", "colors",
                 "normals", "segments", "semantic_points", "instance_points"):
        np.testing.assert_array_equal(getattr(scene, name).numpy(), getattr(expected, name).numpy(), err_msg=name)
    assert scene.frame_ids == expected.frame_ids == [0, 1, 2]


def test_same_seed_is_byte_identical_for_any_worker_count(dataset, tmp_path):
    again = tmp_path / "again"
    # a process of its own: the multiprocessing resource tracker speaks at interpreter exit
    done = subprocess.run([sys.executable, "-m", "odinseg", "synth", "--out", str(again), "--scenes", "2",
                           "--seed", "4", "--workers", "2", *TINY], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "resource_tracker" not in done.stderr and "leaked" not in done.stderr, done.stderr
    first, second = _files(dataset), _files(again)
    assert first.keys() == second.keys()
    assert all(first[k] == second[k] for k in first)
    other = tmp_path / "other"
    assert main(["synth", "--out", str(other), "--scenes", "1", "--seed", "5", *TINY]) == 0
    assert _files(other)["scene0000_00/depth/0.png"] != first["scene0000_00/depth/0.png"]


def _config(*flags):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return config_from_args(parser.parse_args(["--out", "x", *flags]))


def test_every_flag_reaches_the_configuration():
    default = _config()
    assert (default.num_frames, default.height, default.width, default.frame_stride) == (60, 240, 320, 1)
    assert default.sensor.depth_noise > 0 and default.sensor.pose_drift_m > 0 and not default.layout.ceiling
    assert _config("--no-depth-noise").sensor.depth_noise == 0
    holes = _config("--no-depth-holes").sensor
    assert (holes.grazing_angle_deg, holes.edge_dropout, holes.dropout, holes.depth_range) == (90.0, 0.0, 0.0, None)
    assert holes.depth_noise > 0
    assert _config("--no-color-noise").sensor.color_noise == 0
    exposure = _config("--no-exposure").sensor
    assert exposure.exposure_jitter == exposure.white_balance_jitter == 0
    noise = _config("--no-pose-noise").sensor
    assert noise.pose_noise_m == noise.pose_noise_deg == 0 and noise.pose_drift_m > 0
    drift = _config("--no-pose-drift").sensor
    assert drift.pose_drift_m == drift.pose_drift_deg == 0 and drift.pose_noise_m > 0
    clean = _config("--clean").sensor
    assert clean.depth_noise == clean.color_noise == clean.pose_noise_m == clean.exposure_jitter == 0
    layout = _config("--ceiling", "--no-clutter", "--room-size", "4", "5", "--objects", "9", "12").layout
    assert layout.ceiling and not layout.clutter and layout.room_size == (4.0, 5.0)
    assert (layout.min_objects, layout.max_objects) == (9, 12)
    assert _config("--frame-stride", "3", "--spacing", "0.03").frame_stride == 3


def test_ceiling_clutter_stride_and_jpg_on_disk(tmp_path):
    out = tmp_path / "flags"
    assert main(["synth", "--out", str(out), "--seed", "1", *TINY, "--ceiling", "--no-clutter",
                 "--frame-stride", "4", "--color-format", "jpg", "--clean", "--stats"]) == 0
    folder = out / "scene0000_00"
    assert sorted(p.name for p in (folder / "color").iterdir()) == ["0.jpg", "4.jpg", "8.jpg"]
    assert sorted(p.name for p in (folder / "pose").iterdir()) == ["0.txt", "4.txt", "8.txt"]
    scene = read_scannet_scene(folder)
    assert (scene.depth > 0).all()  # closed room, clean sensor: every pixel has a reading
    stats = json.loads((out / "synth_stats.json").read_text())["scenes"][0]
    assert stats["num_views"] == 3 and stats["segments"]["crossing_points"] == 0.0


@pytest.mark.parametrize("flags, message", [
    (["--frames", "0"], "frames: expected at least 1 frame"),
    (["--height", "-10"], "image size"),
    (["--scenes", "0"], "scenes: expected at least 1"),
    (["--workers", "0"], "workers"),
    (["--spacing", "-1"], "point spacing"),
    (["--room-size", "-3", "4"], "room size"),
    (["--val-fraction", "1.5"], "val fraction"),
])
def test_bad_arguments_give_one_line_errors(tmp_path, capsys, flags, message):
    assert main(["synth", "--out", str(tmp_path / "bad"), *TINY, *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_existing_scene_folders_need_overwrite(dataset, capsys):
    assert main(["synth", "--out", str(dataset), "--scenes", "1", "--seed", "4", *TINY]) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_command_module_is_light():
    import subprocess
    import sys

    code = ("import sys, odinseg.cli.synth; "
            "print([m for m in ('numpy', 'torch', 'scipy') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"

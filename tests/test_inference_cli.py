"""``odinseg segment`` / ``odinseg demo`` end to end with a random odin_tiny checkpoint: every
INPUT kind, the written files, one-line errors, and nothing half-written in OUT."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from plyfile import PlyData

from odinseg.cli import main
from odinseg.data.scannet import write_scannet_scene
from odinseg.data.sens import write_sens

sys.path.insert(0, str(Path(__file__).parent))
from test_inference_api import room_scene  # noqa: E402


@pytest.fixture(scope="module")
def scene():
    return room_scene(num_views=3)


def write_plain_folder(scene, folder: Path, depth_scale: float = 1000.0) -> Path:
    """The plain layout: color/<name>.jpg, depth/<name>.png (uint16), pose/<name>.txt, intrinsics.txt."""
    for sub in ("color", "depth", "pose"):
        (folder / sub).mkdir(parents=True)
    np.savetxt(folder / "intrinsics.txt", scene.intrinsics[0].numpy())
    for v in range(scene.num_views):
        name = f"frame_{v}"
        cv2.imwrite(str(folder / "color" / f"{name}.png"), scene.rgb[v].permute(1, 2, 0).numpy()[..., ::-1])
        cv2.imwrite(str(folder / "depth" / f"{name}.png"),
                    np.round(scene.depth[v].numpy() * depth_scale).astype(np.uint16))
        np.savetxt(folder / "pose" / f"{name}.txt", scene.cam_to_world[v].numpy())
    return folder


def segment(args: list[str], checkpoint: Path) -> int:
    return main(["segment", *args, "--checkpoint", str(checkpoint), "--short-edge", "0", "--min-score", "0"])


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_scannet_folder_writes_every_output(tmp_path, checkpoint, scene, capsys):
    folder = write_scannet_scene(scene, tmp_path / "room")
    out = tmp_path / "out"
    assert segment([str(folder), "--out", str(out)], checkpoint) == 0
    printed = capsys.readouterr().out
    assert f"viewer: {(out / 'viewer.html').resolve()}" in printed
    assert "model input: views at 48x36, native size from the option --short-edge 0\n" in printed
    names = {p.name for p in out.iterdir()}
    assert names == {"instances.ply", "semantic.ply", "predictions.json", "scannet", "overlays", "viewer.html"}
    predictions = json.loads((out / "predictions.json").read_text())
    vertices = PlyData.read(str(out / "instances.ply"))["vertex"]
    assert predictions["num_points"] == vertices.count > 1000 and predictions["num_instances"] == 50
    first = predictions["instances"][0]
    assert {"id", "label", "label_id", "score", "num_points", "box"} <= set(first)
    lines = (out / "scannet" / "instance" / "room.txt").read_text().splitlines()
    assert len(lines) == 50 and lines[0].startswith("pred_mask/room_0.txt ")
    assert len((out / "scannet" / "semantic" / "room.txt").read_text().split()) == vertices.count
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["10.png", "11.png", "12.png"]
    assert not list(tmp_path.glob(".out.*")), "a staging folder was left behind"


def test_plain_folder_depth_scale_and_sens(tmp_path, checkpoint, scene, capsys):
    folder = write_plain_folder(scene, tmp_path / "capture", depth_scale=10000.0)
    out = tmp_path / "wrong"
    assert segment([str(folder), "--out", str(out)], checkpoint) == 2  # 10000 units/m read as mm
    line = one_line_error(capsys)
    assert "frame_0.png" in line and "--depth-scale" in line
    assert not out.exists() and not list(tmp_path.glob(".wrong.*"))
    assert segment([str(folder), "--out", str(out), "--depth-scale", "10000"], checkpoint) == 0
    plain = json.loads((out / "predictions.json").read_text())
    sens = write_sens(scene, tmp_path / "room.sens")
    out_sens = tmp_path / "from_sens"
    assert segment([str(sens), "--out", str(out_sens), "--frames", "2"], checkpoint) == 0
    from_sens = json.loads((out_sens / "predictions.json").read_text())
    assert from_sens["num_views"] == 2 and plain["num_views"] == 3
    assert abs(plain["num_points"] - PlyData.read(str(out / "instances.ply"))["vertex"].count) == 0


def test_image_in_2d_mode(tmp_path, checkpoint, scene, capsys):
    image = tmp_path / "photo.png"
    cv2.imwrite(str(image), scene.rgb[0].permute(1, 2, 0).numpy()[..., ::-1])
    out = tmp_path / "photo_out"
    assert main(["segment", str(image), "--out", str(out), "--checkpoint", str(checkpoint),
                 "--short-edge", "24"]) == 0
    assert "model input: views at 32x24 (from 48x36), short_edge 24 from the option --short-edge 24\n" \
        in capsys.readouterr().out
    assert {p.name for p in out.iterdir()} == {"overlay.png", "instances.png", "semantic.png", "predictions.json"}
    index = cv2.imread(str(out / "instances.png"), cv2.IMREAD_UNCHANGED)
    assert index.shape == (36, 48) and index.dtype == np.uint16
    data = json.loads((out / "predictions.json").read_text())
    assert data["mode"] == "2d" and data["num_instances"] == 50
    assert segment([str(image), "--out", str(tmp_path / "x"), "--mode", "3d"], checkpoint) == 2
    line = one_line_error(capsys)
    assert "photo.png" in line and "--mode 2d" in line
    # --mode 2d on a scene: every frame on its own
    folder = write_scannet_scene(scene, tmp_path / "room")
    assert segment([str(folder), "--out", str(tmp_path / "frames2d"), "--mode", "2d"], checkpoint) == 0
    frames = json.loads((tmp_path / "frames2d" / "predictions.json").read_text())["frames"]
    assert [f["image"] for f in frames] == ["10", "11", "12"]
    assert sorted(p.name for p in (tmp_path / "frames2d" / "overlays").iterdir()) == ["10.png", "11.png", "12.png"]


def test_bad_inputs_are_one_line_and_leave_nothing(tmp_path, checkpoint, scene, capsys, monkeypatch):
    folder = write_plain_folder(scene, tmp_path / "capture")
    (folder / "depth" / "frame_1.png").unlink()
    assert segment([str(folder), "--out", str(tmp_path / "o1")], checkpoint) == 2
    assert "frame_1" in one_line_error(capsys)
    (folder / "depth" / "frame_1.png").write_bytes(b"not a png")
    assert segment([str(folder), "--out", str(tmp_path / "o1")], checkpoint) == 2
    assert "frame_1.png" in one_line_error(capsys)
    assert segment([str(tmp_path / "nowhere"), "--out", str(tmp_path / "o1")], checkpoint) == 2
    assert "nowhere: not found" in one_line_error(capsys)
    assert main(["segment", str(folder), "--out", str(tmp_path / "o1"), "--checkpoint",
                 str(tmp_path / "no_ckpt")]) == 2
    assert "no_ckpt" in one_line_error(capsys)
    empty = write_plain_folder(scene, tmp_path / "empty")
    for png in (empty / "depth").iterdir():
        cv2.imwrite(str(png), np.zeros((36, 48), np.uint16))
    assert segment([str(empty), "--out", str(tmp_path / "o1")], checkpoint) == 2
    assert "no valid depth" in one_line_error(capsys)
    for pose in (empty / "pose").iterdir():
        pose.write_text("nan nan nan nan\n" * 4)
    with pytest.warns(UserWarning, match="non-finite poses"):
        assert segment([str(empty), "--out", str(tmp_path / "o1")], checkpoint) == 2
    assert "no frame with a finite camera pose" in one_line_error(capsys)
    assert not (tmp_path / "o1").exists()
    # OUT not empty: refused unless --overwrite
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("x")
    good = write_scannet_scene(scene, tmp_path / "room")
    assert segment([str(good), "--out", str(busy)], checkpoint) == 2
    assert "--overwrite" in one_line_error(capsys)
    # a failure while writing leaves OUT as it was and no staging folder
    def explode(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr("odinseg.inference.viewer.write_viewer", explode)
    assert segment([str(good), "--out", str(busy), "--overwrite"], checkpoint) == 2
    assert "disk full" in one_line_error(capsys)
    assert [p.name for p in busy.iterdir()] == ["keep.txt"]
    assert not list(tmp_path.glob(".busy.*"))


def test_console_entry_exit_code(tmp_path, checkpoint):
    done = subprocess.run([sys.executable, "-m", "odinseg", "segment", str(tmp_path / "missing.sens"),
                           "--out", str(tmp_path / "o"), "--checkpoint", str(checkpoint)],
                          capture_output=True, text=True)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [f"odinseg segment: error: {tmp_path / 'missing.sens'}: not found"]


def test_console_segment_ends_without_teardown_and_loses_nothing(tmp_path, checkpoint, scene, capsys):
    """As a program, segment ends the process itself (FAST_EXIT, no interpreter teardown):
    exit status 0, every printed line flushed into a pipe, and the same files as main()."""
    folder = write_scannet_scene(scene, tmp_path / "room")
    options = ["--checkpoint", str(checkpoint), "--short-edge", "0", "--min-score", "0"]
    done = subprocess.run([sys.executable, "-m", "odinseg", "segment", str(folder), "--out", str(tmp_path / "cli"),
                           *options], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert main(["segment", str(folder), "--out", str(tmp_path / "api"), *options]) == 0
    printed = capsys.readouterr().out.replace(str(tmp_path / "api"), str(tmp_path / "cli"))
    assert done.stdout.splitlines() == printed.splitlines()  # up to the last line, viewer: ...
    files = sorted(p.relative_to(tmp_path / "api") for p in (tmp_path / "api").rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(tmp_path / "cli") for p in (tmp_path / "cli").rglob("*") if p.is_file())
    for name in ("predictions.json", "instances.ply", "scannet/instance/room.txt", "scannet/semantic/room.txt"):
        assert (tmp_path / "cli" / name).read_bytes() == (tmp_path / "api" / name).read_bytes(), name


@pytest.mark.slow
def test_demo_scores_match_odinseg_eval(tmp_path, checkpoint, capsys):
    out = tmp_path / "demo"
    out.mkdir()
    (out / "metrics.json").write_text("{}")  # a previous demo: replaced without --overwrite
    (out / "old.txt").write_text("x")
    assert main(["demo", "--out", str(out), "--checkpoint", str(checkpoint), "--frames", "4",
                 "--height", "48", "--width", "64", "--scenes", "2"]) == 0
    printed = capsys.readouterr().out
    assert "AP " in printed and "mIoU" in printed and f"viewer: {(out / 'viewer.html').resolve()}" in printed
    assert not (out / "old.txt").exists() and (out / "overlays").is_dir()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["scene_ids"] == ["scene0000_00", "scene0001_00"]
    # the same weights in 2D on the scenes' frames, and intervals over the two scenes
    assert "2D: mask AP" in printed and 0 <= metrics["2d"]["AP50"] <= 1
    assert set(metrics["intervals_95"]) == {"AP", "AP50", "AP25", "mIoU", "2d_AP50"}
    for name, bounds in metrics["intervals_95"].items():
        assert bounds[0] is None or bounds[0] <= bounds[1], name
    assert sorted(p.name for p in (out / "ground_truth" / "instance").iterdir()) == \
        ["scene0000_00.txt", "scene0001_00.txt"]
    result = tmp_path / "eval.json"
    assert main(["eval", "--task", "instance", "--benchmark", "scannet", "--pred", str(out / "scannet" / "instance"),
                 "--gt", str(out / "ground_truth" / "instance"), "--json", str(result)]) == 0
    evaluated = json.loads(result.read_text())
    for key in ("all_ap", "all_ap_50%", "all_ap_25%"):
        assert evaluated[key] == metrics["instance"][key]

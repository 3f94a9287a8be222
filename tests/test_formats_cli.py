"""``odinseg segment`` on capture formats: --intrinsics, --reader-option, the floor report and
--align-up, and one-line errors for bad captures (random odin_tiny checkpoint)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from odinseg.cli import main
from odinseg.geometry.cameras import Y_UP_TO_Z_UP

sys.path.insert(0, str(Path(__file__).parent))
import capture_writers as cw  # noqa: E402
from test_inference_cli import one_line_error  # noqa: E402


@pytest.fixture(scope="module")
def room() -> cw.Room:
    return cw.make_room(num_views=3, hw=(24, 32))


def segment(args: list[str], checkpoint: Path) -> int:
    return main(["segment", *args, "--checkpoint", str(checkpoint), "--short-edge", "0", "--min-score", "0"])


def test_tum_with_intrinsics_and_floor_report(tmp_path, checkpoint, room, capsys):
    folder = cw.tum_capture(room, tmp_path / "my_tum_sequence")
    out = tmp_path / "out"
    assert segment([str(folder), "--out", str(out)], checkpoint) == 2
    assert "--intrinsics" in one_line_error(capsys)
    K = room.K
    intrinsics = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
    assert segment([str(folder), "--out", str(out), "--intrinsics", intrinsics], checkpoint) == 0
    printed = capsys.readouterr().out
    assert "floor plane: up (+0.000, +0.000, +1.000), 0.0 deg from +z" in printed
    assert json.loads((out / "predictions.json").read_text())["num_views"] == 3
    assert not (out / "alignment.json").exists()
    assert main(["segment", str(folder), "--out", str(out), "--intrinsics", "1,2,3"]) == 2
    assert "--intrinsics: expected four numbers fx,fy,cx,cy" in one_line_error(capsys)
    lines = (folder / "groundtruth.txt").read_text().splitlines()
    lines[3] = " ".join(lines[3].split()[:7] + ["0.5"])  # qw 0.5 with qx..qz ~ 0: not unit
    (folder / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    assert segment([str(folder), "--out", str(tmp_path / "q"), "--intrinsics", intrinsics], checkpoint) == 2
    assert "groundtruth.txt: quaternion 0 has norm" in one_line_error(capsys)


def test_align_up_on_a_y_up_capture(tmp_path, checkpoint, room, capsys):
    y_up = cw.Room(room.depth, room.K, np.linalg.inv(Y_UP_TO_Z_UP) @ room.poses, room.rgb)
    folder = cw.write_nerfstudio(y_up, tmp_path / "polycam")
    out = tmp_path / "aligned"
    assert segment([str(folder), "--out", str(out), "--align-up"], checkpoint) == 0
    printed = capsys.readouterr().out
    assert "90.0 deg from +z" in printed and "aligned: the model runs with the floor normal as +z" in printed
    predictions = json.loads((out / "predictions.json").read_text())
    frame = predictions["frame"]
    T = np.array(frame["transform"])
    assert frame["aligned"] and frame["floor"]["confident"]
    np.testing.assert_allclose(T[:3, :3] @ [0, 1.0, 0], [0, 0, 1.0], atol=1e-3)  # y-up -> z-up
    np.testing.assert_allclose(frame["up"], [0, 1.0, 0], atol=1e-3)
    assert abs(T[2, 3]) < 2e-3  # the room's floor was at height 0
    # the outputs stay in the capture's y-up frame: nothing below the floor along y
    boxes = [instance["box"] for instance in predictions["instances"]]
    assert min(box["min"][1] for box in boxes) > -0.01
    assert not (out / "alignment.json").exists()


def test_reader_options_and_bad_captures(tmp_path, checkpoint, room, capsys):
    pytest.importorskip("rosbags")
    bag = cw.ros_capture(room, tmp_path / "late.bag", ros=1, depth_offset=0.05)
    assert segment([str(bag), "--out", str(tmp_path / "o")], checkpoint) == 2
    assert "late.bag /camera/color/image_raw: no colour stamp within 20 ms" in one_line_error(capsys)
    assert segment([str(bag), "--out", str(tmp_path / "o"), "--reader-option", "max_sync_ms=60"], checkpoint) == 0
    capsys.readouterr()
    empty = cw.ros_capture(room, tmp_path / "nopose.bag", ros=1, empty_pose_topic=True)
    assert segment([str(empty), "--out", str(tmp_path / "o2")], checkpoint) == 2
    assert "/slam/camera_pose: pose topic has no messages" in one_line_error(capsys)
    assert segment([str(empty), "--out", str(tmp_path / "o2"), "--reader-option", "bogus=1"], checkpoint) == 2
    assert "bogus: not an option of the rosbag reader" in one_line_error(capsys)
    folder = cw.write_nerfstudio(room, tmp_path / "ns")
    cw.write_png(folder / "depth" / "frame_00002.png", np.full((10, 10), 1000, np.uint16))
    assert segment([str(folder), "--out", str(tmp_path / "o3")], checkpoint) == 2
    assert "frame_00002.png: depth is 10x10 but colour is 32x24" in one_line_error(capsys)
    assert not (tmp_path / "o2").exists() and not (tmp_path / "o3").exists()

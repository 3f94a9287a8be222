"""Bad input to ``odinseg segment``: each case is one line on stderr naming the culprit, a
non-zero exit, and nothing written to OUT (the table of cases in docs/formats.md#bad-input)."""

from __future__ import annotations

import pickle
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from odinseg.cli import main
from odinseg.data.scannet import write_scannet_scene

sys.path.insert(0, str(Path(__file__).parent))
from test_inference_api import room_scene  # noqa: E402
from test_inference_cli import write_plain_folder  # noqa: E402


@pytest.fixture(scope="module")
def scene():
    return room_scene(num_views=2)


def fails(args: list[str], capsys, *, checkpoint: Path | None = None, code: int = 2) -> str:
    """Run segment, expect exit ``code`` with one stderr line and no OUT; return that line."""
    out = Path(args[args.index("--out") + 1])
    extra = ["--checkpoint", str(checkpoint)] if checkpoint is not None else []
    assert main(["segment", *args, *extra]) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert not out.exists() or out.is_file()
    assert not list(out.parent.glob(f".{out.name}.partial-*"))
    return err[0]


def test_frame_files(tmp_path, scene, checkpoint, capsys):
    out = ["--out", str(tmp_path / "out")]
    folder = write_plain_folder(scene, tmp_path / "cut")
    data = (folder / "color" / "frame_1.png").read_bytes()
    (folder / "color" / "frame_1.png").write_bytes(data[: len(data) // 3])
    line = fails([str(folder), *out], capsys, checkpoint=checkpoint)
    assert "frame_1.png" in line and "truncated" in line
    # a phone photo rotated by its EXIF orientation does not fit its landscape depth frame
    rotated = write_plain_folder(scene, tmp_path / "rotated")
    image = cv2.imread(str(rotated / "color" / "frame_0.png"))
    cv2.imwrite(str(rotated / "color" / "frame_0.png"), np.ascontiguousarray(np.rot90(image)))
    line = fails([str(rotated), *out], capsys, checkpoint=checkpoint)
    assert "frame_0.png" in line and "aspect ratio" in line
    # float millimetres read as metres: the median check names the file and the option
    floats = write_plain_folder(scene, tmp_path / "floats")
    for png in sorted((floats / "depth").iterdir()):
        np.save(png.with_suffix(".npy"), cv2.imread(str(png), cv2.IMREAD_UNCHANGED).astype(np.float32))
        png.unlink()
    line = fails([str(floats), *out], capsys, checkpoint=checkpoint)
    assert "frame_0.npy" in line and "--depth-scale" in line
    assert main(["segment", str(floats), *out, "--checkpoint", str(checkpoint), "--depth-scale", "1000"]) == 0
    capsys.readouterr()
    # ScanNet layout: frames of mixed sizes, and colour / depth counts that differ
    mixed = write_scannet_scene(scene, tmp_path / "mixed")
    Image.fromarray(np.zeros((20, 30, 3), np.uint8)).save(mixed / "color" / "11.png")
    line = fails([str(mixed), "--out", str(tmp_path / "o2")], capsys, checkpoint=checkpoint)
    assert "11.png" in line and "differs from the first colour frame" in line
    (mixed / "depth" / "11.png").unlink()
    line = fails([str(mixed), "--out", str(tmp_path / "o2")], capsys, checkpoint=checkpoint)
    assert "mismatched frame counts" in line and "[11]" in line


@pytest.mark.parametrize("matrix, message", [(np.diag([2.0, 2.0, 2.0, 1.0]), "singular values [2.0, 2.0, 2.0]"),
                                             (np.array([[1, 0.3, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]),
                                              "not a rigid transform")])
def test_poses_with_scale_or_shear(tmp_path, scene, checkpoint, capsys, matrix, message):
    folder = write_plain_folder(scene, tmp_path / "capture")
    pose = np.loadtxt(folder / "pose" / "frame_1.txt")
    np.savetxt(folder / "pose" / "frame_1.txt", pose @ matrix)
    line = fails([str(folder), "--out", str(tmp_path / "out")], capsys, checkpoint=checkpoint)
    assert "frame_1.txt" in line and message in line


@pytest.mark.parametrize("fx", [0.0, -40.0])
def test_intrinsics_with_bad_focal_length(tmp_path, scene, checkpoint, capsys, fx):
    folder = write_plain_folder(scene, tmp_path / "capture")
    K = np.loadtxt(folder / "intrinsics.txt")
    K[0, 0] = fx
    np.savetxt(folder / "intrinsics.txt", K)
    line = fails([str(folder), "--out", str(tmp_path / "out")], capsys, checkpoint=checkpoint)
    assert "intrinsics.txt" in line and "positive focal lengths" in line
    scannet = write_scannet_scene(scene, tmp_path / "room")
    K4 = np.loadtxt(scannet / "intrinsic" / "intrinsic_depth.txt")
    K4[1, 1] = fx
    np.savetxt(scannet / "intrinsic" / "intrinsic_depth.txt", K4)
    line = fails([str(scannet), "--out", str(tmp_path / "out")], capsys, checkpoint=checkpoint)
    assert "intrinsic_depth.txt" in line and "positive focal lengths" in line


def test_checkpoints_that_are_not_checkpoints(tmp_path, scene, checkpoint, capsys):
    folder = write_scannet_scene(scene, tmp_path / "room")
    out = ["--out", str(tmp_path / "out")]
    marker = tmp_path / "executed"

    class Touch:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    (tmp_path / "model.pt").write_bytes(pickle.dumps(Touch()))
    line = fails([str(folder), *out, "--checkpoint", str(tmp_path / "model.pt")], capsys)
    assert "model.pt: not a checkpoint folder" in line
    truncated = tmp_path / "truncated"
    truncated.mkdir()
    for name in ("config.yaml", "classes.json"):
        (truncated / name).write_bytes((checkpoint / name).read_bytes())
    weights = (checkpoint / "model.safetensors").read_bytes()
    (truncated / "model.safetensors").write_bytes(weights[: len(weights) // 2])
    line = fails([str(folder), *out, "--checkpoint", str(truncated)], capsys)
    assert "truncated/model.safetensors: unreadable safetensors file" in line
    (truncated / "model.safetensors").write_bytes(pickle.dumps(Touch()))  # a pickle under that name
    line = fails([str(folder), *out, "--checkpoint", str(truncated)], capsys)
    assert "unreadable safetensors file" in line
    (truncated / "config.yaml").unlink()
    line = fails([str(folder), *out, "--checkpoint", str(truncated)], capsys)
    assert "truncated/config.yaml: not found" in line
    assert not marker.exists()  # nothing was unpickled


def test_classes_on_a_closed_head_fail_before_reading(tmp_path, scene, checkpoint, capsys, monkeypatch):
    folder = write_scannet_scene(scene, tmp_path / "room")

    def must_not_read(*args, **kwargs):
        raise AssertionError("the input was read before --classes was checked")

    monkeypatch.setattr("odinseg.data.formats.read_scene", must_not_read)
    line = fails([str(folder), "--out", str(tmp_path / "out"), "--classes", "chair,lamp"], capsys,
                 checkpoint=checkpoint)
    assert "--classes" in line and "closed-vocabulary" in line


def test_out_is_a_file_and_ctrl_c(tmp_path, scene, checkpoint, capsys, monkeypatch):
    folder = write_scannet_scene(scene, tmp_path / "room")
    (tmp_path / "taken.txt").write_text("mine")
    line = fails([str(folder), "--out", str(tmp_path / "taken.txt")], capsys, checkpoint=checkpoint)
    assert "taken.txt: exists and is not a folder" in line
    assert (tmp_path / "taken.txt").read_text() == "mine"

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("odinseg.inference.viewer.write_viewer", interrupt)
    assert fails([str(folder), "--out", str(tmp_path / "out")], capsys, checkpoint=checkpoint,
                 code=130) == "odinseg: interrupted"
    assert not (tmp_path / "out").exists()  # nothing half-written


def test_an_unexpected_library_error_is_one_line(tmp_path, scene, checkpoint, capsys, monkeypatch):
    folder = write_scannet_scene(scene, tmp_path / "room")

    def opencv_fails(*args, **kwargs):
        raise cv2.error("OpenCV(5.1.0) :-1: error: (-5:Bad argument) in function 'drawContours'\n"
                        "> Overload resolution failed:\n>  - Layout of the output array image is incompatible")

    monkeypatch.setattr("odinseg.inference.overlay.draw_instances", opencv_fails)
    line = fails([str(folder), "--out", str(tmp_path / "out")], capsys, checkpoint=checkpoint, code=1)
    assert line.startswith("odinseg segment: internal error: error: OpenCV(5.1.0)")
    assert line.endswith("(rerun with --debug for the traceback, and please report it)")

"""Issue 26, items 3-8: the rough edges a first real scan hits.

2D mode on a folder needs only colour; one point count per instance (terminal = PLY =
viewer); frame names keep their zeros; 2D ids in score order; PGM / PPM / 16-bit TIFF depth;
camera conversions return the type they were given."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from plyfile import PlyData
from scipy.spatial.transform import Rotation

from odinseg.cli import main
from odinseg.data.formats import read_color_frames, read_scene
from odinseg.data.images import read_depth_image
from odinseg.errors import InputError
from odinseg.geometry import cameras

sys.path.insert(0, str(Path(__file__).parent))
from test_inference_api import room_scene  # noqa: E402


@pytest.fixture(scope="module")
def scene():
    return room_scene(num_views=3)


def write_plain(scene, folder: Path, names, *, depth_suffix=".png", pose=True, intrinsics=True) -> Path:
    for sub in ("color", "depth", "pose"):
        (folder / sub).mkdir(parents=True)
    if intrinsics:
        np.savetxt(folder / "intrinsics.txt", scene.intrinsics[0].numpy())
    for v, name in enumerate(names):
        cv2.imwrite(str(folder / "color" / f"{name}.png"), scene.rgb[v].permute(1, 2, 0).numpy()[..., ::-1])
        mm = np.round(scene.depth[v].numpy() * 1000).astype(np.uint16)
        if depth_suffix == ".ppm":
            cv2.imwrite(str(folder / "depth" / f"{name}.ppm"), np.stack([mm] * 3, -1))
        else:
            cv2.imwrite(str(folder / "depth" / f"{name}{depth_suffix}"), mm)
        if pose:
            np.savetxt(folder / "pose" / f"{name}.txt", scene.cam_to_world[v].numpy())
    if not pose:
        (folder / "pose").rmdir()
    return folder


def segment(args, checkpoint) -> int:
    return main(["segment", *args, "--checkpoint", str(checkpoint), "--short-edge", "0", "--min-score", "0"])


# ------------------------------------------------------------------ 3: 2D mode needs colour only


def test_2d_on_a_plain_folder_without_pose_depth_or_intrinsics(tmp_path, scene, checkpoint, capsys):
    folder = write_plain(scene, tmp_path / "cap", ["00000", "00001", "00002"], pose=False, intrinsics=False)
    for file in (folder / "depth").iterdir():
        file.unlink()
    frames = read_color_frames(folder)
    assert [name for name, _ in frames] == ["00000", "00001", "00002"]
    for v, (_, rgb) in enumerate(frames):
        assert np.array_equal(rgb, scene.rgb[v].permute(1, 2, 0).numpy())
    assert [n for n, _ in read_color_frames(folder, frame_stride=2)] == ["00000", "00002"]
    assert [n for n, _ in read_color_frames(folder, max_frames=1)] == ["00000"]
    out = tmp_path / "out"
    assert segment([str(folder), "--out", str(out), "--mode", "2d"], checkpoint) == 0
    # 5: the overlays keep the frames' zeros
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["00000.png", "00001.png", "00002.png"]
    data = json.loads((out / "predictions.json").read_text())
    assert [f["image"] for f in data["frames"]] == ["00000", "00001", "00002"]
    # 3D mode still needs the poses, and says so naming the folder
    capsys.readouterr()
    assert segment([str(folder), "--out", str(tmp_path / "x")], checkpoint) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(folder) in err


def test_2d_on_a_tum_folder_without_groundtruth(tmp_path, scene):
    folder = tmp_path / "rgbd_dataset_freiburg1_desk"
    (folder / "rgb").mkdir(parents=True)
    lines = ["# color images", "# timestamp filename"]
    for v, stamp in enumerate(["1305031102.175304", "1305031102.211214", "1305031102.243211"]):
        cv2.imwrite(str(folder / "rgb" / f"{stamp}.png"), scene.rgb[v].permute(1, 2, 0).numpy()[..., ::-1])
        lines.append(f"{stamp} rgb/{stamp}.png")
    (folder / "rgb.txt").write_text("\n".join(lines[:2] + lines[:1:-1]) + "\n")  # listed out of order
    (folder / "depth.txt").write_text("# no depth\n")
    frames = read_color_frames(folder)
    assert [n for n, _ in frames] == ["1305031102.175304", "1305031102.211214", "1305031102.243211"]
    assert np.array_equal(frames[1][1], scene.rgb[1].permute(1, 2, 0).numpy())
    (folder / "rgb" / "1305031102.211214.png").unlink()
    with pytest.raises(InputError, match=r"1305031102\.211214\.png: colour frame not found"):
        read_color_frames(folder)


def test_3d_frame_names_keep_zeros_in_overlays(tmp_path, scene, checkpoint):
    folder = write_plain(scene, tmp_path / "cap", ["00007", "00010", "00100"])
    read = read_scene(folder)
    assert read.frame_names == ["00007", "00010", "00100"] and read.frame_ids == [7, 10, 100]
    assert read.select_views([2, 0]).frame_names == ["00100", "00007"]
    out = tmp_path / "out"
    assert segment([str(folder), "--out", str(out)], checkpoint) == 0
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["00007.png", "00010.png", "00100.png"]


# ------------------------------------------------------------------ 4: one point count


def test_terminal_ply_and_viewer_show_one_labelled_count(tmp_path, scene, checkpoint, capsys):
    from odinseg.inference.viewer import viewer_data

    folder = write_plain(scene, tmp_path / "cap", ["0", "1", "2"])
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["segment", str(folder), "--out", str(out), "--checkpoint", str(checkpoint),
                 "--short-edge", "0", "--min-score", "0"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert any("points (each point to its best instance, as in instances.ply and the viewer)" in line
               for line in printed)
    rows = [line.split() for line in printed if line.strip().endswith(" points") and line.split()[0].isdigit()]
    assert len(rows) == 10
    instance = PlyData.read(str(out / "instances.ply"))["vertex"]["instance"]
    ply_counts = np.bincount(np.asarray(instance), minlength=60)
    for row in rows:  # "k label score N points": N is the PLY's count of instance k
        assert int(row[-2]) == ply_counts[int(row[0])], row
    # the viewer's legend counts every point, not only the (subsampled) drawn ones
    from odinseg import load_model

    result = load_model(checkpoint, short_edge=None).segment_scene(read_scene(folder))
    full = result.assigned_counts()
    data = viewer_data(result, max_points=500)
    assert data["num_shown"] == 500 < result.num_points
    legend = {entry["id"]: entry["points"] for entry in data["instances"]}
    assert legend == {k + 1: int(c) for k, c in enumerate(full.tolist()) if c > 0}
    assert int(full.sum()) == int((result.point_instance() >= 0).sum())
    assert (full <= result.masks.sum(1)).all()  # the mask count (predictions.json) is the larger


# ------------------------------------------------------------------ 6: 2D ids in score order


def test_2d_ids_in_score_order(segmenter, scene):
    result = segmenter.segment_image(scene.rgb[0])
    scores = result.scores
    assert result.num_instances > 1
    assert torch.equal(scores, torch.sort(scores, descending=True, stable=True).values)


@pytest.fixture(scope="module")
def segmenter(checkpoint):
    from odinseg import load_model

    return load_model(checkpoint, short_edge=None)


# ------------------------------------------------------------------ 7: PGM / PPM / TIFF depth


@pytest.mark.parametrize("suffix", [".pgm", ".ppm", ".tiff"])
def test_plain_folder_reads_netpbm_and_tiff_depth(tmp_path, scene, suffix):
    reference = read_scene(write_plain(scene, tmp_path / "png", ["0", "1", "2"]))
    other = read_scene(write_plain(scene, tmp_path / "other", ["0", "1", "2"], depth_suffix=suffix))
    expected = np.round(scene.depth.numpy() * 1000) / 1000
    assert torch.equal(other.depth, reference.depth)
    np.testing.assert_allclose(other.depth.numpy(), expected, atol=1e-6)
    assert (other.depth > 0).any()


def test_depth_pictures_that_hold_no_metres_are_refused(tmp_path):
    grey8 = tmp_path / "d8.pgm"
    cv2.imwrite(str(grey8), np.full((4, 5), 100, np.uint8))
    with pytest.raises(InputError, match=r"d8\.pgm: depth must be a single-channel 16-bit"):
        read_depth_image(grey8)
    colour = tmp_path / "c.ppm"
    array = np.zeros((4, 5, 3), np.uint16)
    array[..., 0] = 1000
    cv2.imwrite(str(colour), array)
    with pytest.raises(InputError, match=r"c\.ppm: a colour PPM is not depth"):
        read_depth_image(colour)
    ppm8 = tmp_path / "c8.ppm"
    cv2.imwrite(str(ppm8), np.zeros((4, 5, 3), np.uint8))
    with pytest.raises(InputError, match=r"c8\.ppm: depth must be a 16-bit image"):
        read_depth_image(ppm8)
    grey16 = tmp_path / "d.ppm"
    cv2.imwrite(str(grey16), np.full((4, 5, 3), 65535, np.uint16))
    assert np.all(read_depth_image(grey16, 1000.0) == np.float32(65.535))


# ------------------------------------------------------------------ 8: same type out


def test_camera_functions_return_the_type_they_were_given():
    rng = np.random.default_rng(0)
    q = Rotation.random(5, random_state=1).as_quat()  # xyzw
    reference = Rotation.from_quat(q).as_matrix()
    out_np = cameras.quaternion_to_matrix(q)
    assert isinstance(out_np, np.ndarray) and out_np.dtype == np.float64
    np.testing.assert_allclose(out_np, reference, atol=1e-12)
    for dtype in (torch.float32, torch.float64):
        out = cameras.quaternion_to_matrix(torch.tensor(q, dtype=dtype))
        assert isinstance(out, torch.Tensor) and out.dtype == dtype
        np.testing.assert_allclose(out.numpy(), reference, atol=1e-6 if dtype == torch.float32 else 1e-12)
    wxyz = cameras.quaternion_xyzw_to_wxyz(torch.tensor(q))
    assert isinstance(wxyz, torch.Tensor) and torch.equal(wxyz, torch.tensor(q[:, [3, 0, 1, 2]]))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = reference[0], rng.normal(size=3)
    inverse = cameras.invert_rigid(torch.tensor(T, dtype=torch.float32))
    assert inverse.dtype == torch.float32
    np.testing.assert_allclose(inverse.numpy(), np.linalg.inv(T), atol=1e-6)
    pose = cameras.pose_from_translation_quaternion(torch.tensor(T[:3, 3]), torch.tensor(q[0]))
    assert isinstance(pose, torch.Tensor)
    np.testing.assert_allclose(pose.numpy(), T, atol=1e-12)
    s = cameras.slerp(torch.tensor(q[0]), torch.tensor(q[1]), torch.tensor([0.0, 1.0]))
    assert isinstance(s, torch.Tensor) and s.shape == (2, 4)
    assert isinstance(cameras.opengl_to_opencv(torch.eye(4)), torch.Tensor)
    assert isinstance(cameras.y_up_to_z_up(np.eye(4)), np.ndarray)
    assert isinstance(cameras.quaternion_to_matrix([0.0, 0.0, 0.0, 1.0]), np.ndarray)  # lists -> numpy
    # errors keep their one-line form, and a tensor that needs grad is refused, not detached
    with pytest.raises(InputError, match="poses.txt: expected quaternions"):
        cameras.quaternion_to_matrix(torch.zeros(3), source="poses.txt")
    with pytest.raises(InputError, match="requires grad"):
        cameras.quaternion_to_matrix(torch.tensor(q, requires_grad=True))


# ------------------------------------------------------------------ 10: the half-pixel rescale


def test_rescaled_intrinsics_follow_pixel_centres_and_are_documented():
    from odinseg.data.scene import resize_intrinsics

    K = np.array([[1450.0, 0, 959.5], [0, 1440.0, 719.5], [0, 0, 1]])  # 1920x1440, ScanNet++ iPhone
    small = resize_intrinsics(K, (1440, 1920), (192, 256))
    s = 256 / 1920
    assert small[0, 0] == pytest.approx(1450 * s) and small[1, 1] == pytest.approx(1440 * s)
    assert small[0, 2] == pytest.approx((959.5 + 0.5) * s - 0.5)  # the centre stays the centre
    assert small[0, 2] == pytest.approx(127.5) and small[1, 2] == pytest.approx(95.5)
    # a point projected with K at colour pixel u lands at (u + 0.5) s - 0.5 with the rescaled K
    point = np.array([0.3, -0.2, 2.0])
    u, v = (K @ point)[:2] / point[2]
    u2, v2 = (small @ point)[:2] / point[2]
    assert (u2, v2) == pytest.approx(((u + 0.5) * s - 0.5, (v + 0.5) * s - 0.5))
    root = Path(__file__).resolve().parents[1]
    assert "c' = (c + 0.5) s - 0.5" in (root / "docs" / "formats.md").read_text()
    for module in ("scannetpp.py", "record3d.py"):
        assert "c' = (c + 0.5) s - 0.5" in (root / "odinseg" / "data" / "formats" / module).read_text()

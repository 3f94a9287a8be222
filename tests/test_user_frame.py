"""``segment`` results in the user's own frame (issue 26) from one pass over the depth (issue 25
item 2): every view is unprojected once per run, the model runs floor-aligned when the floor
estimate is confident, and every output comes back in the input frame. A y-down SLAM-frame copy
of a z-up room must give the z-up room's instances, rotated (analytic: the rotation is a signed
axis permutation, exact in floating point)."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from plyfile import PlyData

import odinseg
from odinseg.cli import main
from odinseg.data.gravity import camera_heading, choose_frame, scene_floor
from odinseg.data.scene import Scene
from odinseg.errors import InputError
from odinseg.geometry import knn
from odinseg.geometry.gravity import CONFIDENT_FLOOR_SUPPORT, FloorEstimate, up_alignment
from odinseg.geometry.sensor_cloud import VOXEL_SIZE, pixel_to_point, sensor_cloud

sys.path.insert(0, str(Path(__file__).parent))
from test_inference_api import room_scene  # noqa: E402
from test_inference_cli import one_line_error, write_plain_folder  # noqa: E402

# z-up -> y-down (TUM / ORB-SLAM style: the floor normal is -y): (x, y, z) -> (x, -z, y)
Z_UP_TO_Y_DOWN = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
# The two inputs reach the re-centred frame with float32 poses rounded apart by an ulp, so cloud
# points agree to 1e-5 m (measured 1.2e-7), and the model, which runs in the same aligned frame
# for both, gives the same instances: scores to 1e-5 (measured 2e-8), masks exactly. Superpoints
# (Felzenszwalb-Huttenlocher on a kNN graph: sorted edge weights, exact ties on the synthetic
# planes) turn such ulps into other segments, so the instance comparison runs without them and
# the default run is held to the same points and >= 99% equal semantics (measured 100% here,
# 99.8% on a synthetic 6-view scene with the shipped model).
POINT_ATOL = 1e-5
SCORE_ATOL = 1e-5
AGREEMENT = 0.999
SEMANTIC_AGREEMENT = 0.99


def segment(args: list[str], checkpoint: Path) -> int:
    return main(["segment", *args, "--checkpoint", str(checkpoint), "--short-edge", "0", "--min-score", "0"])


@pytest.fixture(scope="module")
def segmenter(checkpoint):
    return odinseg.load_model(checkpoint, short_edge=None)


@pytest.fixture(scope="module")
def z_up() -> Scene:
    """The box room, depth in whole millimetres (so a plain-layout folder holds it exactly)."""
    room = room_scene(num_views=4, hw=(36, 48), seed=1)
    return dataclasses.replace(room, depth=torch.round(room.depth * 1000) / 1000)


@pytest.fixture(scope="module")
def y_down(z_up) -> Scene:
    return z_up.transformed(torch.from_numpy(Z_UP_TO_Y_DOWN))


@pytest.fixture(scope="module")
def runs(checkpoint, z_up, y_down):
    strict = odinseg.load_model(checkpoint, short_edge=None, superpoints=False)
    return strict.segment_scene(z_up, align_up=None), strict.segment_scene(y_down, align_up=None)


def test_each_view_is_unprojected_once_and_outputs_are_unchanged(tmp_path, checkpoint, z_up, monkeypatch, capsys):
    from odinseg.geometry import projection

    original = projection.unproject
    calls = []  # (module of the caller, views, stride)

    def counting(depth, intrinsics, cam_to_world, *, stride=1):
        calls.append((sys._getframe(1).f_globals["__name__"], depth.shape[0], depth.shape[1:], stride))
        return original(depth, intrinsics, cam_to_world, stride=stride)

    for module in [m for name, m in sys.modules.items() if name.startswith("odinseg")]:
        for attribute, value in list(vars(module).items()):
            if value is original:
                monkeypatch.setattr(module, attribute, counting)
    folder = write_plain_folder(z_up, tmp_path / "room")
    assert segment([str(folder), "--out", str(tmp_path / "out")], checkpoint) == 0
    printed = capsys.readouterr().out
    outside_model = [c for c in calls if not c[0].startswith("odinseg.model")]
    model = [c for c in calls if c[0].startswith("odinseg.model")]
    # floor, sensor cloud, normals, superpoints and the pixel map: one pass, each view once
    assert sum(c[1] for c in outside_model) == z_up.num_views
    assert {(c[2], c[3]) for c in outside_model} == {(z_up.depth.shape[1:], 1)}
    # the model lifts its own input (the views at the model's size, stride 4) once per pass
    assert sum(c[1] for c in model) == z_up.num_views and {c[3] for c in model} == {4}

    monkeypatch.undo()
    # the floor from that pass is the estimate of the depth maps on their own
    assert scene_floor(z_up).describe() in printed
    # without alignment: the pre-change pipeline (re-centre, sensor cloud, model), exactly
    segmenter = odinseg.load_model(checkpoint, short_edge=None)
    result = segmenter.segment_scene(z_up)
    local, origin = segmenter.recentre(z_up)
    points, _, _ = sensor_cloud(local.depth, local.intrinsics, local.cam_to_world, local.rgb)
    assert torch.equal(result.points, (points.double() + origin).float())
    masks, classes, scores, _ = segmenter._run_pass(segmenter._model_views(segmenter.prepare_targets(local)))
    order = torch.argsort(-scores, stable=True)
    assert torch.equal(result.masks, masks[order]) and torch.equal(result.scores, scores[order])
    # pixel -> point: each pixel's own voxel, against the nearest voxel mean within 5 cm
    nearest = pixel_to_point(local.depth, local.intrinsics, local.cam_to_world, points)
    valid = z_up.depth > 0
    assert (result.pixel_points[valid] >= 0).all()
    assert (result.pixel_points[valid] == nearest[valid]).float().mean() >= AGREEMENT
    xyz, _ = original(local.depth.double(), local.intrinsics.double(), local.cam_to_world.double())
    gap = (xyz[valid] - points.double()[result.pixel_points[valid].long()]).norm(dim=-1)
    assert float(gap.max()) <= VOXEL_SIZE * 3 ** 0.5 / 2 + 1e-6  # within half a voxel diagonal


def pixel_points_in(result, same: torch.Tensor) -> torch.Tensor:
    """result.pixel_points renumbered to the other run's points (its point i is ours same[i])."""
    inverse = torch.empty_like(same)
    inverse[same] = torch.arange(same.numel())
    pixel = result.pixel_points
    return torch.where(pixel >= 0, inverse[pixel.clamp_min(0).long()].int(), -1)


def matching(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """[M] index into b of each point of a (the same point set, up to POINT_ATOL)."""
    distance, index = knn(a, b, 1)
    assert float(distance.max()) < POINT_ATOL
    assert torch.unique(index[:, 0]).numel() == a.shape[0]  # a bijection
    return index[:, 0]


def test_a_y_down_slam_frame_gives_the_z_up_instances_in_its_own_frame(runs):
    up_result, down_result = runs
    R = torch.from_numpy(Z_UP_TO_Y_DOWN[:3, :3]).float()
    for result in (up_result, down_result):
        assert result.frame.aligned and result.frame.floor.confident
    np.testing.assert_allclose(down_result.frame.up, [0, -1.0, 0], atol=1e-6)
    np.testing.assert_allclose(down_result.frame.up, Z_UP_TO_Y_DOWN[:3, :3] @ up_result.frame.up, atol=1e-9)
    np.testing.assert_allclose(down_result.frame.transform, up_result.frame.transform @ np.linalg.inv(Z_UP_TO_Y_DOWN),
                               atol=1e-9)
    # the same points, in each input's own frame
    assert down_result.num_points == up_result.num_points
    same = matching(up_result.points @ R.T, down_result.points)  # up point i is down point same[i]
    assert up_result.num_instances == down_result.num_instances
    assert torch.equal(up_result.label_ids, down_result.label_ids)
    torch.testing.assert_close(up_result.scores, down_result.scores, atol=SCORE_ATOL, rtol=0)
    assert torch.equal(up_result.masks, down_result.masks[:, same])
    assert torch.equal(up_result.semantic, down_result.semantic[same])
    assert torch.equal(pixel_points_in(down_result, same), up_result.pixel_points)
    # boxes stand on the floor normal: the same boxes, rotated; height = extent along up
    up_boxes, down_boxes = up_result.oriented_boxes(), down_result.oriented_boxes()
    shown = ~torch.isnan(up_boxes[:, 0])
    torch.testing.assert_close(down_boxes[shown, :3], up_boxes[shown, :3] @ R.T, atol=1e-4, rtol=0)
    torch.testing.assert_close(down_boxes[shown, 3:], up_boxes[shown, 3:], atol=1e-4, rtol=0)
    torch.testing.assert_close(down_result.box_axes()[shown], up_result.box_axes()[shown] @ R.T, atol=1e-5, rtol=0)
    up = torch.from_numpy(down_result.frame.up).float()
    for k in torch.nonzero(shown).flatten().tolist():
        along = down_result.points[down_result.masks[k]] @ up
        assert float(down_boxes[k, 5]) == pytest.approx(float(along.max() - along.min()), abs=1e-5)


def test_with_superpoints_the_same_points_and_semantics(segmenter, z_up, y_down):
    up_result, down_result = segmenter.segment_scene(z_up, align_up=None), segmenter.segment_scene(y_down, align_up=None)
    R = torch.from_numpy(Z_UP_TO_Y_DOWN[:3, :3]).float()
    same = matching(up_result.points @ R.T, down_result.points)
    assert torch.equal(pixel_points_in(down_result, same), up_result.pixel_points)
    assert (up_result.semantic == down_result.semantic[same]).float().mean() >= SEMANTIC_AGREEMENT


def test_predictions_json_records_the_frame(tmp_path, checkpoint, runs, y_down, capsys):
    up_result, _ = runs
    folder = write_plain_folder(y_down, tmp_path / "slam")
    out = tmp_path / "out"
    assert segment([str(folder), "--out", str(out)], checkpoint) == 0
    printed = capsys.readouterr().out
    assert "90.0 deg from +z" in printed and "aligned: the model runs with the floor normal as +z" in printed
    data = json.loads((out / "predictions.json").read_text())
    frame = data["frame"]
    assert frame["aligned"] is True and frame["reason"] == ""
    np.testing.assert_allclose(frame["up"], [0, -1, 0], atol=1e-4)
    T = np.array(frame["transform"])
    np.testing.assert_allclose(T[:3, :3] @ frame["up"], [0, 0, 1], atol=1e-6)  # input -> model: up -> +z
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert set(frame["floor"]) == {"up", "height", "tilt_deg", "num_points", "rms_m", "support", "confident"}
    assert frame["floor"]["confident"] is True and frame["floor"]["tilt_deg"] == pytest.approx(90, abs=0.1)
    # PLY and JSON in the capture's y-down frame: the z-up run's points, rotated
    vertex = PlyData.read(str(out / "instances.ply"))["vertex"].data
    ply = torch.from_numpy(np.stack([vertex["x"], vertex["y"], vertex["z"]], 1).astype(np.float32))
    R = torch.from_numpy(Z_UP_TO_Y_DOWN[:3, :3]).float()
    matching(up_result.points @ R.T, ply)
    up = np.array(frame["up"])
    for k, item in enumerate(data["instances"][:5]):  # against the full masks of the ScanNet files
        mask = np.loadtxt(out / "scannet" / "instance" / "pred_mask" / f"slam_{k}.txt", dtype=bool)
        inside = ply.numpy()[mask].astype(np.float64)
        np.testing.assert_allclose(item["centroid"], inside.mean(0), atol=1e-3)
        along = inside @ up
        box = item["oriented_box"]
        assert box["size"][2] == pytest.approx(along.max() - along.min(), abs=1e-3)  # height along up
        np.testing.assert_allclose(box["axes"][2], up, atol=1e-4)
        assert (box["center"] @ up) == pytest.approx((along.max() + along.min()) / 2, abs=1e-3)


def wall_scene() -> Scene:
    """Two views of a wall 2 m ahead: no upward-facing surface."""
    height, width = 24, 32
    K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
    poses = torch.eye(4).repeat(2, 1, 1)
    poses[1, 0, 3] = 0.1
    rgb = torch.randint(0, 256, (2, 3, height, width), generator=torch.Generator().manual_seed(0), dtype=torch.uint8)
    return Scene(rgb=rgb, depth=torch.full((2, height, width), 2.0), intrinsics=K.repeat(2, 1, 1),
                 cam_to_world=poses, scene_id="wall")


def test_no_floor_says_so_and_names_the_option(tmp_path, checkpoint, capsys):
    folder = write_plain_folder(wall_scene(), tmp_path / "wall")
    assert segment([str(folder), "--out", str(tmp_path / "auto")], checkpoint) == 0
    printed = capsys.readouterr().out
    warning = [line for line in printed.splitlines() if line.startswith("floor: no confident estimate")]
    assert len(warning) == 1 and "upward-facing points" in warning[0] and "--no-align-up" in warning[0]
    frame = json.loads((tmp_path / "auto" / "predictions.json").read_text())["frame"]
    assert frame["aligned"] is False and frame["floor"] is None and "upward-facing" in frame["reason"]
    assert frame["transform"] == np.eye(4).tolist() and frame["up"] == [0, 0, 1]
    assert segment([str(folder), "--out", str(tmp_path / "forced"), "--align-up"], checkpoint) == 2
    assert "error: --align-up: no confident floor to align to (wall: only 0 upward-facing" in one_line_error(capsys)
    assert not (tmp_path / "forced").exists()
    assert segment([str(folder), "--out", str(tmp_path / "off"), "--no-align-up"], checkpoint) == 0
    assert not [line for line in capsys.readouterr().out.splitlines() if line.startswith("floor")]  # not estimated
    frame = json.loads((tmp_path / "off" / "predictions.json").read_text())["frame"]
    assert frame["aligned"] is False and frame["floor"] is None and frame["reason"] == "alignment not requested"


def test_the_aligned_frame_takes_its_heading_from_the_first_camera():
    floor = FloorEstimate(up=np.array([0.0, -1.0, 0.0]), height=0.25, tilt_deg=90.0, num_points=500, rms_m=0.01,
                          support=0.3)
    T = up_alignment(floor, heading=np.array([1.0, 0.2, 0.0]))  # projected onto the floor: +x
    np.testing.assert_allclose(T[:3, :3], np.linalg.inv(Z_UP_TO_Y_DOWN)[:3, :3], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [0, 0, -0.25])  # the floor at z = 0
    with pytest.raises(InputError, match="heading: expected a direction that is not vertical"):
        up_alignment(floor, heading=np.array([0.0, 2.0, 0.0]))
    # a camera rolled onto its side: its viewing axis, the more horizontal one, sets the heading
    poses = np.eye(4)[None].copy()
    poses[0, :3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # right axis along -y (vertical), looking along +x
    np.testing.assert_allclose(camera_heading(poses, floor.up), [1, 0, 0])


def test_choose_frame_follows_the_confidence_and_the_option():
    weak = FloorEstimate(up=np.array([0.0, 0.0, 1.0]), height=0.0, tilt_deg=0.0, num_points=60, rms_m=0.01,
                         support=CONFIDENT_FLOOR_SUPPORT / 2)
    poses = np.eye(4)[None]
    frame = choose_frame(weak, align_up=None, cam_to_world=poses)
    assert not frame.aligned and frame.floor is weak and "below 0.2%" in frame.reason
    np.testing.assert_array_equal(frame.transform, np.eye(4))
    with pytest.raises(InputError, match=r"align_up: no confident floor to align to \(the floor plane holds"):
        choose_frame(weak, align_up=True, cam_to_world=poses)
    strong = dataclasses.replace(weak, support=CONFIDENT_FLOOR_SUPPORT)
    assert choose_frame(strong, align_up=None, cam_to_world=poses).aligned
    assert not choose_frame(strong, align_up=False, cam_to_world=poses).aligned

"""Every capture reader behind ``odinseg.data.read_scene``: a synthetic room written in the
format by a writer built from its documentation (tests/capture_writers.py) reads back to the
same world points (1 mm) and colours; format conventions on analytic cases; bad input is a
one-line InputError naming the file."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from odinseg.data import read_scene
from odinseg.data.formats import detect_format, iter_frames
from odinseg.errors import InputError

sys.path.insert(0, str(Path(__file__).parent))
import capture_writers as cw  # noqa: E402


@pytest.fixture(scope="module")
def room() -> cw.Room:
    return cw.make_room(num_views=3, hw=(24, 32))


# ------------------------------------------------------------------ nerfstudio


@pytest.mark.parametrize("per_frame", [False, True])
def test_nerfstudio_round_trip(tmp_path, room, per_frame):
    folder = cw.write_nerfstudio(room, tmp_path / "poster", per_frame_intrinsics=per_frame)
    assert detect_format(folder) == "nerfstudio" and detect_format(folder / "transforms.json") == "nerfstudio"
    scene = read_scene(folder)
    assert scene.frame_ids == [0, 1, 2] and scene.scene_id == "poster"
    cw.assert_matches_room(scene, room)
    strided = read_scene(folder / "transforms.json", frame_stride=2)
    cw.assert_matches_room(strided, room, views=[0, 2])
    cw.assert_matches_room(read_scene(folder, max_frames=1), room, views=[0])


def test_nerfstudio_lidar_depth_at_a_lower_resolution(tmp_path, room):
    folder = cw.write_nerfstudio(room, tmp_path / "polycam", color_scale=2)
    scene = read_scene(folder)
    assert (scene.height, scene.width) == (24, 32)
    cw.assert_matches_room(scene, room)


@pytest.mark.parametrize("model", ["OPENCV", "OPENCV_FISHEYE"])
def test_nerfstudio_distortion_is_undistorted(tmp_path, model):
    """A camera 2 m in front of the plane z = 2 (OpenCV world), OPENCV (k1 k2 p1 p2 k3) or
    OPENCV_FISHEYE (k1..k4) distortion: the writer renders each distorted pixel's ray
    (OpenCV's undistortPoints / fisheye.undistortPoints, independent implementations) onto the
    plane; after undistortion every depth pixel must lie on the plane at its pinhole position
    and show the colour painted at that world point."""
    import cv2

    h, w = 48, 64
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pixels = np.stack([u, v], -1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    if model == "OPENCV":
        dist = np.array([-0.12, 0.03, 0.002, -0.001, 0.004])  # k1 k2 p1 p2 k3
        coefficients = {"k1": dist[0], "k2": dist[1], "p1": dist[2], "p2": dist[3], "k3": dist[4]}
        normalised = cv2.undistortPoints(pixels, K, dist, criteria=criteria).reshape(h, w, 2)
    else:
        dist = np.array([0.08, -0.02, 0.004, -0.001])  # k1 k2 k3 k4 of theta
        coefficients = {"k1": dist[0], "k2": dist[1], "k3": dist[2], "k4": dist[3]}
        normalised = cv2.fisheye.undistortPoints(pixels, K, dist, criteria=criteria).reshape(h, w, 2)
    world_xy = normalised * 2.0  # the ray hits z = 2 here (camera at the origin, OpenCV axes)

    def paint(xy):
        return np.stack([128 + 80 * xy[..., 0], 128 + 80 * xy[..., 1], np.full(xy.shape[:-1], 60.0)], -1)

    folder = tmp_path / "fisheyeish"
    cw.write_png(folder / "images" / "frame_00001.png", np.round(paint(world_xy)).astype(np.uint8))
    cw.write_png(folder / "depth" / "frame_00001.png", np.full((h, w), 2000, np.uint16))
    meta = {"camera_model": model, "fl_x": 50.0, "fl_y": 50.0, "cx": 32.0, "cy": 24.0, "w": w, "h": h,
            **coefficients, "frames": [{"file_path": "images/frame_00001.png", "depth_file_path": "depth/frame_00001.png",
                        "transform_matrix": cw.opencv_pose_to_opengl(np.eye(4)).tolist()}]}
    (folder / "transforms.json").write_text(json.dumps(meta))
    scene = read_scene(folder)
    valid = scene.depth[0].numpy() > 0
    assert valid.mean() > 0.9
    points = cw.world_points(scene.depth[0].double().numpy(), scene.intrinsics[0].double().numpy(), np.eye(4))
    np.testing.assert_allclose(scene.intrinsics[0].numpy(), K, atol=1e-6)
    # pinhole position of each undistorted pixel on the plane
    expected = np.stack([(u - 31.5) / 50 * 2, (v - 23.5) / 50 * 2], -1)
    assert np.abs(points[..., :2] - expected)[valid].max() < 1e-6
    colors = scene.rgb[0].permute(1, 2, 0).numpy().astype(float)
    assert np.abs(colors - paint(expected))[valid].max() <= 2.0
    # without undistortion the edge would be off by pixels: the test can fail
    assert np.abs(world_xy - expected).max() / 2.0 * 50 > 1.0


def test_nerfstudio_bad_input(tmp_path, room):
    folder = cw.write_nerfstudio(room, tmp_path / "bad")
    meta = json.loads((folder / "transforms.json").read_text())
    broken = dict(meta)
    del broken["fl_x"]
    (folder / "transforms.json").write_text(json.dumps(broken))
    with pytest.raises(InputError, match=r"frames\[2\] \(images/frame_00001.png\): no fl_x.*--intrinsics"):
        read_scene(folder)
    assert read_scene(folder, intrinsics=(room.K[0, 0], room.K[1, 1], room.K[0, 2], room.K[1, 2])).num_views == 3
    broken = dict(meta, frames=[dict(meta["frames"][0])])
    del broken["frames"][0]["depth_file_path"]
    (folder / "transforms.json").write_text(json.dumps(broken))
    with pytest.raises(InputError, match=r"frame_00003.png\): no depth_file_path"):
        read_scene(folder)
    # depth of another aspect ratio and no intrinsics for it
    (folder / "transforms.json").write_text(json.dumps(meta))
    cw.write_png(folder / "depth" / "frame_00001.png", np.full((24, 24), 1000, np.uint16))
    with pytest.raises(InputError, match=r"depth/frame_00001.png: depth is 24x24 but colour is 32x24"):
        read_scene(folder)


# ------------------------------------------------------------------ TUM RGB-D


def test_tum_round_trip(tmp_path, room):
    K = room.K
    folder = cw.tum_capture(room, tmp_path / "rgbd_dataset_freiburg1_room")
    assert detect_format(folder) == "tum"
    scene = read_scene(folder, intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    cw.assert_matches_room(scene, room, point_atol=1e-3)
    # without --intrinsics the folder name picks the Freiburg 1 calibration
    default = read_scene(folder, max_frames=1)
    np.testing.assert_allclose(default.intrinsics[0].numpy(),
                               [[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], atol=1e-4)


def test_tum_association_matches_the_benchmark_rule():
    from odinseg.data.formats.tum import associate

    colour = np.array([0.000, 0.033, 0.066, 0.100])
    depth = np.array([0.010, 0.030, 0.090, 0.500])
    # 0.033 <-> 0.030 (3 ms) first, then 0.000 <-> 0.010; 0.066 and 0.100 compete for 0.090,
    # the closer (0.100, 10 ms) wins and 0.066 is left out (24 ms is over the window anyway)
    assert associate(colour, depth) == [(0, 0), (1, 1), (3, 2)]


def test_tum_bad_input(tmp_path, room):
    never = cw.tum_capture(room, tmp_path / "rgbd_dataset_freiburg2_late", depth_offset=0.5)
    with pytest.raises(InputError, match=r"late/rgb.txt: no colour stamp is within 20 ms"):
        read_scene(never)
    folder = cw.tum_capture(room, tmp_path / "my_sequence")
    with pytest.raises(InputError, match=r"my_sequence: TUM RGB-D folder name names no camera.*--intrinsics"):
        read_scene(folder)
    lines = (folder / "groundtruth.txt").read_text().splitlines()
    fields = lines[4].split()
    fields[7] = str(2 * float(fields[7]))  # qw doubled: not a unit quaternion
    lines[4] = " ".join(fields)
    (folder / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"groundtruth.txt: quaternion 1 has norm"):
        read_scene(folder, intrinsics=(30, 30, 16, 12))
    (folder / "groundtruth.txt").write_text("# no poses\n")
    with pytest.raises(InputError, match=r"groundtruth.txt: has no poses"):
        read_scene(folder, intrinsics=(30, 30, 16, 12))
    (folder / "groundtruth.txt").write_text("5.0 0 0 0 0 0 0 1\n5.01 0 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match=r"groundtruth.txt: no pose within 0.1 s"):
        read_scene(folder, intrinsics=(30, 30, 16, 12))


# ------------------------------------------------------------------ Replica (NICE-SLAM)


def test_replica_round_trip(tmp_path, room):
    folder = cw.write_replica(room, tmp_path / "Replica" / "office0")
    assert detect_format(folder) == "replica"
    scene = read_scene(folder)
    assert scene.frame_ids == [0, 1, 2] and scene.scene_id == "office0"
    cw.assert_matches_room(scene, room, color_atol=3)  # JPEG quality 100, 4:4:4
    cw.assert_matches_room(read_scene(folder, frame_stride=2), room, views=[0, 2], color_atol=3)


def test_replica_needs_its_intrinsics(tmp_path, room):
    folder = cw.write_replica(room, tmp_path / "office1", cam_params=False)
    with pytest.raises(InputError, match=r"office1: Replica keeps its intrinsics in cam_params.json.*--intrinsics"):
        read_scene(folder)
    K = room.K
    scene = read_scene(folder, intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    cw.assert_matches_room(scene, room, color_atol=3)
    (folder / "results" / "depth000001.png").unlink()
    with pytest.raises(InputError, match=r"results: 3 frame\*.jpg but 2 depth\*.png; frames \[1\]"):
        read_scene(folder, intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]))


# ------------------------------------------------------------------ ARKitScenes


def test_arkitscenes_round_trip(tmp_path, room):
    folder = cw.write_arkitscenes(room, tmp_path / "41069025")
    assert detect_format(folder) == "arkitscenes"
    scene = read_scene(folder)
    assert scene.frame_ids == [0, 1, 2]
    cw.assert_matches_room(scene, room)
    cw.assert_matches_room(read_scene(folder, frame_stride=2, max_frames=1), room, views=[0])


def test_arkitscenes_traj_is_world_to_camera(tmp_path):
    """A .traj line with rotation 90 deg about z and translation (1, 0, 0): the camera sees
    world point p at R p + t, so its centre is -R^T t."""
    from odinseg.data.formats.arkitscenes import read_traj

    traj = tmp_path / "lowres_wide.traj"
    traj.write_text(f"1.0 0 0 {np.pi / 2} 1 0 0\n")
    _, c2w = read_traj(traj)
    np.testing.assert_allclose(c2w[0, :3, 3], [0, 1, 0], atol=1e-12)
    # the camera's optical axis (its z) in the world: R^T e_z = e_z
    np.testing.assert_allclose(c2w[0, :3, 2], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(c2w[0, :3, 0], [0, -1, 0], atol=1e-12)


def test_arkitscenes_bad_input(tmp_path, room):
    folder = cw.write_arkitscenes(room, tmp_path / "41069025", start=100.0)
    (folder / "lowres_wide.traj").write_text("500.0 0 0 0 0 0 0\n")
    with pytest.raises(InputError, match=r"lowres_wide.traj: no pose within 5 ms of any depth frame"):
        read_scene(folder)
    (folder / "lowres_wide.traj").write_text("")
    with pytest.raises(InputError, match=r"lowres_wide.traj: has no poses"):
        read_scene(folder)


# ------------------------------------------------------------------ ScanNet++ iPhone


def test_scannetpp_iphone_round_trip(tmp_path, room):
    scene_folder = cw.write_scannetpp_iphone(room, tmp_path / "02455b3d20")
    for path in (scene_folder, scene_folder / "iphone"):
        assert detect_format(path) == "scannetpp"
        scene = read_scene(path)
        assert scene.frame_ids == [0, 10, 20] and scene.scene_id == "02455b3d20"
        cw.assert_matches_room(scene, room, color_atol=3)  # JPEG quality 100, 4:4:4
    cw.write_png(scene_folder / "iphone" / "depth" / "frame_000010.png", np.full((10, 10), 1000, np.uint16))
    with pytest.raises(InputError, match=r"frame_000010.png: depth is 10x10 but colour is 64x48"):
        read_scene(scene_folder)


# ------------------------------------------------------------------ Record3D


def test_record3d_round_trip(tmp_path, room):
    pytest.importorskip("lzfse")
    path = cw.write_r3d(room, tmp_path / "kitchen.r3d", color_scale=2)
    assert detect_format(path) == "record3d"
    scene = read_scene(path)
    assert scene.scene_id == "kitchen" and (scene.height, scene.width) == (24, 32)
    cw.assert_matches_room(scene, room, color_atol=3)  # JPEG quality 100, 4:4:4
    cw.assert_matches_room(read_scene(path, frame_stride=2), room, views=[0, 2], color_atol=3)


def test_record3d_confidence_and_bad_input(tmp_path, room):
    lzfse = pytest.importorskip("lzfse")
    import zipfile

    path = cw.write_r3d(room, tmp_path / "conf.r3d", color_scale=1)
    confidence = np.full(room.depth.shape[1:], 2, np.uint8)
    confidence[:5] = 1  # the top rows only medium
    with zipfile.ZipFile(path, "a") as archive:
        archive.writestr("rgbd/0.conf", lzfse.compress(confidence.tobytes()))
    high = read_scene(path)
    assert (high.depth[0, :5] == 0).all() and (high.depth[0, 5:] > 0).any()
    assert (read_scene(path, min_confidence=1).depth[0, :5] > 0).any()
    with pytest.raises(InputError, match=r"min_confidence: not an option of the nerfstudio reader"):
        read_scene(cw.write_nerfstudio(room, tmp_path / "ns"), min_confidence=1)
    bad = tmp_path / "bad.r3d"
    with zipfile.ZipFile(bad, "w") as archive:
        archive.writestr("metadata", json.dumps({"w": 32, "h": 24, "dw": 32, "dh": 24, "K": [1, 0, 0, 0, 1, 0, 0, 0, 1],
                                                 "poses": [[0, 0, 0, 2.0, 0, 0, 0]]}))
        archive.writestr("rgbd/0.depth", lzfse.compress(np.ones((24, 32), np.float32).tobytes()))
    with pytest.raises(InputError, match=r"bad.r3d metadata poses: quaternion 0 has norm 2"):
        read_scene(bad)


# ------------------------------------------------------------------ plain layout


def test_plain_round_trip(tmp_path, room):
    folder = cw.write_plain(room, tmp_path / "capture")
    assert detect_format(folder) == "plain"
    cw.assert_matches_room(read_scene(folder), room)
    cw.assert_matches_room(read_scene(folder, frame_stride=2), room, views=[0, 2])


def test_plain_unregistered_colour_camera(tmp_path, room):
    """Colour from a camera 5 cm to the side, turned 3 deg, at another size and K: each depth
    pixel gets the colour painted at its own world point."""
    from scipy.spatial.transform import Rotation

    K_color = np.array([[44.0, 0, 29.5], [0, 44.0, 20.5], [0, 0, 1]])  # 60x42
    color_from_depth = np.eye(4)
    color_from_depth[:3, :3] = Rotation.from_euler("y", 3, degrees=True).as_matrix()
    color_from_depth[:3, 3] = [-0.05, 0.0, 0.0]
    folder = cw.write_plain_unregistered(room, tmp_path / "realsense", K_color, (42, 60), color_from_depth)
    scene = read_scene(folder)
    for v in range(room.num_views):
        valid = scene.depth[v].numpy() > 0
        assert valid.mean() > 0.7
        points = cw.world_points(room.depth[v], room.K, room.poses[v])
        got = scene.rgb[v].permute(1, 2, 0).numpy().astype(float)
        assert np.abs(got - cw.room_colour(points))[valid].max() <= 3.0
    cw.assert_matches_room(scene, cw.Room(room.depth, room.K, room.poses, scene.rgb.permute(0, 2, 3, 1).numpy()),
                           valid_fraction=0.7)
    (folder / "color_intrinsics.txt").unlink()
    with pytest.raises(InputError, match=r"depth_to_color.txt: given without color_intrinsics.txt"):
        read_scene(folder)
    (folder / "depth_to_color.txt").unlink()
    with pytest.raises(InputError, match=r"frame_0.png: colour 60x42 and depth 32x24 have different aspect "
                                         r"ratios; give the colour camera's K in color_intrinsics.txt"):
        read_scene(folder)


def test_plain_mixed_sizes_and_counts(tmp_path, room):
    folder = cw.write_plain(room, tmp_path / "mixed")
    cw.write_png(folder / "color" / "frame_2.png", np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(InputError, match=r"color/frame_2.png: size 64x48 differs from frame_0.png's 32x24"):
        read_scene(folder)
    cw.write_png(folder / "color" / "frame_2.png", room.rgb[2])
    cw.write_png(folder / "depth" / "frame_1.png", np.full((12, 16), 1000, np.uint16))
    with pytest.raises(InputError, match=r"depth/frame_1.png: size 16x12 differs from frame_0.png's 32x24"):
        read_scene(folder)
    cw.write_png(folder / "depth" / "frame_1.png", cw.depth_units(room.depth[1], 1000.0))
    cw.write_png(folder / "depth" / "frame_7.png", cw.depth_units(room.depth[1], 1000.0))
    with pytest.raises(InputError, match=r"mixed/depth: 4 depth frames but 3 colour frames; no color/<name> "
                                         r"for frame_7.png"):
        read_scene(folder)
    (folder / "depth" / "frame_7.png").unlink()
    (folder / "depth" / "frame_1.png").unlink()
    with pytest.raises(InputError, match=r"color/frame_1.png: no depth/frame_1.png"):
        read_scene(folder)


# ------------------------------------------------------------------ ROS bags

@pytest.mark.parametrize("ros", [1, 2])
def test_rosbag_round_trip(tmp_path, room, ros):
    pytest.importorskip("rosbags")
    path = cw.ros_capture(room, tmp_path / ("capture.bag" if ros == 1 else "capture"), ros=ros)
    assert detect_format(path) == "rosbag"
    scene = read_scene(path)  # RealSense wrapper topic names; the only pose topic
    cw.assert_matches_room(scene, room)
    cw.assert_matches_room(read_scene(path, frame_stride=2, max_frames=1), room, views=[0])
    metres = cw.ros_capture(room, tmp_path / f"float{ros}.bag" if ros == 1 else tmp_path / "float", ros=ros,
                         depth_encoding="32FC1")
    cw.assert_matches_room(read_scene(metres), room, point_atol=1e-5)


def test_rosbag_realsense_sdk_recording(tmp_path, room):
    """The topic names and depth-units option of a RealSense SDK (realsense-viewer) .bag."""
    pytest.importorskip("rosbags")
    topics = {"color": "/device_0/sensor_1/Color_0/image/data",
              "color_info": "/device_0/sensor_1/Color_0/info/camera_info",
              "depth": "/device_0/sensor_0/Depth_0/image/data",
              "depth_info": "/device_0/sensor_0/Depth_0/info/camera_info", "pose": "/device_0/sensor_2/Pose_0/pose"}
    path = cw.ros_capture(room, tmp_path / "d435.bag", ros=1, topics=topics, depth_units_m=0.0001)
    cw.assert_matches_room(read_scene(path), room, point_atol=2e-4)  # 0.1 mm units
    with pytest.raises(InputError, match=r"median depth .* at --depth-scale 1000"):
        read_scene(path, depth_scale=1000)  # the wrong units are caught, not silently used


def test_rosbag_bad_input(tmp_path, room):
    pytest.importorskip("rosbags")
    empty = cw.ros_capture(room, tmp_path / "empty.bag", ros=1, empty_pose_topic=True)
    with pytest.raises(InputError, match=r"empty.bag /slam/camera_pose: pose topic has no messages"):
        read_scene(empty)
    late = cw.ros_capture(room, tmp_path / "late.bag", ros=1, depth_offset=0.05)
    with pytest.raises(InputError, match=r"late.bag /camera/color/image_raw: no colour stamp within 20 ms"):
        read_scene(late)
    assert read_scene(late, max_sync_ms=60).num_views == 3
    with pytest.raises(InputError, match=r"empty.bag: no topic /nope \(color_topic\)"):
        read_scene(empty, color_topic="/nope")


def test_redwood_round_trip(tmp_path, room):
    path = cw.write_redwood(room, tmp_path / "living")
    assert detect_format(path) == "redwood"
    scene = read_scene(path)
    cw.assert_matches_room(scene, room)
    assert scene.frame_names == ["00000", "00001", "00002"] and scene.frame_ids == [0, 1, 2]
    # no camera_intrinsic.json: Open3D's PrimeSenseDefault (a warning says so; it is for
    # 640x480, so a 32x24 capture is refused; test_real_frames reads it at 640x480)
    (path / "camera_intrinsic.json").unlink()
    with pytest.warns(UserWarning, match="PrimeSenseDefault"), \
            pytest.raises(InputError, match=r"00000.png: 32x24 but the intrinsics are for 640x480; pass --intrinsics"):
        read_scene(path)
    K = room.K
    cw.assert_matches_room(read_scene(path, intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2])), room)


def test_redwood_trajectory_choice_and_bad_input(tmp_path, room):
    path = cw.write_redwood(room, tmp_path / "two", trajectory="odometry.log")
    cw.assert_matches_room(read_scene(path), room)  # the one .log there
    (path / "other.log").write_text((path / "odometry.log").read_text())
    with pytest.raises(InputError, match=r"two: several trajectories \(odometry.log, other.log\).*trajectory=NAME.log"):
        read_scene(path)
    cw.assert_matches_room(read_scene(path, trajectory="odometry.log"), room)
    lines = (path / "odometry.log").read_text().splitlines()
    (path / "other.log").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(InputError, match=r"other.log: expected entries of 5 lines"):
        read_scene(path, trajectory="other.log")
    (path / "other.log").write_text("\n".join(lines[:5]) + "\n")  # frame 0 only: 1 and 2 skipped
    with pytest.warns(UserWarning, match=r"other.log: no pose for 2 of 3 frames"):
        cw.assert_matches_room(read_scene(path, trajectory="other.log"), room, views=[0])
    (path / "depth" / "00001.png").unlink()
    with pytest.raises(InputError, match=r"00001.png: no depth/00001.png"):
        read_scene(path, trajectory="odometry.log")


def _room_scene(room):
    import torch

    from odinseg.data import Scene

    return Scene(rgb=torch.from_numpy(room.rgb).permute(0, 3, 1, 2), depth=torch.from_numpy(room.depth).float(),
                 intrinsics=torch.from_numpy(np.broadcast_to(room.K, (room.num_views, 3, 3)).copy()).float(),
                 cam_to_world=torch.from_numpy(room.poses).float(), scene_id="scene0000_00")


def _written(name: str, room, folder: Path) -> tuple[Path, dict]:
    """A capture of ``room`` in format ``name``, and the read options it needs."""
    from odinseg.data import write_scannet_scene, write_sens

    K = room.K
    if name == "scannet":
        return write_scannet_scene(_room_scene(room), folder / "scene0000_00") or folder / "scene0000_00", {}
    if name == "sens":
        write_sens(_room_scene(room), folder / "scan.sens")
        return folder / "scan.sens", {}
    if name == "tum":
        return cw.tum_capture(room, folder / "rgbd_dataset_freiburg1_x"), {
            "intrinsics": (K[0, 0], K[1, 1], K[0, 2], K[1, 2])}
    if name == "redwood":
        return cw.write_redwood(room, folder / "redwood"), {}
    if name == "record3d":
        pytest.importorskip("lzfse")
    if name == "rosbag":
        pytest.importorskip("rosbags")
    return FIXTURES / FIXTURE_PATHS[name], {}


@pytest.mark.parametrize("name", ["scannet", "sens", "plain", "nerfstudio", "tum", "replica", "arkitscenes",
                                  "scannetpp", "record3d", "rosbag", "redwood"])
def test_lazy_frames_equal_the_eager_reader(tmp_path, room, name):
    """iter_frames yields, one at a time, exactly the views read_scene stacks (every format,
    with a stride and a frame limit where the capture has frames to spare)."""
    path, options = _written(name, room, tmp_path)
    assert detect_format(path) == name
    for extra in ({}, {"frame_stride": 2}, {"max_frames": 1}):
        scene = read_scene(path, **options, **extra)
        stream = iter_frames(path, **options, **extra)
        assert stream.hw == (scene.height, scene.width) and stream.scene_id == scene.scene_id
        np.testing.assert_array_equal(np.float32(stream.intrinsics), scene.intrinsics[0].numpy())
        frames = list(stream)
        assert len(frames) == scene.num_views
        for v, frame in enumerate(frames):
            np.testing.assert_array_equal(frame.rgb, scene.rgb[v].permute(1, 2, 0).numpy())
            np.testing.assert_array_equal(frame.depth, scene.depth[v].numpy())
            np.testing.assert_array_equal(np.float32(frame.intrinsics), scene.intrinsics[v].numpy())
            np.testing.assert_array_equal(np.float32(frame.cam_to_world), scene.cam_to_world[v].numpy())
            assert frame.frame_id == scene.frame_ids[v]
            assert frame.frame_name == (None if scene.frame_names is None else scene.frame_names[v])
        with pytest.raises(InputError, match="read once"):
            next(iter(stream))


# ------------------------------------------------------------------ committed fixtures

FIXTURES = Path(__file__).parent / "fixtures" / "captures"
FIXTURE_PATHS = {"plain": "plain", "nerfstudio": "nerfstudio", "tum": "rgbd_dataset_freiburg3_fixture",
                 "replica": "replica/room0", "arkitscenes": "41069025", "scannetpp": "02455b3d20", "record3d": "fixture.r3d",
                 "rosbag": "realsense.bag"}
JPEG_FORMATS = {"replica", "record3d", "scannetpp"}


@pytest.mark.parametrize("name", sorted(FIXTURE_PATHS))
def test_committed_fixture(name):
    if name == "record3d":
        pytest.importorskip("lzfse")
    if name == "rosbag":
        pytest.importorskip("rosbags")
    room = cw.make_room(**cw.FIXTURE_ROOM)
    path = FIXTURES / FIXTURE_PATHS[name]
    assert detect_format(path) == name
    K = room.K
    options = {"intrinsics": (K[0, 0], K[1, 1], K[0, 2], K[1, 2])} if name == "tum" else {}
    scene = read_scene(path, **options)
    cw.assert_matches_room(scene, room, color_atol=3 if name in JPEG_FORMATS else 0)


def test_rosbag_unaligned_depth_topic(tmp_path, room):
    """Depth from the depth camera (its own CameraInfo), colour from a camera 4 cm beside it at
    another size and K, poses of the colour camera: each depth pixel gets its world point's
    colour, and lands on its world point through pose @ depth_to_color."""
    pytest.importorskip("rosbags")
    from scipy.spatial.transform import Rotation

    K_color = np.array([[40.0, 0, 29.5], [0, 40.0, 19.5], [0, 0, 1]])  # 60x40
    color_from_depth = np.eye(4)
    color_from_depth[:3, :3] = Rotation.from_euler("x", 2, degrees=True).as_matrix()
    color_from_depth[:3, 3] = [0.04, 0.0, 0.0]
    topics = dict(cw.REALSENSE, depth="/camera/depth/image_rect_raw", depth_info="/camera/depth/camera_info")
    path = cw.ros_capture(room, tmp_path / "unaligned.bag", ros=1, topics=topics,
                          color_camera=(K_color, (40, 60), color_from_depth))
    with pytest.raises(InputError, match=r"unaligned.bag /camera/depth/image_rect_raw: depth is another camera"):
        read_scene(path)
    scene = read_scene(path, depth_to_color=color_from_depth.tolist())
    cw.assert_matches_room(scene, cw.Room(room.depth, room.K, room.poses, scene.rgb.permute(0, 2, 3, 1).numpy()),
                           valid_fraction=0.6)
    for v in range(room.num_views):
        valid = scene.depth[v].numpy() > 0
        points = cw.world_points(room.depth[v], room.K, room.poses[v])
        got = scene.rgb[v].permute(1, 2, 0).numpy().astype(float)
        assert np.abs(got - cw.room_colour(points))[valid].max() <= 3.0


def test_registry_and_unknown_inputs(tmp_path):
    from odinseg.data.formats import formats

    assert list(formats()) == ["scannet", "sens", "plain", "nerfstudio", "tum", "replica", "arkitscenes",
                               "scannetpp", "record3d", "rosbag", "redwood"]
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(InputError, match=r"notes.txt: not a recognised capture \(ScanNet layout"):
        detect_format(tmp_path / "notes.txt")
    with pytest.raises(InputError, match=r"nowhere: not found"):
        read_scene(tmp_path / "nowhere")
    image = tmp_path / "photo.png"
    cw.write_png(image, np.zeros((4, 4, 3), np.uint8))
    assert detect_format(image) == "image"
    with pytest.raises(InputError, match=r"photo.png: an image has no depth.*--mode 2d"):
        read_scene(image)
    with pytest.raises(InputError, match=r"format: expected one of"):
        read_scene(tmp_path, format="blender")


def test_rosbag_camera_info_from_either_camera_and_intrinsics_fallback(tmp_path, room):
    """Issue 26 item 9: a bag with only the depth camera's camera_info reads (aligned depth shares
    colour's K); with neither, --intrinsics stands in, else the refusal names both options."""
    pytest.importorskip("rosbags")
    only_depth = {**cw.REALSENSE, "color_info": "/elsewhere/camera_info"}
    path = cw.ros_capture(room, tmp_path / "depth_info.bag", ros=1, topics=only_depth)
    scene = read_scene(path)
    cw.assert_matches_room(scene, room)
    # the colour camera_info named explicitly is used (here: the renamed topic, same K)
    cw.assert_matches_room(read_scene(path, color_info_topic="/elsewhere/camera_info"), room)
    neither = {**only_depth, "depth_info": "/elsewhere/depth_info"}
    bare = cw.ros_capture(room, tmp_path / "bare.bag", ros=1, topics=neither)
    with pytest.raises(InputError) as error:
        read_scene(bare)
    message = str(error.value)
    assert message.startswith(f"{bare}: no topic /camera/color/camera_info (color_info_topic) and no "
                              "/camera/aligned_depth_to_color/camera_info (depth_info_topic)")
    assert "color_info_topic=" in message and "--intrinsics" in message and "\n" not in message
    K = room.K
    cw.assert_matches_room(read_scene(bare, intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2])), room)
    # --intrinsics also replaces a camera_info that is present (the README's "supplies or replaces")
    wrong = read_scene(path, intrinsics=(K[0, 0] * 2, K[1, 1] * 2, K[0, 2], K[1, 2]))
    assert torch_allclose(wrong.intrinsics[0, 0, 0], 2 * K[0, 0])


def torch_allclose(value, expected) -> bool:
    return abs(float(value) - float(expected)) < 1e-4

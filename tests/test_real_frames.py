"""Published RGB-D frames through the whole ``odinseg segment`` path at their native 640x480.

The fixture ``captures/open3d_redwood_livingroom1`` is Open3D's ``SampleRedwoodRGBDImages``
(five frames of the Augmented ICL-NUIM "living room 1" sequence, files as committed in Open3D;
tests/fixtures/README.md). Its properties are checked against the files themselves (decoded
here with PIL and numpy), Open3D's published intrinsics, and the geometry of the sequence:
depth seen from one frame must land on the depth measured by another.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from odinseg.cli import main
from odinseg.data.formats import iter_frames, read_scene

CAPTURE = Path(__file__).parent / "fixtures" / "captures" / "open3d_redwood_livingroom1"
SHIPPED = Path(__file__).parents[1] / "odinseg" / "resources" / "odin_tiny_synthetic"
PRIMESENSE_K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])  # Open3D's default


def log_poses(path: Path) -> np.ndarray:
    """[N,4,4] from a .log file, parsed here independently of the reader: every 5 lines are
    a header and the 4 rows of one camera-to-world matrix."""
    lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    return np.array([[[float(x) for x in row] for row in lines[k + 1:k + 5]] for k in range(0, len(lines), 5)])


def read_frames(**options):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the PrimeSenseDefault note
        return read_scene(CAPTURE, **options)


def reprojection_error(scene, poses: np.ndarray, source: int, target: int) -> tuple[float, float]:
    """(median |z_measured - z_predicted| in metres, fraction within 2 cm) of frame
    ``source``'s depth moved into frame ``target`` with ``poses`` (camera-to-world), in float64."""
    K = scene.intrinsics[0].double().numpy()
    depth_a = scene.depth[source].double().numpy()
    depth_b = scene.depth[target].double().numpy()
    v, u = np.nonzero(depth_a > 0)
    z = depth_a[v, u]
    camera = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z, np.ones_like(z)])
    moved = np.linalg.inv(poses[target]) @ poses[source] @ camera
    col = np.round(K[0, 0] * moved[0] / moved[2] + K[0, 2]).astype(int)
    row = np.round(K[1, 1] * moved[1] / moved[2] + K[1, 2]).astype(int)
    inside = (moved[2] > 0) & (col >= 0) & (col < depth_b.shape[1]) & (row >= 0) & (row < depth_b.shape[0])
    measured = depth_b[row[inside], col[inside]]
    seen = measured > 0
    error = np.abs(measured[seen] - moved[2][inside][seen])
    return float(np.median(error)), float(np.mean(error < 0.02))


def test_reader_matches_the_files_and_the_published_camera():
    scene = read_frames()
    assert scene.num_views == 5 and (scene.height, scene.width) == (480, 640)
    assert scene.frame_names == ["00000", "00001", "00002", "00003", "00004"]
    np.testing.assert_array_equal(scene.intrinsics.double().numpy(), np.broadcast_to(PRIMESENSE_K, (5, 3, 3)))
    for v in range(5):  # depth: the 16-bit PNG in millimetres, exactly
        raw = np.asarray(Image.open(CAPTURE / "depth" / f"0000{v}.png"))
        assert raw.dtype == np.uint16
        np.testing.assert_array_equal(scene.depth[v].numpy(), (raw / 1000.0).astype(np.float32))
        np.testing.assert_array_equal(scene.rgb[v].permute(1, 2, 0).numpy(),
                                      np.asarray(Image.open(CAPTURE / "color" / f"0000{v}.jpg").convert("RGB")))
    np.testing.assert_allclose(scene.cam_to_world.double().numpy(), log_poses(CAPTURE / "trajectory.log"),
                               atol=1e-6)
    valid = scene.depth[scene.depth > 0]
    assert 1.0 < float(valid.median()) < 3.0  # an indoor room in metres (1.86 m)
    assert float(valid.max()) < 4.0 and 0.05 < float((scene.depth == 0).float().mean()) < 0.2  # holes


def test_poses_and_intrinsics_agree_with_the_measured_depth():
    scene = read_frames()
    poses = scene.cam_to_world.double().numpy()
    median, within = reprojection_error(scene, poses, 0, 4)
    assert median < 0.01 and within > 0.9  # measured 5.3 mm, 94%
    inverted = np.linalg.inv(poses)  # world-to-camera read as camera-to-world: must not fit
    assert reprojection_error(scene, inverted, 0, 4)[0] > 3 * median
    # the second trajectory of the sample (RGB-D odometry, another world frame) fits as well
    odometry = read_frames(trajectory="odometry.log").cam_to_world.double().numpy()
    np.testing.assert_allclose(odometry, log_poses(CAPTURE / "odometry.log"), atol=1e-6)
    assert reprojection_error(scene, odometry, 0, 4)[0] < 0.01


def test_lazy_frames_equal_the_scene():
    scene = read_frames(frame_stride=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        stream = iter_frames(CAPTURE, frame_stride=2)
    np.testing.assert_array_equal(stream.intrinsics, PRIMESENSE_K)
    frames = list(stream)
    assert [frame.frame_name for frame in frames] == ["00000", "00002", "00004"]
    for v, frame in enumerate(frames):
        np.testing.assert_array_equal(frame.depth, scene.depth[v].numpy())
        np.testing.assert_array_equal(frame.rgb, scene.rgb[v].permute(1, 2, 0).numpy())


def test_segment_runs_at_native_size_and_writes_consistent_outputs(tmp_path, capsys):
    from plyfile import PlyData

    out = tmp_path / "out"
    with pytest.warns(UserWarning, match="PrimeSenseDefault"):
        assert main(["segment", str(CAPTURE), "--checkpoint", str(SHIPPED), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    floor = next(line for line in printed.splitlines() if line.startswith("floor plane"))
    up = np.array([float(x) for x in floor.split("up (")[1].split(")")[0].split(",")])
    rms_cm = float(floor.split("rms ")[1].split(" cm")[0])
    # the trajectory's world is y-up (its cameras' y axes point along -y); the floor is a plane
    assert np.degrees(np.arccos(abs(up @ np.array([0.0, 1.0, 0.0])))) < 2.0 and rms_cm < 1.0
    assert "from 640x480" in printed  # the views were read at their native size
    predictions = json.loads((out / "predictions.json").read_text())
    assert predictions["mode"] == "3d" and predictions["num_views"] == 5
    vertices = PlyData.read(str(out / "instances.ply"))["vertex"]
    assert len(vertices) == predictions["num_points"] == sum(predictions["semantic_points"].values()) > 10_000
    assert len(PlyData.read(str(out / "semantic.ply"))["vertex"]) == predictions["num_points"]
    ids, counts = np.unique(np.asarray(vertices["instance"]), return_counts=True)
    by_id = {entry["id"]: entry for entry in predictions["instances"]}
    for instance, count in zip(ids.tolist(), counts.tolist()):
        if instance:  # each instance drawn in the PLY has the point count predictions.json states
            assert by_id[instance]["num_points"] == count
    scores = [entry["score"] for entry in predictions["instances"]]
    assert scores == sorted(scores, reverse=True) and all(0.0 <= s <= 1.0 for s in scores)
    xyz = np.stack([np.asarray(vertices[axis], dtype=np.float64) for axis in "xyz"], 1)
    cameras = log_poses(CAPTURE / "trajectory.log")[:, :3, 3]
    # the cloud lies in the capture's world: within the 4 m depth range of the cameras
    assert np.linalg.norm(xyz - cameras.mean(0), axis=1).max() < 4.5
    assert (out / "overlays" / "00000.png").is_file()  # overlays/<frame>.png, the zeros kept

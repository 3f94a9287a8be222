"""Published RGB-D frames through the whole ``odinseg segment`` path at their native 640x480.

Three fixtures, all from Open3D's test data (files as committed in Open3D; tests/fixtures/README.md):

- ``captures/open3d_redwood_livingroom1``: ``SampleRedwoodRGBDImages``, five posed frames of the
  Augmented ICL-NUIM "living room 1" sequence (rendered, with simulated sensor noise);
- ``captures/open3d_tum_freiburg3_long_office_household``: ``SampleTUMRGBDImage``, one real
  Kinect frame of the TUM RGB-D benchmark (Freiburg 3), in the TUM layout with one identity pose;
- ``captures/open3d_sun_rgbd_sample``: ``SampleSUNRGBDImage``, one real frame of SUN RGB-D, in
  the plain layout with its depth decoded to millimetres.

Their properties are checked against the files themselves (decoded here with PIL and numpy),
the published intrinsics, upstream's git blob ids, and for the sequence its geometry: depth
seen from one frame must land on the depth measured by another.
"""

from __future__ import annotations

import hashlib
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
TUM_CAPTURE = CAPTURE.parent / "open3d_tum_freiburg3_long_office_household"
FREIBURG3_K = np.array([[535.4, 0.0, 320.1], [0.0, 539.2, 247.6], [0.0, 0.0, 1.0]])  # TUM's calibration
SUN_CAPTURE = CAPTURE.parent / "open3d_sun_rgbd_sample"
# git blob ids of Open3D's examples/test_data/RGBD/other_formats/ files at ed30e3b6
UPSTREAM_BLOBS = {TUM_CAPTURE / "rgb" / "TUM_color.png": "79ec8b8aae77ab111c46a97858a2348af9945ae9",
                  TUM_CAPTURE / "depth" / "TUM_depth.png": "4079547c87f0a0200435f655c37815de7ec13c8b",
                  SUN_CAPTURE / "color" / "SUN.jpg": "27d2b26b2ade0baea09f56346aff2f06bd78fef7"}
# SHA-256 of the pixels of upstream's SUN_depth.png (uint16 little-endian, row-major 480x640),
# the depth as SUN RGB-D stores it: millimetres rotated left by 3 bits
SUN_DEPTH_PIXELS_SHA256 = "f2ec7ef8f99e7aaf939150dab915acb849e90f1f322608f233bdfd99e86f3f1f"


def git_blob_id(path: Path) -> str:
    data = path.read_bytes()
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def sun_encode(depth_mm: np.ndarray) -> np.ndarray:
    """Millimetres to SUN RGB-D's stored uint16: rotated left by 3 bits (Open3D's
    ``CreateFromSUNFormat`` decodes with ``(d >> 3) | (d << 13)``)."""
    d = depth_mm.astype(np.uint32)
    return (((d << 3) | (d >> 13)) & 0xFFFF).astype(np.uint16)


def run_segment(capture: Path, out: Path, *arguments: str) -> Path:
    """``odinseg segment`` on ``capture`` with the shipped checkpoint into ``out``; returns ``out``."""
    assert main(["segment", str(capture), "--checkpoint", str(SHIPPED), "--out", str(out), *arguments]) == 0
    return out


def floor_line(printed: str) -> tuple[np.ndarray, float, float]:
    """(up, height along up in metres, rms in cm) from the run's ``floor plane`` line."""
    floor = next(line for line in printed.splitlines() if line.startswith("floor plane"))
    up = np.array([float(x) for x in floor.split("up (")[1].split(")")[0].split(",")])
    height = float(floor.split("at ")[1].split(" m along up")[0])
    return up, height, float(floor.split("rms ")[1].split(" cm")[0])


def check_3d_outputs(out: Path, num_views: int) -> tuple[dict, np.ndarray]:
    """The 3D outputs parse and agree, checked against the ScanNet benchmark files (one mask
    file per instance): predictions.json's ``num_points`` is each whole mask, and every vertex
    of instances.ply belongs to its highest-scoring covering instance among those scoring at
    least ``--min-score`` (0.5 by default), or none; returns (predictions, PLY xyz [N,3] float64)."""
    from plyfile import PlyData

    predictions = json.loads((out / "predictions.json").read_text())
    assert predictions["mode"] == "3d" and predictions["num_views"] == num_views
    vertices = PlyData.read(str(out / "instances.ply"))["vertex"]
    assert len(vertices) == predictions["num_points"] == sum(predictions["semantic_points"].values()) > 10_000
    assert len(PlyData.read(str(out / "semantic.ply"))["vertex"]) == predictions["num_points"]
    instance_dir = out / "scannet" / "instance"
    rows = [line.split() for line in (instance_dir / f"{predictions['scene_id']}.txt").read_text().splitlines()]
    masks = np.stack([np.array((instance_dir / row[0]).read_text().split(), dtype=np.int64) for row in rows]) == 1
    scores = np.array([float(row[2]) for row in rows])
    entries = predictions["instances"]
    assert len(entries) == len(rows)  # the same instances, in the same order
    np.testing.assert_allclose(scores, [entry["score"] for entry in entries], atol=1e-5)
    assert masks.sum(1).tolist() == [entry["num_points"] for entry in entries]
    assert scores.tolist() == sorted(scores, reverse=True) and (0 <= scores).all() and (scores <= 1).all()
    covering = masks & (scores >= 0.5)[:, None]
    best = np.argmax(np.where(covering, scores[:, None], -1.0), axis=0)
    expected = np.where(covering.any(0), np.array([entry["id"] for entry in entries])[best], 0)
    np.testing.assert_array_equal(np.asarray(vertices["instance"]), expected)
    return predictions, np.stack([np.asarray(vertices[axis], dtype=np.float64) for axis in "xyz"], 1)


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
    with pytest.warns(UserWarning, match="PrimeSenseDefault"):
        out = run_segment(CAPTURE, tmp_path / "out")
    printed = capsys.readouterr().out
    up, _, rms_cm = floor_line(printed)
    # the trajectory's world is y-up (its cameras' y axes point along -y); the floor is a plane
    assert np.degrees(np.arccos(abs(up @ np.array([0.0, 1.0, 0.0])))) < 2.0 and rms_cm < 1.0
    assert "from 640x480" in printed  # the views were read at their native size
    predictions, xyz = check_3d_outputs(out, num_views=5)
    cameras = log_poses(CAPTURE / "trajectory.log")[:, :3, 3]
    # the cloud lies in the capture's world: within the 4 m depth range of the cameras
    assert np.linalg.norm(xyz - cameras.mean(0), axis=1).max() < 4.5
    assert (out / "overlays" / "00000.png").is_file()  # overlays/<frame>.png, the zeros kept


def test_real_frames_are_upstreams_bytes():
    for path, blob in UPSTREAM_BLOBS.items():
        assert git_blob_id(path) == blob, path


def test_tum_frame_reads_with_its_published_camera_and_real_sensor_depth():
    scene = read_scene(TUM_CAPTURE)
    assert scene.num_views == 1 and (scene.height, scene.width) == (480, 640)
    assert scene.frame_names == ["TUM_color"]  # the colour file's stem, as the TUM reader names frames
    np.testing.assert_array_equal(iter_frames(TUM_CAPTURE).intrinsics, FREIBURG3_K)  # from "freiburg3"
    np.testing.assert_array_equal(scene.intrinsics[0].numpy(), FREIBURG3_K.astype(np.float32))
    np.testing.assert_array_equal(scene.cam_to_world[0].double().numpy(), np.eye(4))  # the written pose
    raw = np.asarray(Image.open(TUM_CAPTURE / "depth" / "TUM_depth.png"))
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(scene.depth[0].numpy(), (raw / 5000.0).astype(np.float32))  # 5000 per metre
    np.testing.assert_array_equal(scene.rgb[0].permute(1, 2, 0).numpy(),
                                  np.asarray(Image.open(TUM_CAPTURE / "rgb" / "TUM_color.png").convert("RGB")))
    depth = scene.depth[0].double().numpy()
    valid = depth[depth > 0]
    # an office desk seen from standing height (measured: median 2.415 m, 1.464 to 9.331 m), and
    # the holes of a structured-light sensor: shadows, dark and shiny surfaces, beyond range (19.2%)
    assert 2.0 < np.median(valid) < 3.0 and valid.min() > 0.4 and valid.max() < 10.0
    assert 0.15 < np.mean(depth == 0) < 0.25


def test_sun_frame_depth_is_the_decoded_original():
    depth_mm = np.asarray(Image.open(SUN_CAPTURE / "depth" / "SUN.png"))
    assert depth_mm.dtype == np.uint16 and depth_mm.shape == (480, 640)
    # encoding the millimetres back as SUN RGB-D stores them gives upstream's pixels exactly
    assert hashlib.sha256(sun_encode(depth_mm).astype("<u2").tobytes()).hexdigest() == SUN_DEPTH_PIXELS_SHA256
    # by hand: 2723 mm is stored as 2723 * 8; 9870 = 8192 + 1678 as 1678 * 8 + 1 (the top bit moves to the bottom)
    np.testing.assert_array_equal(sun_encode(np.array([0, 2723, 9870])), [0, 21784, (9870 - 8192) * 8 + 1])
    scene = read_scene(SUN_CAPTURE)
    assert scene.num_views == 1 and (scene.height, scene.width) == (480, 640) and scene.frame_names == ["SUN"]
    np.testing.assert_array_equal(scene.intrinsics[0].double().numpy(), PRIMESENSE_K)
    np.testing.assert_array_equal(scene.depth[0].numpy(), (depth_mm / 1000.0).astype(np.float32))
    np.testing.assert_array_equal(scene.rgb[0].permute(1, 2, 0).numpy(),
                                  np.asarray(Image.open(SUN_CAPTURE / "color" / "SUN.jpg").convert("RGB")))
    depth = scene.depth[0].double().numpy()
    valid = depth[depth > 0]
    # a corridor (measured: median 2.723 m, 1.057 to 9.870 m, 18.2% holes)
    assert 2.0 < np.median(valid) < 3.5 and valid.min() > 0.4 and valid.max() < 10.0
    assert 0.15 < np.mean(depth == 0) < 0.25


@pytest.mark.parametrize("capture", [TUM_CAPTURE, SUN_CAPTURE], ids=["tum", "sun"])
def test_segment_3d_on_a_real_frame_at_native_size(tmp_path, capsys, capture):
    out = run_segment(capture, tmp_path / "out")
    printed = capsys.readouterr().out
    assert "from 640x480" in printed
    up, height, rms_cm = floor_line(printed)
    # the pose is the identity, so the world is the camera's frame (y down): the floor lies below
    # the camera (up along -y, tilted by the camera's pitch; TUM measured 27 deg, SUN 4 deg) and
    # 1 to 2 m down (TUM 1.67 m, SUN 1.14 m); the plane fits to within a Kinect's noise
    assert np.degrees(np.arccos(-up[1])) < 40.0 and -2.0 < height < -1.0 and rms_cm < 2.0
    predictions, xyz = check_3d_outputs(out, num_views=1)
    assert predictions["scene_id"] == capture.name
    # the targets are the frame's own points: in front of the camera, within the sensor's range
    assert 0.4 < xyz[:, 2].min() and xyz[:, 2].max() < 10.0
    assert [path.name for path in (out / "overlays").iterdir()] == [f"{read_scene(capture).frame_names[0]}.png"]


def test_segment_2d_on_the_tum_frame(tmp_path):
    out = run_segment(TUM_CAPTURE, tmp_path / "out", "--mode", "2d", "--min-score", "0")
    predictions = json.loads((out / "predictions.json").read_text())
    assert predictions["mode"] == "2d" and (predictions["height"], predictions["width"]) == (480, 640)
    scores = [entry["score"] for entry in predictions["instances"]]
    assert scores == sorted(scores, reverse=True) and len(scores) > 0
    instances = np.asarray(Image.open(out / "instances.png"))
    assert instances.shape == (480, 640) and instances.dtype == np.uint16
    by_id = {entry["id"]: entry for entry in predictions["instances"]}
    drawn = [i for i in np.unique(instances).tolist() if i]
    assert len(drawn) > 1  # --min-score 0: every instance not covered by stronger ones is drawn
    for instance in drawn:  # a drawn instance lies inside its box and covers at most its mask
        entry = by_id[instance]
        rows, cols = np.nonzero(instances == instance)
        x0, y0, x1, y1 = entry["box"]
        assert x0 <= cols.min() and cols.max() <= x1 and y0 <= rows.min() and rows.max() <= y1
        assert len(rows) <= entry["num_pixels"]
    overlay_height, overlay_width = np.asarray(Image.open(out / "overlay.png")).shape[:2]
    assert overlay_height == 480 and overlay_width >= 640  # the frame, and a legend beside it

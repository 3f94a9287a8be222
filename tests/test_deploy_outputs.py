"""Deployment outputs: threshold / non-overlap / minimum points against brute force, oriented
boxes against analytic boxes and a brute-force yaw search, predictions.json v2, per-instance
PLYs, panoptic.txt, and default outputs unchanged (protocol-exact)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from plyfile import PlyData

from odinseg.geometry.boxes import box_corners, min_area_rectangle, oriented_box, unique_rows
from odinseg.inference.outputs import (
    PREDICTIONS_VERSION,
    OutputConfig,
    scene_predictions,
    write_scene_outputs,
)

sys.path.insert(0, str(Path(__file__).parent))
from test_inference_outputs import random_result  # noqa: E402


def brute_deployable(result, score_threshold, min_points, non_overlapping):
    keep = [k for k in range(result.num_instances) if float(result.scores[k]) >= score_threshold]
    masks = {k: result.masks[k].numpy().copy() for k in keep}
    if non_overlapping:
        taken = np.zeros(result.num_points, bool)
        for k in sorted(keep, key=lambda k: (-float(result.scores[k]), k)):
            masks[k] &= ~taken
            taken |= masks[k]
    return [(k, masks[k]) for k in keep if masks[k].sum() >= min_points]


@pytest.mark.parametrize("threshold,min_points,non_overlapping",
                         [(0.0, 0, False), (0.3, 0, True), (0.0, 40, True), (0.2, 60, False)])
def test_deployable_equals_brute_force(threshold, min_points, non_overlapping):
    result = random_result(seed=4, num_instances=8)
    out = result.deployable(score_threshold=threshold, min_points=min_points, non_overlapping=non_overlapping)
    expected = brute_deployable(result, threshold, min_points, non_overlapping)
    assert out.num_instances == len(expected)
    for row, (k, mask) in enumerate(expected):
        np.testing.assert_array_equal(out.masks[row].numpy(), mask)
        assert int(out.ids()[row]) == k + 1 or out.instance_ids is None
        assert float(out.scores[row]) == float(result.scores[k])
    if non_overlapping:
        assert int(out.masks.sum(0).max()) <= 1  # every point in at most one instance
    if (threshold, min_points, non_overlapping) == (0.0, 0, False):
        assert out is result


def test_deployable_carries_persistent_ids():
    result = random_result(seed=5)
    result.instance_ids = torch.tensor([40, 7, 12, 3, 99, 5])
    out = result.deployable(score_threshold=0.5)
    assert out.instance_ids.tolist() == [i for i, s in zip([40, 7, 12, 3, 99, 5], result.scores) if s >= 0.5]


def box_points(center, size, yaw, n, rng, surface=True):
    local = rng.uniform(-0.5, 0.5, (n, 3)) * size
    if surface:  # points on the side faces and the top, as a sensor sees them
        face = rng.integers(0, 3, n)
        local[face == 0, 0] = np.sign(local[face == 0, 0]) * size[0] / 2
        local[face == 1, 1] = np.sign(local[face == 1, 1]) * size[1] / 2
        local[face == 2, 2] = size[2] / 2
    c, s = math.cos(yaw), math.sin(yaw)
    rotation = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return local @ rotation.T + center


@pytest.mark.parametrize("yaw", [0.0, 0.4, -1.2, math.pi / 2, 2.5])
def test_oriented_box_recovers_an_analytic_box(yaw):
    rng = np.random.default_rng(1)
    center, size = np.array([1.0, -2.0, 0.6]), np.array([1.6, 0.7, 1.2])
    points = box_points(center, size, yaw, 4000, rng)
    corners = box_corners((*center, *size, yaw))
    points = np.concatenate([points, corners])  # the extremes are in the set: exact recovery
    cx, cy, cz, length, width, height, got_yaw = oriented_box(points)
    np.testing.assert_allclose([cx, cy, cz, length, width, height], [*center, *size], atol=1e-9)
    assert -math.pi / 2 < got_yaw <= math.pi / 2
    assert abs(math.sin(got_yaw - yaw)) < 1e-9  # the same axis (yaw is defined modulo pi)
    np.testing.assert_allclose(np.sort(box_corners(oriented_box(points)), 0), np.sort(corners, 0), atol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_min_area_rectangle_beats_a_fine_yaw_search(seed):
    rng = np.random.default_rng(seed)
    xy = rng.normal(0, 1, (60, 2)) * rng.uniform(0.2, 2, 2)
    cx, cy, length, width, yaw = min_area_rectangle(xy)
    angles = np.linspace(0, math.pi / 2, 9001)  # 0.01 degree steps
    u = xy @ np.stack([np.cos(angles), np.sin(angles)])  # [N,A]
    v = xy @ np.stack([-np.sin(angles), np.cos(angles)])
    areas = np.ptp(u, 0) * np.ptp(v, 0)
    assert length * width <= min(areas) + 1e-12
    assert length * width >= min(areas) * (1 - 1e-3)
    assert length >= width
    # every point inside the rectangle
    u = (xy - [cx, cy]) @ [math.cos(yaw), math.sin(yaw)]
    v = (xy - [cx, cy]) @ [-math.sin(yaw), math.cos(yaw)]
    assert np.abs(u).max() <= length / 2 + 1e-9 and np.abs(v).max() <= width / 2 + 1e-9


def test_unique_rows_equals_numpy_unique():
    """The hull's distinct points equal np.unique(axis=0)'s (values and order), on a 2 cm
    lattice's many duplicates, negative coordinates, ties in x and the empty set."""
    rng = np.random.default_rng(0)
    lattice = np.round(rng.normal(0, 1, (20_000, 2)) / 0.02) * 0.02
    for xy in (lattice, np.concatenate([lattice, -lattice[:500]]), rng.normal(0, 1, (300, 2)),
               np.array([[1.0, 2.0], [1.0, 1.0], [1.0, 2.0]]), np.zeros((0, 2))):
        np.testing.assert_array_equal(unique_rows(xy), np.unique(xy, axis=0))


def test_degenerate_point_sets():
    assert oriented_box(np.array([[1.0, 2.0, 3.0]])) == (1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0.0)
    line = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [2.0, 2.0, 1.0]])
    cx, cy, cz, length, width, height, yaw = oriented_box(line)
    assert (cx, cy, cz, width, height) == pytest.approx((1.0, 1.0, 0.5, 0.0, 1.0))
    assert length == pytest.approx(math.sqrt(8)) and yaw == pytest.approx(math.pi / 4)


def test_predictions_json_boxes_and_centroids():
    result = random_result(seed=2)
    data = json.loads(json.dumps(scene_predictions(result)))
    assert data["version"] == PREDICTIONS_VERSION == 3
    assert data["frame"] == {"aligned": False, "up": [0.0, 0.0, 1.0], "transform": np.eye(4).tolist(),
                             "floor": None, "reason": ""}  # no frame recorded: the points' own, z up
    for k, item in enumerate(data["instances"]):
        mask = result.masks[k].numpy()
        if not mask.any():
            assert item["centroid"] is None and item["oriented_box"] is None
            continue
        inside = result.points.numpy()[mask].astype(np.float64)
        np.testing.assert_allclose(item["centroid"], inside.mean(0), atol=1e-4)
        box = oriented_box(inside)
        np.testing.assert_allclose(item["oriented_box"]["center"], box[:3], atol=1e-4)
        np.testing.assert_allclose(item["oriented_box"]["size"], box[3:6], atol=1e-4)
        assert item["oriented_box"]["yaw"] == pytest.approx(box[6], abs=1e-4)
        c, s = math.cos(box[6]), math.sin(box[6])
        np.testing.assert_allclose(item["oriented_box"]["axes"], [[c, s, 0], [-s, c, 0], [0, 0, 1]], atol=1e-5)


def test_scene_outputs_deployment_files(tmp_path):
    result = random_result(seed=3)
    result.colors = torch.randint(0, 256, (result.num_points, 3), dtype=torch.uint8)
    plain = tmp_path / "plain"
    deployed = tmp_path / "deployed"
    plain.mkdir()
    deployed.mkdir()
    write_scene_outputs(result, None, plain, viewer=False)
    config = OutputConfig(score_threshold=0.2, min_points=30, non_overlapping=True, instance_plys=True,
                          panoptic=True, panoptic_min_score=0.0)
    write_scene_outputs(result, None, deployed, viewer=False, config=config)
    # defaults: every instance, overlapping, in the ScanNet files
    lines = (plain / "scannet/instance/scene_rand.txt").read_text().splitlines()
    assert len(lines) == result.num_instances
    expected = result.deployable(score_threshold=0.2, min_points=30, non_overlapping=True)
    lines = (deployed / "scannet/instance/scene_rand.txt").read_text().splitlines()
    assert len(lines) == expected.num_instances
    data = json.loads((deployed / "predictions.json").read_text())
    assert [d["id"] for d in data["instances"]] == expected.ids().tolist()
    plys = sorted((deployed / "instances").glob("*.ply"))
    assert len(plys) == expected.num_instances
    for k, instance_id in enumerate(expected.ids().tolist()):
        name = expected.label_names()[k].replace(" ", "_")
        v = PlyData.read(str(deployed / "instances" / f"{instance_id}_{name}.ply"))["vertex"]
        np.testing.assert_allclose(np.c_[v["x"], v["y"], v["z"]], expected.points[expected.masks[k]].numpy())
        np.testing.assert_array_equal(np.c_[v["red"], v["green"], v["blue"]],
                                      result.colors[expected.masks[k]].numpy())
    panoptic = np.loadtxt(deployed / "panoptic.txt", dtype=np.int64)
    np.testing.assert_array_equal(panoptic, expected.panoptic(min_score=0.0).numpy())
    assert sum(s["num_points"] for s in data["panoptic"]) == int((panoptic > 0).sum())
    assert not (plain / "panoptic.txt").exists() and not (plain / "instances").exists()

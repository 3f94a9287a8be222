"""Calibration statistics and the reference baselines of the synthetic benchmark."""

from __future__ import annotations

import numpy as np
import torch

from odinseg.data.scene import Scene
from odinseg.data.synthetic import LayoutConfig, generate_layout
from odinseg.data.synthetic.generator import scannet_intrinsics, split_segments
from odinseg.data.synthetic.pointcloud import hidden_mask, hidden_mask_reference, sample_surfaces
from odinseg.data.synthetic.stats import (
    class_guessing_accuracy,
    instance_views,
    oracle_segment_predictions,
    remove_planes,
    segment_purity,
    size_baseline_predictions,
)


def test_hidden_surface_removal_matches_the_reference():
    for seed, ceiling in ((0, False), (1, True)):
        layout = generate_layout(np.random.default_rng(seed), LayoutConfig(room_size=(3.0, 4.0), ceiling=ceiling))
        points, _, owner = sample_surfaces(layout, 0.05, np.random.default_rng(0))
        fast = hidden_mask(layout, points, owner)
        np.testing.assert_array_equal(fast, hidden_mask_reference(layout, points, owner))
        assert 0 < fast.mean() < 0.5


def test_segment_purity_and_split():
    segments = np.array([0, 0, 0, 1, 1, 2, 2, 2])
    instance = np.array([1, 1, 2, 3, 3, 0, 0, 4])
    purity = segment_purity(segments, instance)
    assert purity["num_segments"] == 3
    np.testing.assert_allclose(purity["crossing_segments"], 2 / 3)
    np.testing.assert_allclose(purity["crossing_points"], 2 / 8)
    split = split_segments(segments, instance)
    np.testing.assert_array_equal(split, [0, 0, 1, 2, 2, 3, 3, 4])
    assert segment_purity(split, instance)["crossing_points"] == 0


def test_oracle_predictions_take_each_segment_to_its_majority():
    segments = np.array([0, 0, 0, 1, 1, 2, 2])
    instance = np.array([5, 5, 6, 6, 6, 0, 0])
    semantic = np.array([3, 3, 5, 5, 5, 0, 0])
    preds = {label: mask for mask, label, _ in oracle_segment_predictions(segments, instance, semantic)}
    np.testing.assert_array_equal(preds[3], [1, 1, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(preds[5], [0, 0, 0, 1, 1, 0, 0])


def _scene_with_views():
    """Two object instances seen by two cameras: instance 2 lies fully inside view 0; instance
    3 crosses its border; view 1 looks away from both."""
    rng = np.random.default_rng(0)
    inside = rng.uniform(-0.1, 0.1, (50, 3)) + [0.0, 0.0, 2.0]
    crossing = rng.uniform(-0.1, 0.1, (50, 3)) + [1.3, 0.0, 2.0]
    crossing[:, 0] = np.linspace(1.0, 2.5, 50)
    points = np.concatenate([inside, crossing]).astype(np.float32)
    K = scannet_intrinsics(48, 64)
    poses = np.stack([np.eye(4), np.diag([-1.0, 1.0, -1.0, 1.0])])  # along +z; turned around
    instance_frames = np.zeros((2, 48, 64), dtype=np.int64)
    instance_frames[0, 20:26, 30:36] = 2
    instance_frames[0, 20:26, 50:64] = 3
    return Scene(rgb=np.zeros((2, 3, 48, 64), np.uint8), depth=np.ones((2, 48, 64), np.float32),
                 intrinsics=np.repeat(K[None], 2, 0).astype(np.float32), cam_to_world=poses.astype(np.float32),
                 instance=instance_frames, semantic=(instance_frames > 0) * 5, points=points,
                 colors=np.zeros((100, 3), np.uint8), semantic_points=np.full(100, 5),
                 instance_points=np.repeat([2, 3], 50))


def test_instance_views_counts_views_and_frustum_containment():
    views = instance_views(_scene_with_views(), min_pixels=20)
    assert views == {2: {"views": 1, "fully_inside": True}, 3: {"views": 1, "fully_inside": False}}
    assert instance_views(_scene_with_views(), min_pixels=40)[2]["views"] == 0


def _features_scene(offset: float, colors: tuple):
    """Two classes told apart by size (chairs small, beds long) with colours given per class."""
    rng = np.random.default_rng(int(offset * 10))
    points, sem, inst, rgb = [], [], [], []
    for k, (label, size, color) in enumerate(((5, (0.5, 0.5, 0.9), colors[0]), (4, (2.0, 1.5, 0.6), colors[1])) * 3):
        p = rng.uniform(0, 1, (200, 3)) * size + [k * 3.0 + offset, 0, 0]
        points.append(p)
        sem.append(np.full(200, label))
        inst.append(np.full(200, k + 1))
        rgb.append(np.tile(color, (200, 1)))
    points = np.concatenate(points).astype(np.float32)
    return Scene(rgb=np.zeros((1, 3, 8, 8), np.uint8), depth=np.ones((1, 8, 8), np.float32),
                 intrinsics=scannet_intrinsics(8, 8)[None].astype(np.float32),
                 cam_to_world=np.eye(4, dtype=np.float32)[None], points=points,
                 colors=np.concatenate(rgb).astype(np.uint8), semantic_points=np.concatenate(sem),
                 instance_points=np.concatenate(inst))


def test_class_guessing_separates_what_differs():
    scenes = [_features_scene(o, ((200, 0, 0), (200, 0, 0))) for o in (0.0, 0.3, 0.6)]
    accuracy = class_guessing_accuracy(scenes, k=3)
    assert accuracy["shape_only"] == 1.0
    assert accuracy["color_only"] <= 0.5  # identical colours: no better than chance
    assert accuracy["majority_class"] == 0.5 and accuracy["num_instances"] == 18


def test_plane_removal_and_size_baseline():
    g = np.arange(0, 3, 0.02)
    u, v = np.meshgrid(g, g)
    floor = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], 1)
    box = np.random.default_rng(1).uniform([1.0, 1.0, 0.05], [1.5, 1.5, 0.9], (3000, 3))
    points = np.concatenate([floor, box])
    normals = np.concatenate([np.tile([0, 0, 1.0], (len(floor), 1)),
                              np.random.default_rng(2).normal(size=(3000, 3))])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    removed = remove_planes(points, normals, np.random.default_rng(3))
    assert removed[: len(floor)].all() and removed[len(floor):].mean() < 0.05
    shapes = np.array([[0.5, 0.5, 0.85, 0.05, 0.9], [2.0, 1.4, 0.6, 0.0, 0.6]] * 3)
    labels = np.array([5, 4] * 3)
    preds = size_baseline_predictions(points, normals, shapes, labels, np.random.default_rng(4), k=3)
    assert len(preds) == 1
    mask, label, score = preds[0]
    assert label == 5 and score == 1.0 and mask[len(floor):].mean() > 0.95


def test_scene_statistics_of_a_generated_scene_are_in_range():
    from odinseg.data.synthetic import SynthConfig, generate
    from odinseg.data.synthetic.stats import scene_statistics

    config = SynthConfig(num_frames=6, height=48, width=64, point_spacing=0.05,
                         layout=LayoutConfig(room_size=(3.0, 4.0), min_objects=6, max_objects=10))
    generated = generate(0, 2, config)
    stats = scene_statistics(generated.scene, generated.raw_segments)
    assert 6 <= stats["num_object_instances"] <= 10
    assert 0.0 <= stats["never_fully_in_frame"] <= 1.0
    assert stats["segments"]["crossing_points"] == 0.0
    assert stats["raw_segments"]["crossing_points"] < 0.05
    assert torch.is_tensor(generated.scene.points)

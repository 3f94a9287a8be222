"""Training data: frame sampling, batch sampler, ground truth, augmentations (analytic checks)."""

from __future__ import annotations

import colorsys
import dataclasses
import math

import numpy as np
import pytest
import torch
from _train_fixtures import FX, HEIGHT_M, make_floor_scene, region_labels, write_dataset

from odinseg.data.classes import scannet20
from odinseg.data.splits import list_scenes
from odinseg.geometry import unproject
from odinseg.train.augment import (
    AugmentConfig,
    augment_scene,
    augment_views,
    color_jitter,
    hsv_to_rgb,
    restrict_targets,
    rgb_to_hsv,
    sample_scene_transform,
)
from odinseg.train.data import (
    DataConfig,
    ImageDataset,
    SceneDataset,
    collate,
    drop_cameras,
    instance_targets_2d,
    instance_targets_3d,
    sample_frame_indices,
)
from odinseg.train.distributed import GlobalBatchSampler, SampleKey


def test_frame_indices_wrap_at_the_end():
    for seed in range(20):
        rng = np.random.default_rng(seed)
        indices = sample_frame_indices(10, 6, 4, rng)
        steps = np.diff(indices) % 10
        assert len(indices) == 6 and len(set(steps.tolist())) == 1 and 1 <= steps[0] <= 4
    seen = {tuple(sample_frame_indices(10, 3, 4, np.random.default_rng(s))[:2]) for s in range(200)}
    assert (9, 0) in seen or (8, 0) in seen  # wrapping happens
    kept = drop_cameras(np.arange(10, 20), 4, np.random.default_rng(0))
    assert len(kept) == 4 and list(kept) == sorted(kept) and set(kept) <= set(range(10, 20))
    assert list(drop_cameras(np.arange(5), 0, np.random.default_rng(0))) == list(range(5))


def test_global_batches_split_across_ranks():
    single = GlobalBatchSampler(7, 4, seed=3, camera_drop=(0.5, 5))
    ranks = [GlobalBatchSampler(7, 2, seed=3, rank=r, world_size=2, camera_drop=(0.5, 5)) for r in range(2)]
    for k in range(6):
        assert single.batch(k) == ranks[0].batch(k) + ranks[1].batch(k)
        assert len({key.num_views for key in single.batch(k)}) == 1  # one camera-drop count per batch
    # every epoch is a permutation; resuming at batch k continues the stream
    items = [key.index for k in range(7) for key in single.batch(k)]
    assert sorted(items[:7]) == list(range(7)) and sorted(items[7:14]) == list(range(7))
    resumed = iter(GlobalBatchSampler(7, 4, seed=3, start=4, camera_drop=(0.5, 5)))
    assert next(resumed) == single.batch(4)
    drops = [single.batch(k)[0].num_views for k in range(200)]
    assert 0.3 < np.mean([d > 0 for d in drops]) < 0.7 and max(drops) <= 5


def test_instance_targets_vs_brute_force():
    scene = make_floor_scene()
    targets = instance_targets_3d(scene, scannet20())
    classes = scannet20()
    instance = scene.instance_points.tolist()
    semantic = scene.semantic_points.tolist()
    ids = sorted({i for i in instance if i > 0})
    expected_classes = [classes.index_of(semantic[instance.index(i)]) for i in ids]
    assert targets.classes.tolist() == expected_classes
    for m, inst in enumerate(instance):
        assert int(targets.point_instance[m]) == (ids.index(inst) if inst > 0 else -1)
    # labels outside the class list are void (ceiling = 22 is not a ScanNet-20 class)
    scene.semantic_points[scene.instance_points == 2] = 22
    void = instance_targets_3d(scene, classes)
    assert len(void.classes) == len(ids) - 1 and (void.point_instance[scene.instance_points == 2] == -1).all()
    frame = instance_targets_2d(scene.instance[0], scene.semantic[0], classes)
    assert frame.masks.shape[1:] == scene.instance.shape[1:]
    assert sum(int(m.sum()) for m in frame.masks) == int((scene.instance[0] > 0).sum())


def test_colour_conversions_and_jitter():
    rng = np.random.default_rng(0)
    rgb = torch.from_numpy(rng.uniform(0, 1, (3, 4, 5)))
    hsv = rgb_to_hsv(rgb)
    for i in range(4):
        for j in range(5):
            expected = colorsys.rgb_to_hsv(*rgb[:, i, j].tolist())
            assert hsv[:, i, j].tolist() == pytest.approx(expected, abs=1e-9)
    torch.testing.assert_close(hsv_to_rgb(hsv), rgb)
    image = torch.from_numpy(rng.integers(0, 256, (3, 6, 7), dtype=np.uint8))
    assert torch.equal(color_jitter(image, (0.0, 0.0, 0.0, 0.0), rng), image)
    bright = color_jitter(image, (0.4, 0.0, 0.0, 0.0), np.random.default_rng(1))
    factor = np.random.default_rng(1)
    factor.permutation(4)
    expected = (image.float() / 255 * factor.uniform(0.6, 1.4)).clamp(0, 1).mul(255).round().to(torch.uint8)
    assert torch.equal(bright, expected)


def _check_views_see_the_floor(scene, transform=None):
    """Every valid pixel unprojects onto the floor at the right labelled region."""
    xyz, valid = unproject(scene.depth.double(), scene.intrinsics.double(), scene.cam_to_world.double())
    points = xyz[valid]
    if transform is not None:  # back to the original world frame
        T = torch.from_numpy(transform)
        points = (points - T[:3, 3]) @ torch.linalg.inv(T[:3, :3]).T
    assert float(points[:, 2].abs().max()) < 1e-3
    semantic, _ = region_labels(points[:, :2].numpy())
    labels = scene.semantic[valid].numpy()
    assert np.mean(semantic == labels) > 0.97  # pixel-centre rounding at region borders


def test_frame_augmentation_keeps_cameras_consistent():
    scene = make_floor_scene(hw=(48, 64))
    config = AugmentConfig(crop_size=40, scale_jitter_prob=1.0, scale_range=(0.5, 1.5))
    augmented = augment_views(scene, config, np.random.default_rng(3))
    assert augmented.rgb.shape[2:] == (40, 40) and augmented.depth.shape[1:] == (40, 40)
    assert not torch.equal(augmented.intrinsics, scene.intrinsics)
    _check_views_see_the_floor(augmented)
    # padding: image 128, depth 0, labels 0
    padded = augment_views(scene, AugmentConfig(crop_size=80, scale_jitter_prob=0.0, color_jitter_prob=0.0),
                           np.random.default_rng(0))
    assert (padded.depth[:, 48:] == 0).all() and (padded.rgb[:, :, :, 64:] == 128).all()
    assert torch.equal(padded.rgb[:, :, :48, :64], scene.rgb) and (padded.instance[:, 48:] == 0).all()


def test_3d_augmentation_moves_everything_together():
    scene = make_floor_scene(hw=(32, 40))
    config = AugmentConfig(crop_size=0, color_jitter_prob=0.0, target_radius=0.0)
    T = sample_scene_transform(scene.points, config, np.random.default_rng(5))
    scale = np.cbrt(np.linalg.det(T[:3, :3]))
    assert 0.9 <= scale <= 1.1
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T / scale**2, np.eye(3), atol=1e-12)
    tilt = math.degrees(math.acos(np.clip((T[:3, :3] / scale)[2, 2], -1, 1)))
    assert tilt <= 2 * 7.5 + 1e-6  # x and y rotations within +-pi/24 each
    augmented = augment_scene(scene, config, np.random.default_rng(5))
    # the applied transform, recovered from view 0: depth scales by s, poses become T @ P / s
    scale = float(augmented.depth[0, 0, 0] / scene.depth[0, 0, 0])
    assert 0.9 <= scale <= 1.1
    applied = (augmented.cam_to_world[0].double() @ torch.diag(torch.tensor([scale, scale, scale, 1.0],
               dtype=torch.float64)) @ torch.linalg.inv(scene.cam_to_world[0].double())).numpy()
    expected = scene.points.double() @ torch.from_numpy(applied[:3, :3]).T + torch.from_numpy(applied[:3, 3])
    torch.testing.assert_close(augmented.points.double(), expected, atol=1e-4, rtol=0)
    np.testing.assert_allclose(applied[:3, :3] @ applied[:3, :3].T / scale**2, np.eye(3), atol=1e-5)
    _check_views_see_the_floor(augmented, applied)
    assert torch.equal(augmented.instance_points, scene.instance_points)


def test_targets_restricted_to_what_the_views_see():
    scene = make_floor_scene(hw=(32, 40)).select_views([0])
    restricted = restrict_targets(scene, 0.03, stride=4)
    xyz, valid = unproject(scene.depth, scene.intrinsics, scene.cam_to_world, stride=4)
    sensor = xyz[valid].double()
    distance = torch.cdist(scene.points.double(), sensor).min(1).values
    keep = distance <= 0.03
    assert 0 < int(keep.sum()) < scene.num_points
    torch.testing.assert_close(restricted.points, scene.points[keep])
    assert torch.equal(restricted.segments, scene.segments[keep])
    # the footprint of one view: 40 x 32 pixels at FX px/m-per-depth
    half_width = (40 / 2) * HEIGHT_M / FX
    assert float(restricted.points[:, 0].max() - restricted.points[:, 0].min()) <= 2 * half_width + 0.1


def test_datasets_and_collate(tmp_path):
    root = write_dataset(tmp_path / "data", num_train=2, num_val=1, hw=(24, 32))
    assert [p.name for p in list_scenes(root, "train")] == ["floor00", "floor01"]
    assert [p.name for p in list_scenes(root, "val")] == ["floor02"]
    config = DataConfig(root=str(root), num_frames=3, max_stride=2)
    augment = AugmentConfig(crop_size=32)
    dataset = SceneDataset(list_scenes(root, "train"), scannet20(), config, augment)
    key = SampleKey(index=1, seed=42, num_views=2)
    sample = dataset[key]
    again = dataset[key]
    assert torch.equal(sample.scene.rgb, again.scene.rgb) and torch.equal(sample.scene.points, again.scene.points)
    assert sample.scene.num_views == 2 and sample.scene.rgb.shape[2:] == (32, 32)
    assert sample.targets.point_instance.shape == (sample.scene.num_points,)
    batch = collate([sample, dataset[SampleKey(0, 7, 0)]])
    assert batch.mode == "3d" and batch.inputs.view_offsets.tolist() == [0, 2, 5] and batch.seeds == [42, 7]
    images = ImageDataset(list_scenes(root, "train"), scannet20(), config, augment)
    batch_2d = collate([images[SampleKey(0, 1, 0)], images[SampleKey(1, 2, 0)]])
    assert batch_2d.mode == "2d" and batch_2d.inputs.rgb.shape == (2, 3, 32, 32)
    assert all(t.masks.shape[1:] == (32, 32) for t in batch_2d.targets)


def test_3d_samples_draw_again_when_a_window_has_no_depth(tmp_path):
    """Frames without any depth (a close sweep under the sensor's range): a window of only such
    frames is drawn again from the same stream; a window with depth is the sample it was; a
    scene with no depth at all is a one-line error naming it."""
    from PIL import Image

    from odinseg.errors import InputError

    root = write_dataset(tmp_path / "data", num_train=2, num_val=0, hw=(24, 32), num_views=8)
    folders = list_scenes(root, "train")
    blind = {0, 1, 2}  # frames of scene 0 whose depth reads 0 everywhere
    for frame in blind:
        path = folders[0] / "depth" / f"{frame}.png"
        Image.fromarray(np.zeros(np.asarray(Image.open(path)).shape, np.uint16)).save(path)
    config = DataConfig(root=str(root), num_frames=2, max_stride=1)
    augment = AugmentConfig(crop_size=32)
    dataset = SceneDataset(folders, scannet20(), config, augment)
    redrawn = 0
    for seed in range(40):
        key = SampleKey(index=0, seed=seed, num_views=1)
        sample = dataset[key]
        assert bool((sample.scene.depth > 0).any()), seed
        rng = np.random.default_rng(seed)
        first = drop_cameras(sample_frame_indices(8, 2, 1, rng), 1, rng)
        if set(first.tolist()) <= blind:
            redrawn += 1
            assert sample.scene.frame_ids != [int(i) for i in first]
        else:
            assert sample.scene.frame_ids == [int(i) for i in first], seed
    assert redrawn >= 5  # the test can tell: many first windows saw nothing
    for frame in range(8):
        path = folders[1] / "depth" / f"{frame}.png"
        Image.fromarray(np.zeros(np.asarray(Image.open(path)).shape, np.uint16)).save(path)
    with pytest.raises(InputError, match=r"floor01: no valid depth in 8 sampled frame windows"):
        dataset[SampleKey(index=1, seed=0, num_views=0)]


def test_samples_read_only_their_frames_and_equal_whole_scene_samples(tmp_path, monkeypatch):
    # reference: the whole scene read, then the sample's views selected (what the loader did before)
    from odinseg.data import scannet

    root = write_dataset(tmp_path / "data", num_train=2, num_val=0, hw=(24, 32), num_views=8)
    folders = list_scenes(root, "train")
    config = DataConfig(root=str(root), num_frames=3, max_stride=2, cache_scenes=1)
    augment = AugmentConfig(crop_size=32)
    whole = [scannet.read_scannet_scene(folder) for folder in folders]
    read_colours = []
    original = scannet.read_color_image
    monkeypatch.setattr(scannet, "read_color_image", lambda path: read_colours.append(path) or original(path))

    scenes_3d = SceneDataset(folders, scannet20(), config, augment)
    for key in (SampleKey(1, 42, 2), SampleKey(0, 7, 0), SampleKey(1, 3, 0)):
        read_colours.clear()
        sample = scenes_3d[key]
        rng = np.random.default_rng(key.seed)
        indices = drop_cameras(sample_frame_indices(8, 3, 2, rng), key.num_views, rng)
        expected = augment_scene(whole[key.index].select_views(torch.from_numpy(indices)), augment, rng)
        assert len(read_colours) == len(set(indices.tolist())) < 8  # only the sample's frames
        assert sample.scene.frame_ids == expected.frame_ids and sample.scene.scene_id == expected.scene_id
        for name in ("rgb", "depth", "intrinsics", "cam_to_world", "points", "segments", "instance_points"):
            assert torch.equal(getattr(sample.scene, name), getattr(expected, name)), name
        targets = instance_targets_3d(expected, scannet20())
        assert torch.equal(sample.targets.point_instance, targets.point_instance)
        assert torch.equal(sample.targets.classes, targets.classes)

    meshes = []
    original_mesh = scannet.read_mesh
    monkeypatch.setattr(scannet, "read_mesh", lambda path: meshes.append(path) or original_mesh(path))
    uncached = SceneDataset(folders, scannet20(), dataclasses.replace(config, cache_scenes=0), augment)
    uncached[SampleKey(1, 42, 2)]
    uncached[SampleKey(1, 42, 2)]
    assert len(meshes) == 2  # no cache: the mesh is read once per sample

    images = ImageDataset(folders, scannet20(), config, augment)
    for key in (SampleKey(0, 5, 0), SampleKey(1, 11, 0)):
        read_colours.clear()
        sample = images[key]
        rng = np.random.default_rng(key.seed)
        view = int(rng.integers(0, 8))
        frame = augment_views(whole[key.index].select_views([view]), augment, rng)
        assert len(read_colours) == 1 and torch.equal(sample.rgb, frame.rgb[0])
        targets = instance_targets_2d(frame.instance[0], frame.semantic[0], scannet20())
        assert torch.equal(sample.targets.masks, targets.masks) and torch.equal(sample.targets.classes,
                                                                                targets.classes)

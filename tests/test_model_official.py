"""token_mode "official": the official ODIN token semantics, checked against an independent
re-derivation of the official pipeline (odin/modeling/backproject/backproject.py): full
resolution unprojection of the inpainted depth, xyz padded with zeros, nearest resampling
per stride, voxel keys round(xyz / size) in world coordinates, means per voxel."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
import torch
from torch.nn import functional as F

from odinseg.errors import InputError
from odinseg.model.batch import SceneBatch
from odinseg.model.odin import ODIN
from tests.test_model_odin import tiny_config

H, W = 30, 44  # padded to 32 x 64: 2 padding rows, 20 padding columns
STRIDES = (4, 8, 16, 32)


def official_model(seed: int = 0, token_mode: str = "official") -> ODIN:
    torch.manual_seed(seed)
    return ODIN(dataclasses.replace(tiny_config(), token_mode=token_mode)).eval()


def holey_scene(num_views: int = 3, seed: int = 0, *, shift=(0.0, 0.0, 0.0), points: int = 0) -> SceneBatch:
    """Cameras 1.5-1.8 m above a bumpy floor, depth in whole millimetres (as a 16-bit PNG
    gives it), with a hole patch and a hole row in every view and one view without depth."""
    gen = torch.Generator().manual_seed(seed)
    rgb = torch.randint(0, 256, (num_views, 3, H, W), dtype=torch.uint8, generator=gen)
    depth = torch.round((1.5 + 0.3 * torch.rand(num_views, H, W, generator=gen)) * 1000) / 1000
    depth[:, 5:10, 8:15] = 0
    depth[:, 20] = 0
    depth[-1] = 0
    K = torch.tensor([[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]]).expand(num_views, 3, 3)
    pose = torch.eye(4).repeat(num_views, 1, 1)
    pose[:, 0, 3] = torch.arange(num_views) * 0.125 + shift[0]
    pose[:, 1, 3] = shift[1]
    pose[:, 2, 3] = shift[2]
    fields = {}
    if points:
        p = torch.stack([torch.rand(points, generator=gen) * 0.5 - 0.25, torch.rand(points, generator=gen) * 0.4 - 0.2,
                         1.5 + 0.3 * torch.rand(points, generator=gen)], 1)
        fields = {"points": p + torch.tensor(shift), "point_offsets": torch.tensor([0, points])}
    return SceneBatch(rgb=rgb, depth=depth, intrinsics=K.clone(), cam_to_world=pose,
                      view_offsets=torch.tensor([0, num_views]), **fields)


def official_inpaint(depth: np.ndarray) -> np.ndarray:
    """The official preprocessing: millimetres as float32, cv2 Telea radius 5, int32 cast."""
    out = []
    for frame in depth:
        mm = np.round(frame * 1000).astype(np.float32)
        holes = mm == 0
        if holes.any() and not holes.all():
            filled = cv2.inpaint(mm, holes.astype(np.uint8), 5, cv2.INPAINT_TELEA)
            mm[holes] = filled[holes]
        out.append(mm.astype(np.int32).astype(np.float64) / 1000)
    return np.stack(out)


def reference_levels(batch: SceneBatch, padded: tuple[int, int]):
    """Per stride: world xyz of every padded pixel [V*h*w,3] and voxel ids [V*h*w]."""
    depth = official_inpaint(batch.depth.numpy())
    views = depth.shape[0]
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    K = batch.intrinsics.double().numpy()
    pose = batch.cam_to_world.double().numpy()
    xyz = np.zeros((views, *padded, 3))
    for i in range(views):
        z = depth[i]
        cam = np.stack([(u - K[i, 0, 2]) * z / K[i, 0, 0], (v - K[i, 1, 2]) * z / K[i, 1, 1], z], -1)
        xyz[i, :H, :W] = cam @ pose[i, :3, :3].T + pose[i, :3, 3]
    out = {}
    for stride, size in zip(STRIDES, (0.02, 0.04, 0.08, 0.16)):
        maps = F.interpolate(torch.from_numpy(xyz).permute(0, 3, 1, 2), size=(padded[0] // stride, padded[1] // stride),
                             mode="nearest").permute(0, 2, 3, 1).reshape(-1, 3).numpy()
        keys = np.round(maps / size).astype(np.int64)
        out[stride] = (maps, np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1))
    return out


def test_levels_match_the_official_pipeline():
    model = official_model()
    batch = holey_scene(shift=(2.3, -1.1, 0.7))
    levels, origins, _ = model._levels(batch, (32, 64))
    assert torch.equal(origins, torch.zeros(1, 3, dtype=origins.dtype))
    reference = reference_levels(batch, (32, 64))
    for stride in STRIDES:
        level, (xyz, voxel) = levels[stride], reference[stride]
        assert bool(level.pixel_valid.all())  # every pixel is a token: holes, padding, empty view
        np.testing.assert_allclose(level.pixel_xyz.numpy(), xyz, atol=1e-5)
        ours = level.pixel_to_voxel.numpy()
        pairs = np.unique(np.stack([ours, voxel], 1), axis=0)
        assert len(pairs) == level.num_voxels == voxel.max() + 1  # the same partition of the pixels
        means = np.stack([np.bincount(voxel, xyz[:, c]) / np.bincount(voxel) for c in range(3)], 1)
        np.testing.assert_allclose(level.voxel_xyz.numpy()[pairs[:, 0]], means[pairs[:, 1]], atol=1e-5)
    padding = reference[4][0].reshape(3, 8, 16, 3)[:, :, 11:]  # columns 44..63 of the padded image
    assert (padding == 0).all()


def test_decoder_position_encoding_sees_every_pixel_in_world_xyz():
    model = official_model()
    batch = holey_scene(shift=(2.3, -1.1, 0.7))
    features = model.forward_features(batch)
    reference = reference_levels(batch, (32, 64))
    for level, stride in zip(features.levels, (32, 16, 8)):
        xyz = reference[stride][0]
        assert level.pixel_xyz.shape[0] == xyz.shape[0] == 3 * (32 // stride) * (64 // stride)
        np.testing.assert_allclose(level.pixel_xyz.numpy(), xyz, atol=1e-5)


def test_official_mode_is_world_frame_ours_is_translation_invariant():
    """A 16 cm shift changes nothing in our frame; the official decoder encodes world xyz."""
    outputs = {}
    for mode in ("valid", "official"):
        model = official_model(token_mode=mode)
        with torch.no_grad():
            outputs[mode] = [model(holey_scene(shift=s, points=80)).class_logits[-1]
                             for s in ((0.0, 0.0, 0.0), (0.32, -0.16, 0.48))]
    torch.testing.assert_close(outputs["valid"][0], outputs["valid"][1], atol=1e-4, rtol=0)
    assert (outputs["official"][0] - outputs["official"][1]).abs().max() > 1e-3


def test_modes_differ_only_through_the_token_semantics(monkeypatch):
    """Same weights: without holes or padding and with the scene at a multiple of 16 cm whose
    internal origin is the world origin, both modes see identical tokens; what is left is how
    levels under k voxels fill their neighbour lists (the coarse levels of this small scene)."""
    gen = torch.Generator().manual_seed(3)
    depth = 1.5 + 0.3 * torch.rand(2, 32, 64, generator=gen)
    K = torch.tensor([[40.0, 0, 31.5], [0, 40.0, 15.5], [0, 0, 1]]).expand(2, 3, 3).clone()
    pose = torch.eye(4).repeat(2, 1, 1)
    pose[:, :3, 3] = torch.tensor([[1.0, 0.6, 0.0], [1.125, 0.6, 0.0]])
    batch = SceneBatch(rgb=torch.randint(0, 256, (2, 3, 32, 64), dtype=torch.uint8, generator=gen), depth=depth,
                       intrinsics=K, cam_to_world=pose, view_offsets=torch.tensor([0, 2]))
    valid_model, official = official_model(token_mode="valid"), official_model()
    levels, origins, _ = valid_model._levels(batch, (32, 64))
    assert (origins != 0).any()
    with torch.no_grad():
        ours = valid_model(batch).class_logits
        theirs = official(batch).class_logits
    assert (ours - theirs).abs().max() > 1e-3  # our frame is shifted: the decoder encoding differs
    batch.cam_to_world[:, :3, 3] -= origins[0].float()  # a multiple of 16 cm: exact, our origin now 0
    assert (valid_model._levels(batch, (32, 64))[1] == 0).all()
    with torch.no_grad():
        theirs = official(batch).class_logits
        assert (valid_model(batch).class_logits - theirs).abs().max() > 1e-3  # masked vs filled short lists
        import odinseg.model.odin as odin_module

        build = odin_module.build_voxel_level
        monkeypatch.setattr(odin_module, "build_voxel_level", lambda *a, **kw: build(*a, **{**kw, "knn_rule": "knnquery"}))
        torch.testing.assert_close(valid_model(batch).class_logits, theirs, atol=1e-4, rtol=0)


def test_targets_without_points_are_the_real_readings():
    """Padding (world 0) and unfilled holes are tokens, never target points."""
    model = official_model()
    batch = holey_scene(shift=(4.0, 0.0, 0.0))
    with torch.no_grad():
        out = model(batch)
    targets = out.target_points[0]
    assert targets.shape[0] > 0 and (targets[:, 2] > 1.4).all()  # padding and camera centres: z = 0
    reference = reference_levels(batch, (32, 64))[4][0].reshape(3, 8, 16, 3)[:, :8, :11]
    readings = reference[:2][official_inpaint(batch.depth.numpy())[:2, ::4, ::4] > 0]
    assert targets.shape[0] == len(np.unique(np.round(readings / 0.02).astype(np.int64), axis=0))
    assert torch.isfinite(out.class_logits).all() and torch.isfinite(out.mask_logits[0]).all()


def test_scene_without_any_depth_runs_in_official_mode():
    """Official semantics: no reading anywhere still makes tokens (camera centres, padding)."""
    batch = holey_scene(points=20)
    batch.depth.zero_()
    with torch.no_grad():
        out = official_model()(batch)
    assert torch.isfinite(out.class_logits).all()


def test_bad_token_mode_is_an_input_error():
    with pytest.raises(InputError, match="token_mode"):
        ODIN(dataclasses.replace(tiny_config(), token_mode="world"))


def test_segmenter_scores_official_models_over_points():
    """Official mode: an instance's score averages the sigmoid over target points (as
    inference_scannet_ghost does), not over segments; masks and classes are unchanged."""
    from odinseg.data.classes import ClassList
    from odinseg.data.scene import Scene
    from odinseg.inference.api import Segmenter, SegmenterConfig
    from odinseg.model.postprocess import instances_from_logits

    batch = holey_scene(points=80)
    gen = torch.Generator().manual_seed(5)
    segments = torch.randint(0, 6, (80,), generator=gen)
    scene = Scene(rgb=batch.rgb, depth=batch.depth, intrinsics=batch.intrinsics, cam_to_world=batch.cam_to_world,
                  points=batch.points, segments=segments)
    classes = ClassList(name="five", ids=(1, 2, 3, 4, 5), names=("a", "b", "c", "d", "e"),
                        instance_ids=(1, 2, 3, 4, 5))
    model = official_model()
    segmenter = Segmenter(model, classes, config=SegmenterConfig(short_edge=None, superpoints=False))
    result = segmenter.segment_scene(scene)
    with torch.no_grad():
        out = model(dataclasses.replace(batch, segments=segments))
    per_point = out.mask_logits[0][-1][:, out.point_to_token[0]]
    masks, model_classes, scores = instances_from_logits(out.class_logits[-1, 0], per_point)
    order = torch.argsort(-scores, stable=True)
    torch.testing.assert_close(result.scores, scores[order], atol=1e-6, rtol=0)
    assert torch.equal(result.masks, masks[order])
    per_token = instances_from_logits(out.class_logits[-1, 0], out.mask_logits[0][-1])[2]
    assert (per_token.sort().values - scores.sort().values).abs().max() > 1e-4  # segments weigh differently


def test_short_neighbour_lists_fill_with_the_first_voxel_only_in_official_mode():
    """A level under k voxels (stride 32 here): official mode fills the missing slots with the
    scene's first voxel (pointops2 knnquery), ours leaves them out (-1); tests/test_model_fusion.py
    checks both semantics against a per-token reference."""
    batch = holey_scene()
    for mode, rule in (("official", "knnquery"), ("valid", "exact")):
        levels, _, _ = official_model(token_mode=mode)._levels(batch, (32, 64))
        assert {level.knn_rule for level in levels.values()} == {rule}
        coarse = levels[32]
        neighbors = coarse.neighbors(coarse.num_voxels + 3)
        if mode == "official":
            assert (neighbors >= 0).all() and (neighbors[:, -3:] == 0).all()  # one scene: voxel 0
        else:
            assert (neighbors[:, -3:] == -1).all() and (neighbors[:, :-3] >= 0).all()


def test_official_mode_batch_of_two_equals_each_scene_alone():
    """Two scenes in one batch (3 and 2 views, their own shifts and target points) give each
    scene's one-scene outputs: voxels, kNN, the short-list fill (each scene's own first voxel;
    the coarse levels here are under k voxels), GroupNorms and the decoder stay per scene.
    float64: equal up to summation order (measured 1.6e-14 on logits of magnitude 1.6; bound 1e-10)."""
    a = holey_scene(3, seed=0, shift=(0.4, -0.2, 0.0), points=40)
    b = holey_scene(2, seed=1, shift=(-1.3, 0.9, 0.2), points=30)
    batch = SceneBatch(rgb=torch.cat([a.rgb, b.rgb]), depth=torch.cat([a.depth, b.depth]),
                       intrinsics=torch.cat([a.intrinsics, b.intrinsics]),
                       cam_to_world=torch.cat([a.cam_to_world, b.cam_to_world]),
                       view_offsets=torch.tensor([0, 3, 5]), points=torch.cat([a.points, b.points]),
                       point_offsets=torch.tensor([0, 40, 70]))
    model = official_model().double()
    levels, _, _ = model._levels(batch, (32, 64))
    coarse = levels[32]
    assert coarse.voxel_offsets.diff().max() < 8  # short lists in both scenes: filled per scene
    fill = coarse.neighbors(8)[:, -1]
    assert fill.tolist() == [0] * int(coarse.voxel_offsets[1]) + [int(coarse.voxel_offsets[1])] * int(
        coarse.voxel_offsets.diff()[1])
    with torch.no_grad():
        both, alone = model(batch), [model(a), model(b)]
    for scene, out in enumerate(alone):
        torch.testing.assert_close(both.class_logits[:, scene], out.class_logits[:, 0], atol=1e-10, rtol=0)
        torch.testing.assert_close(both.mask_logits[scene], out.mask_logits[0], atol=1e-10, rtol=0)

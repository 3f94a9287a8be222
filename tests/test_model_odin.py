"""ODIN end to end on a tiny config: shapes, empty depth, gradients, 2D/3D separation,
translation / view-order / batching invariance, fusion ablations and golden outputs."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from odinseg.errors import InputError
from odinseg.model.batch import ImageBatch, SceneBatch
from odinseg.model.odin import ODIN, ODINConfig
from odinseg.model.presets import odin_tiny

H, W = 32, 48  # padded to 32 x 64


def tiny_config(**fusion) -> ODINConfig:
    config = odin_tiny(num_classes=5, dim=32)
    config.pixel_decoder.num_layers = 1
    config.pixel_decoder.ffn_dim = 64
    config.fusion.ffn_dim = 64
    config.decoder = dataclasses.replace(config.decoder, num_queries=6, layers=3, ffn_dim=64)
    config.fusion = dataclasses.replace(config.fusion, **fusion)
    return config


def tiny_model(seed: int = 0, **fusion) -> ODIN:
    torch.manual_seed(seed)
    return ODIN(tiny_config(**fusion)).eval()


@pytest.fixture(scope="module")
def model() -> ODIN:
    """The tiny model in eval mode, shared by the tests that do not train it."""
    return tiny_model()


def make_views(num_views: int, seed: int, *, origin=(0.0, 0.0, 0.0)) -> dict[str, torch.Tensor]:
    """Cameras looking down +z at a bumpy floor 1.5 m away, shifted along x. Pose
    translations are multiples of 1/64 m so that moving them by 4 m is exact in float32."""
    gen = torch.Generator().manual_seed(seed)
    rgb = torch.randint(0, 256, (num_views, 3, H, W), dtype=torch.uint8, generator=gen)
    depth = 1.5 + 0.3 * torch.rand(num_views, H, W, generator=gen)
    K = torch.tensor([[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]]).expand(num_views, 3, 3)
    pose = torch.eye(4).repeat(num_views, 1, 1)
    pose[:, 0, 3] = torch.arange(num_views) * 0.125 + origin[0]
    pose[:, 1, 3] = origin[1]
    pose[:, 2, 3] = origin[2]
    return {"rgb": rgb, "depth": depth, "intrinsics": K.clone(), "cam_to_world": pose}


def scene_batch(view_counts=(3,), seed=0, *, points_per_scene=None, segments=False, origin=(0.0, 0.0, 0.0)):
    scenes = [make_views(n, seed + i, origin=origin) for i, n in enumerate(view_counts)]
    fields = {k: torch.cat([s[k] for s in scenes]) for k in scenes[0]}
    fields["view_offsets"] = torch.tensor([0, *view_counts]).cumsum(0)
    if points_per_scene:
        gen = torch.Generator().manual_seed(seed + 100)
        pts = []
        for n in points_per_scene:
            p = torch.stack([torch.rand(n, generator=gen) * 0.5 - 0.25, torch.rand(n, generator=gen) * 0.4 - 0.2,
                             1.5 + 0.3 * torch.rand(n, generator=gen)], 1)
            pts.append(torch.round(p * 4096) / 4096 + torch.tensor(origin))  # dyadic: exact under +-4 m
        fields["points"] = torch.cat(pts)
        fields["point_offsets"] = torch.tensor([0, *points_per_scene]).cumsum(0)
        if segments:
            fields["segments"] = torch.randint(0, 12, (sum(points_per_scene),), generator=gen)
    return SceneBatch(**fields)


def test_shapes_2d_and_3d(model):
    with torch.no_grad():
        out2d = model(ImageBatch(torch.zeros(2, 3, H, W, dtype=torch.uint8)))
        out3d = model(scene_batch((2, 3), points_per_scene=(50, 70), segments=True))
        sensor = model(scene_batch((2,)))
    assert out2d.class_logits.shape == (4, 2, 6, 6)
    assert out2d.mask_logits.shape == (4, 2, 6, 8, 16) and out2d.padded_hw == (32, 64)
    assert out2d.image_hw == (H, W) and not out2d.is_3d
    assert out3d.class_logits.shape == (4, 2, 6, 6) and out3d.is_3d
    for b, m in enumerate((50, 70)):
        tokens = out3d.mask_logits[b]
        assert tokens.shape[:2] == (4, 6)
        p2t = out3d.point_to_token[b]
        assert p2t.shape == (m,) and int(p2t.max()) == tokens.shape[2] - 1 and int(p2t.min()) == 0
        assert out3d.target_points[b].shape == (m, 3)
    # without points the tokens are the 2 cm voxels of the sensor cloud
    assert sensor.point_to_token[0].tolist() == list(range(sensor.mask_logits[0].shape[2]))
    assert sensor.target_points[0].shape == (sensor.mask_logits[0].shape[2], 3)


def test_empty_depth_views_and_empty_levels_give_finite_outputs():
    model = tiny_model()
    batch = scene_batch((3, 2), points_per_scene=(40, 40), segments=True)
    depth = batch.depth.clone()
    depth[1] = 0.0  # a view without any reading
    depth[2] = float("nan")  # and one with only NaN
    # scene 1: readings only on rows 4 mod 8: stride-4 samples exist, strides 8/16/32 have none
    rows = torch.arange(H) % 8 == 4
    depth[3:] = torch.where(rows[None, :, None], depth[3:], torch.zeros(()))
    batch = dataclasses.replace(batch, depth=depth)
    for training in (False, True):
        model.train(training)
        out = model(batch)
        assert torch.isfinite(out.class_logits).all()
        assert all(torch.isfinite(m).all() for m in out.mask_logits)
    loss = out.class_logits.sum() + sum(m.sum() for m in out.mask_logits)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    # a batch whose only scene has no token at strides 8/16/32
    alone = dataclasses.replace(scene_batch((2,)), depth=depth[3:])
    with torch.no_grad():
        out = model.eval()(alone)
    assert torch.isfinite(out.class_logits).all() and torch.isfinite(out.mask_logits[0]).all()


def test_scene_without_depth_is_an_input_error(model):
    batch = scene_batch((2,))
    with pytest.raises(InputError, match="no valid depth"):
        model(dataclasses.replace(batch, depth=torch.zeros_like(batch.depth)))
    with pytest.raises(InputError, match="SceneBatch"):
        model(ImageBatch(batch.rgb), mode="3d")


def _loss(out) -> torch.Tensor:
    masks = out.mask_logits if out.is_3d else [out.mask_logits]
    return out.class_logits.square().mean() + sum(m.square().mean() for m in masks)


def test_every_parameter_gets_a_gradient_and_2d_leaves_3d_layers_alone():
    model = tiny_model().train()
    _loss(model(scene_batch((2, 1), points_per_scene=(30, 30), segments=True))).backward()
    # (a gradient may be exactly 0 at init: Deformable-DETR zero-initialises the offset and
    # weight projections, so e.g. the pixel decoder's level embedding gets 0 at first)
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, f"no gradient in 3D mode: {missing}"
    three_d = {id(p) for m in model.three_d_modules() for p in m.parameters()}
    zero = [n for n, p in model.named_parameters() if id(p) in three_d and p.grad.abs().sum() == 0]
    assert not zero, f"3D layers with a zero gradient: {zero}"

    model.zero_grad(set_to_none=True)
    _loss(model(ImageBatch(torch.randint(0, 256, (2, 3, H, W), dtype=torch.uint8)))).backward()
    assert three_d
    for name, p in model.named_parameters():
        if id(p) in three_d:
            assert p.grad is None, f"2D mode reached the 3D layer {name}"
        else:
            assert p.grad is not None, f"no gradient in 2D mode: {name}"


class _NoGeometry(SceneBatch):
    """A batch whose depth, cameras and points raise when read."""

    def __getattribute__(self, name):
        if name in ("depth", "intrinsics", "cam_to_world", "points", "segments"):
            raise AssertionError(f"2D mode read {name}")
        return super().__getattribute__(name)


def test_2d_mode_never_touches_depth(model):
    batch = scene_batch((3,))
    guarded = object.__new__(_NoGeometry)
    object.__setattr__(guarded, "__dict__", dict(batch.__dict__))
    with torch.no_grad():
        expected = model(ImageBatch(batch.rgb))
        out = model(guarded, mode="2d")
    assert torch.equal(out.class_logits, expected.class_logits)
    assert torch.equal(out.mask_logits, expected.mask_logits)


def _final(out):
    return out.class_logits[-1], [m[-1] for m in out.mask_logits]


def _assert_close(a, b, atol=1e-4):
    (ca, ma), (cb, mb) = _final(a), _final(b)
    torch.testing.assert_close(ca, cb, atol=atol, rtol=1e-4)
    for x, y in zip(ma, mb):
        torch.testing.assert_close(x, y, atol=atol, rtol=1e-4)


def test_3d_invariant_to_global_translation(model):
    kwargs = {"points_per_scene": (60,), "segments": True}
    base = scene_batch((3,), **kwargs)
    moved = scene_batch((3,), origin=(4.0, -8.0, 4.0), **kwargs)  # multiples of 16 cm, exact in float32
    assert not torch.equal(base.cam_to_world, moved.cam_to_world)
    with torch.no_grad():
        a, b = model(base), model(moved)
    _assert_close(a, b)
    torch.testing.assert_close(b.target_points[0] - torch.tensor([4.0, -8.0, 4.0]), a.target_points[0])


def test_3d_invariant_to_view_order(model):
    base = scene_batch((4,))  # targets: the sensor voxels, which must not depend on the order
    order = torch.tensor([2, 0, 3, 1])
    permuted = dataclasses.replace(base, rgb=base.rgb[order], depth=base.depth[order],
                                   intrinsics=base.intrinsics[order], cam_to_world=base.cam_to_world[order])
    with torch.no_grad():
        a, b = model(base), model(permuted)
    _assert_close(a, b)
    torch.testing.assert_close(a.target_points[0], b.target_points[0])


def test_batched_scenes_equal_scenes_alone(model):
    batch = scene_batch((2, 3), points_per_scene=(40, 50), segments=True)
    alone = [scene_batch((2,), 0, points_per_scene=(40,)), scene_batch((3,), 1, points_per_scene=(50,))]
    alone = [dataclasses.replace(a, points=batch.points[batch.points_of(b)],
                                 segments=batch.segments[batch.points_of(b)]) for b, a in enumerate(alone)]
    with torch.no_grad():
        together = model(batch)
        single = [model(a) for a in alone]
    for b, s in enumerate(single):
        torch.testing.assert_close(together.class_logits[:, b], s.class_logits[:, 0], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(together.mask_logits[b], s.mask_logits[0], atol=1e-4, rtol=1e-4)
        assert torch.equal(together.point_to_token[b], s.point_to_token[0])


@pytest.mark.parametrize("mode", ["none", "after_backbone"])
def test_fusion_ablations(mode, model):
    ablated = tiny_model(mode=mode)
    assert len(ablated.backbone_fusion) == 0 and len(model.backbone_fusion) == 3
    assert (ablated.decoder_fusion is None) == (mode == "none")
    assert sum(p.numel() for p in ablated.parameters()) < sum(p.numel() for p in model.parameters())
    with torch.no_grad():
        out = ablated(scene_batch((2,), points_per_scene=(30,)))
    assert torch.isfinite(out.class_logits).all() and out.mask_logits[0].shape[2] > 0


def test_frozen_backbone_trains_only_the_rest():
    config = tiny_config()
    config.freeze_backbone = True
    torch.manual_seed(0)
    model = ODIN(config).train()
    _loss(model(scene_batch((2,), points_per_scene=(30,)))).backward()
    for name, p in model.named_parameters():
        frozen = name.startswith(("backbone.", "pixel_decoder.input_proj", "pixel_decoder.encoder",
                                  "pixel_decoder.level_embed"))
        assert p.requires_grad != frozen, name
        assert (p.grad is None) == frozen, name


def test_bad_configs():
    config = tiny_config()
    config.pixel_decoder.output_conv_kernel = 3
    with pytest.raises(InputError, match="output_conv_kernel"):
        ODIN(config)
    config = tiny_config()
    config.fusion.mode = "sometimes"
    with pytest.raises(InputError, match="fusion.mode"):
        ODIN(config)


# Outputs of tiny_model(seed 0) on fixed inputs; a silent change anywhere in the model fails
# here. Regenerate (and say why in the commit) only for an intended change of behaviour.
GOLDEN_3D_CLASS = [-0.065296, -1.091821, -0.442476, -0.131692, 0.200386, 0.264701, 0.269392, -1.154791,
                   -0.286736, 0.482735, 0.181600, -0.223871]
GOLDEN_3D_MASK = [0.199495, 0.008867, 0.069723, 0.166209, 0.197545, 0.207449, 0.142977, -0.038844,
                  0.005670, -0.088367, -0.061127, 0.164916]
GOLDEN_2D_CLASS = [-0.045731, -0.737564, -0.633006, 0.331445, 0.210241, 0.195823, -0.055906, -0.967328,
                   -0.412097, 0.729820, -0.151704, -0.036443]
GOLDEN_2D_MASK = [-0.445525, -0.032153, 0.226720, 0.301013, 0.288311, -0.049774, 0.132682, -0.054153,
                  0.521895, 0.444673]


def test_golden_outputs(model):
    with torch.no_grad():
        out3d = model(scene_batch((3,), points_per_scene=(60,), segments=True))
        out2d = model(ImageBatch(scene_batch((2,), 5).rgb))
    assert out3d.mask_logits[0].shape == (4, 6, 12)
    assert out3d.point_to_token[0][:10].tolist() == [11, 0, 3, 0, 2, 4, 1, 4, 6, 4]

    def check(values, expected):
        torch.testing.assert_close(values.flatten()[:len(expected)], torch.tensor(expected), atol=2e-5, rtol=1e-4)

    check(out3d.class_logits[-1, 0, :3], GOLDEN_3D_CLASS)
    check(out3d.mask_logits[0][-1, :2, :6], GOLDEN_3D_MASK)
    check(out2d.class_logits[-1, 1, :2], GOLDEN_2D_CLASS)
    check(out2d.mask_logits[-1, 0, 0, :2, :5], GOLDEN_2D_MASK)

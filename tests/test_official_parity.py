"""Parity with the official ODIN code on fixtures it produced (tests/fixtures/README.md): a
posed RGB-D scene with depth holes, an empty view and a padded size, official modules with
seeded random weights. The weights go through our converter (``convert_odin``) into our
model in ``token_mode="official"``, which must reproduce the official numbers, every test in
two precisions: float32 against the official float32 run (max abs difference <= 3e-5), and
float64 against the official code run again in float64 (every module, input and shim in
double; ``odin_official_parity_float64.safetensors``) to 1e-9 of each tensor's largest
magnitude, so an eps, a scale or an operation order cannot hide in the noise:

- the inpainted depth (odin/utils/inpaint_depth.py), exactly;
- every stride's unprojected, zero-padded xyz and its voxel partition (backproject.py);
- a backbone fusion block at res4: res_to_trans, two CrossViewPAnet layers, trans_to_res,
  residual (resnet.py);
- the pixel decoder's 3D layer at stride 8 (CrossViewPAnet, one layer);
- the mask decoder's 3D position encoding per voxel at strides 32, 16, 8
  (PositionEmbeddingLearned over all pixels, then the voxel mean);
- the whole 3D mask decoder (ODINMultiScaleMaskedTransformerDecoder with ghost points and
  segments): class logits and per-segment mask logits of all 4 outputs;
- the final instances (masks, classes, scores) and semantic labels on the target points
  (ODIN.inference_scannet_ghost / inference_scannet_ghost_semantic).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from odinseg.geometry import scatter_mean, segment_mean
from odinseg.model import convert
from odinseg.model.batch import SceneBatch
from odinseg.model.mask_decoder import DecoderLevel3D, MaskTargets3D
from odinseg.model.odin import ODIN
from odinseg.model.postprocess import instances_from_logits, semantic_from_logits
from odinseg.model.presets import odin_tiny

FIXTURES = Path(__file__).parent / "fixtures"
FIXTURE = FIXTURES / "odin_official_parity.safetensors"
FIXTURE_FLOAT64 = FIXTURES / "odin_official_parity_float64.safetensors"
# float32: max abs difference. Measured spread (tests/fixtures/README.md): ours vs official
# <= 6e-6, the official float32 run vs its float64 run <= 4e-6, official float32 reruns on two
# machines <= 5.7e-6 (values up to 5.4)
FLOAT32_ABS = 3e-5
# float64: max abs difference over the tensor's largest magnitude (measured <= 2e-15)
FLOAT64_REL = 1e-9
LEVELS = {"res5": 32, "res4": 16, "res3": 8}


def _load(path):
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as file:
        return {k: file.get_tensor(k) for k in file.keys()}, file.metadata()


def assert_matches(actual, expected, what=""):
    """Ours against the official tensor at the bound of its precision (module constants)."""
    assert actual.dtype == expected.dtype, (what, actual.dtype, expected.dtype)
    error = (actual - expected).abs().max().item()
    if expected.dtype == torch.float64:
        assert error <= FLOAT64_REL * expected.abs().max().item(), (what, error)
    else:
        assert error <= FLOAT32_ABS, (what, error)


@pytest.fixture(scope="module", params=["float32", "float64"])
def official(request):
    """The official tensors in one precision: the float64 file holds the official float64
    outputs; its weights and drawn inputs are the float32 file's (drawn in float32, cast)."""
    tensors, meta = _load(FIXTURE)
    if request.param == "float32":
        return tensors, meta
    outputs, meta64 = _load(FIXTURE_FLOAT64)
    assert meta64["dtype"] == "torch.float64" and meta64["official_commit"] == meta["official_commit"]
    cast = {k: v.double() if v.is_floating_point() else v for k, v in tensors.items()}
    return {**cast, **outputs}, meta64


def converted_model(tensors, dtype: torch.dtype) -> ODIN:
    """odin_tiny(dim=32) in official token mode with the fixture's official weights converted
    into it (convert_odin), in ``dtype`` (the weights are float32 values in both precisions)."""
    config = odin_tiny(num_classes=5, dim=32)
    config.token_mode = "official"
    config.decoder = dataclasses.replace(config.decoder, num_queries=6, layers=3, ffn_dim=64)
    torch.manual_seed(0)
    model = ODIN(config).eval()
    source = {k[len("official."):]: v for k, v in tensors.items() if k.startswith("official.")}
    state, report = convert.convert_odin(source, model)
    assert not report.unexpected and not report.mismatched, report.summary()
    assert len(state) == len(source)  # every official key landed in our model
    model.load_state_dict({**model.state_dict(), **state})
    return model.to(dtype)


@pytest.fixture(scope="module")
def ours(official):
    """Our model in official token mode with the official weights converted into it, and the
    scene's voxel levels."""
    tensors, meta = official
    model = converted_model(tensors, tensors["backbone_res4.output"].dtype)
    depth = tensors["scene.depth_mm"] / 1000
    views, height, width = depth.shape
    batch = SceneBatch(rgb=torch.zeros(views, 3, height, width, dtype=torch.uint8), depth=depth,
                       intrinsics=tensors["scene.intrinsics"], cam_to_world=tensors["scene.cam_to_world"],
                       view_offsets=torch.tensor([0, views]))
    pad = json.loads(meta["padding"])
    levels, origins, _ = model._levels(batch, (height + pad[0], width + pad[1]))
    return model, levels, batch


def test_fixture_is_the_official_commit(official):
    assert official[1]["official_commit"] == "9c67a0b09f18715e1333b3c379964e2eb7b05ffd"


def test_inpainting_matches_exactly(official):
    from odinseg.data.depth import inpaint_depth

    tensors, _ = official
    with pytest.warns(UserWarning, match="no valid reading"):  # the empty view
        ours = inpaint_depth(tensors["scene.depth_mm"] / 1000, official=True)
    assert torch.equal(torch.round(ours * 1000), torch.round(tensors["scene.depth_inpainted"] * 1000))


def test_voxel_levels_match(official, ours):
    tensors, _ = official
    _, levels, _ = ours
    for name, stride in {**LEVELS, "res2": 4}.items():
        level = levels[stride]
        assert_matches(level.pixel_xyz, tensors[f"xyz_{name}"], name)
        pairs = torch.unique(torch.stack([level.pixel_to_voxel, tensors[f"p2v_{name}"]], 1), dim=0)
        assert len(pairs) == level.num_voxels == int(tensors[f"p2v_{name}"].max()) + 1


def test_backbone_fusion_block_matches(official, ours):
    tensors, _ = official
    model, levels, _ = ours
    with torch.no_grad():
        out = model.backbone_fusion["res4"](tensors["backbone_res4.input"], levels[16])
    assert_matches(out, tensors["backbone_res4.output"])


def test_pixel_decoder_3d_layer_matches(official, ours):
    tensors, _ = official
    model, levels, _ = ours
    with torch.no_grad():
        out = model.decoder_fusion[2](tensors["decoder_s8.input"], levels[8])
    assert_matches(out, tensors["decoder_s8.output"])


def test_decoder_position_encoding_matches(official, ours):
    tensors, _ = official
    model, levels, _ = ours
    for name, stride in LEVELS.items():
        level = levels[stride]
        with torch.no_grad():
            pos = model.mask_decoder.pe_layer(level.pixel_xyz, level.pixel_offsets)
            per_voxel = scatter_mean(pos, level.pixel_to_voxel, level.num_voxels)
        assert_matches(per_voxel[level.pixel_to_voxel], tensors[f"pe_{name}.pixel"], name)


def decoder_inputs(tensors: dict, levels: dict) -> tuple[list[DecoderLevel3D], MaskTargets3D]:
    """The official decoder's inputs as ours: its per-level maps pooled on our voxel levels, and
    its target features averaged over its segments."""
    decoder_levels = []
    for name, stride in LEVELS.items():
        level = levels[stride]
        maps = tensors[f"decoder.input_{name}"]
        decoder_levels.append(DecoderLevel3D(
            feats=level.pool(level.maps_to_rows(maps)), xyz=level.voxel_xyz, offsets=level.voxel_offsets,
            pixel_xyz=level.pixel_xyz, pixel_to_voxel=level.pixel_to_voxel, pixel_offsets=level.pixel_offsets))
    segments = tensors["decoder.target_segments"]
    voxel_xyz = tensors["decoder.target_xyz"]
    targets = MaskTargets3D(token_feats=[segment_mean(tensors["decoder.target_features"], segments)[0]],
                            voxel_to_token=[segments], voxel_xyz=voxel_xyz,
                            voxel_offsets=torch.tensor([0, len(voxel_xyz)]))
    return decoder_levels, targets


def test_mask_decoder_matches(official, ours):
    """Our 3D decoder on the same voxel levels and targets reproduces every official output."""
    tensors, _ = official
    model, levels, _ = ours
    decoder_levels, targets = decoder_inputs(tensors, levels)
    segments = tensors["decoder.target_segments"]
    with torch.no_grad():
        class_logits, mask_logits = model.mask_decoder.forward_3d(decoder_levels, targets)
    assert class_logits.shape == tensors["decoder.class_logits"].shape == (4, 1, 6, 6)
    assert_matches(class_logits, tensors["decoder.class_logits"], "class logits")
    assert_matches(mask_logits[0], tensors["decoder.mask_logits"][:, 0], "mask logits")
    # final instances on the target points, scored as in official mode (Segmenter._run_pass):
    # the official ones come from ODIN.inference_scannet_ghost / _semantic
    point_logits = mask_logits[0][-1][:, segments][:, tensors["decoder.point_to_voxel"]]
    masks, classes, scores = instances_from_logits(class_logits[-1, 0], point_logits)
    assert torch.equal(classes + 1, tensors["instances.classes"])
    assert torch.equal(masks, tensors["instances.masks"].bool())
    assert_matches(scores, tensors["instances.scores"], "scores")
    assert torch.equal(semantic_from_logits(class_logits[-1, 0], point_logits), tensors["instances.semantic"])


def test_our_default_mode_differs_on_this_scene(official):
    """The fixture exercises what official mode changes: our default semantics do not match."""
    tensors, meta = official
    config = odin_tiny(num_classes=5, dim=32)
    torch.manual_seed(0)
    model = ODIN(config).eval()
    source = {k[len("official."):]: v for k, v in tensors.items() if k.startswith("official.")}
    model.load_state_dict({**model.state_dict(), **convert.convert_odin(source, model)[0]})
    model.to(tensors["decoder_s8.input"].dtype)
    depth = tensors["scene.depth_mm"] / 1000
    batch = SceneBatch(rgb=torch.zeros(depth.shape[0], 3, *depth.shape[1:], dtype=torch.uint8), depth=depth,
                       intrinsics=tensors["scene.intrinsics"], cam_to_world=tensors["scene.cam_to_world"],
                       view_offsets=torch.tensor([0, depth.shape[0]]))
    pad = json.loads(meta["padding"])
    levels, _, _ = model._levels(batch, (depth.shape[1] + pad[0], depth.shape[2] + pad[1]))
    with torch.no_grad():
        out = model.decoder_fusion[2](tensors["decoder_s8.input"], levels[8])
    assert (out - tensors["decoder_s8.output"]).abs().max() > 1e-2

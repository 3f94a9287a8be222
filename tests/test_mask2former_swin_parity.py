"""A Mask2Former Swin-B COCO instance checkpoint, converted by ``convert-weights``, is the official model.

``fixtures/mask2former_swin_b_official_parity.safetensors`` holds one forward of the official
``MaskFormer`` meta-architecture (configs/coco/instance-segmentation/swin/
maskformer2_swin_base_IN21k_384_bs16_50ep.yaml: ``D2SwinTransformer`` embed 128, depths
2/2/18/2, heads 4/8/16/32, window 12; eval mode, instance inference) on the top-left 30x60 of
the R50 fixture's image, padded to 32x64, with every official weight filled by
``fixtures/mask2former_harness/seeded_weights.py`` (tests/fixtures/README.md, "Mask2Former
COCO instance parity"). The same seeded state dict, regenerated here from the fixture's
manifest, goes through our conversion; our ``mask2former_swin_b`` model must reproduce the
class and mask logits of all 10 decoder outputs and the final instances in fp32.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from test_mask2former_parity import _seeded_weights, load_official

FIXTURE = Path(__file__).parent / "fixtures" / "mask2former_swin_b_official_parity.safetensors"
# measured: class logits 3.1e-6, mask logits 3.4e-5 (values up to 21), scores 5.1e-7; the
# official run itself moves by 3.5e-6 / 2.9e-5 / 4.0e-7 between 1 and 2 threads (fp32
# summation order; R50: up to 5.3e-5 in mask logits), so the bound is about 2-3x that spread
TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def official():
    return load_official(FIXTURE)


@pytest.fixture(scope="module")
def official_state(official):
    return _seeded_weights().seeded_state(official["manifest"])


@pytest.fixture(scope="module")
def converted(official_state):
    from odinseg.checkpoint import convert_checkpoint

    return convert_checkpoint(official_state, fmt="mask2former", preset="mask2former_swin_b"), len(official_state)


def test_fixture_records_the_official_swin_b_run(official):
    meta = official["meta"]
    assert meta["mask2former_commit"] == "9b0651c6c1d5b3af2e6da0589b719c514ec0d69a"
    assert meta["config"] == "configs/coco/instance-segmentation/swin/maskformer2_swin_base_IN21k_384_bs16_50ep.yaml"
    t = official["tensors"]
    assert t["image"].shape == (3, 30, 60) and t["image"].dtype == torch.uint8
    assert t["pred_logits"].shape == (10, 1, 100, 81)
    assert t["pred_masks"].shape == (10, 1, 100, 8, 16)  # stride 4 of the padded 32x64
    shapes = dict(official["manifest"])
    # the config's Swin-B: embed 128, 18 blocks in stage 3, 32 heads in stage 4, window 12
    assert shapes["backbone.patch_embed.proj.weight"] == [128, 3, 4, 4]
    assert "backbone.layers.2.blocks.17.attn.qkv.weight" in shapes
    assert shapes["backbone.layers.3.blocks.1.attn.relative_position_bias_table"] == [23 * 23, 32]
    final = t["pred_logits"][-1, 0, :, :-1].argmax(-1)
    assert final.unique().numel() >= 10
    assert len(set(t["instances.classes"].tolist())) >= 10


def test_every_official_swin_b_weight_lands_in_our_model(converted):
    (model, config, classes, report), num_official = converted
    assert report.complete, report.summary()
    assert report.dropped == ["criterion.empty_weight"]
    assert set(report.loaded) == set(model.state_dict())
    assert len(report.loaded) == num_official - 1
    assert config.only_2d and config.backbone.name == "swin_base"
    assert classes.name == "coco" and len(classes) == 80


def test_swin_b_logits_of_every_decoder_output_match_official(converted, official):
    from odinseg.model.batch import ImageBatch

    model = converted[0][0]
    t = official["tensors"]
    with torch.no_grad():
        out = model(ImageBatch(t["image"][None]))
    assert out.padded_hw == (32, 64) and out.image_hw == (30, 60)
    class_diff = (out.class_logits - t["pred_logits"]).abs().max().item()
    mask_diff = (out.mask_logits - t["pred_masks"]).abs().max().item()
    assert class_diff <= TOLERANCE, f"class logits differ by {class_diff:.2e}"
    assert mask_diff <= TOLERANCE, f"mask logits differ by {mask_diff:.2e}"


def test_swin_b_instances_match_official_instance_inference(converted, official):
    from odinseg.inference.api import Segmenter

    model, _, classes, _ = converted[0]
    t = official["tensors"]
    height, width = official["image_hw"]
    result = Segmenter(model, classes).segment_image(t["image"])
    model_classes = np.array([classes.index_of(i) for i in result.label_ids.tolist()])
    scores = result.scores.numpy()
    order = np.lexsort((model_classes, -scores))
    official_masks = np.unpackbits(t["instances.masks_packed"].numpy(), axis=1, count=height * width)
    assert len(order) == len(official_masks) == 100
    np.testing.assert_allclose(scores[order], t["instances.scores"].numpy(), rtol=0, atol=TOLERANCE)
    np.testing.assert_array_equal(model_classes[order], t["instances.classes"].numpy())
    ours = result.masks.numpy()[order].reshape(len(order), -1)
    np.testing.assert_array_equal(ours, official_masks.astype(bool))


def test_swin_b_checkpoint_is_odin_swin_b_2d_starting_point(official_state):
    """Into ``odin_swin_b`` (``--allow-missing``): every Mask2Former tensor but the 3x3 output
    conv loads; what stays at its init is ODIN's 3D layers and its 1x1 output conv's bias."""
    from odinseg.checkpoint import convert_checkpoint

    model, config, classes, report = convert_checkpoint(official_state, fmt="mask2former", preset="odin_swin_b",
                                                        classes="coco", allow_missing=True)
    assert not config.only_2d and classes.name == "coco"
    assert len(report.mismatched) == 1
    assert report.mismatched[0].startswith(  # Mask2Former's 3x3 output conv vs ODIN's 1x1
        "sem_seg_head.pixel_decoder.layer_1.weight -> pixel_decoder.output_conv.0.weight")
    assert report.dropped == ["criterion.empty_weight"]
    three_d = ("backbone_fusion.", "decoder_fusion.", "mask_decoder.pe_layer.", "pixel_decoder.output_conv.0.")
    assert report.missing and all(key.startswith(three_d) for key in report.missing)
    assert len(report.loaded) == len(official_state) - 2

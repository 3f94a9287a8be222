"""End-to-end parity with the WHOLE official ODIN model in its Swin-B ScanNet configuration
(tests/fixtures/README.md, "End-to-end official ODIN fixtures", Swin-B): the official
meta-architecture built from configs/scannet_context/swin_3d.yaml + scripts/scannet/scannet_swin.sh
(``D2SwinTransformer`` embed 128, depths 2/2/18/2, window 12, cross-view layers after its
stages 2-4) ran once with seeded weights (tests/official_weights.py) on a scene and image
drawn as the R50 fixture's, from another seed (one whose decoder attention-mask logits all
keep >= 1e-4 from the threshold, so float32 rounding cannot flip a mask). The same weights go
through ``convert-weights`` (preset ``odin_swin_b``, ScanNet-20, ODIN's class order, official
token mode set by the converter) and our model must reproduce, in fp32, the class logits of all 10 decoder outputs (3D and 2D), the mask logits of
all 10 in 3D and of the final one in 2D, and the official final instances and semantics, to the
R50 test's bounds.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from odinseg.model.batch import ImageBatch
from odinseg.model.convert import odin_class_rows
from tests.official_weights import official_state
from tests.test_official_e2e import (
    TOL,
    assert_2d_final_instances_match,
    assert_3d_final_instances_and_semantics_match,
    assert_3d_logits_match,
    assert_class_logits_match,
    scene_batch,
)

FIXTURES = Path(__file__).parent / "fixtures"
# TOL (1e-4) and SCORE_TOL (2e-4) as for R50; measured for Swin-B (tests/fixtures/README.md): ours
# from the official run by <= 4.1e-5 (mask logits, values up to 24), 3.7e-6 (class logits),
# 5.4e-7 (scores); the official run itself at 1 and 2 threads by <= 3.0e-5 / 3.7e-6 / 5.5e-7
# (~14 s on 2 loaded cores: not marked slow)


@pytest.fixture(scope="module")
def official():
    from safetensors import safe_open

    with safe_open(str(FIXTURES / "odin_official_e2e_swin_b.safetensors"), framework="pt") as file:
        tensors = {k: file.get_tensor(k) for k in file.keys()}
        meta = file.metadata()
    return tensors, meta, json.loads(meta["manifest"])


@pytest.fixture(scope="module")
def converted(official):
    from odinseg.checkpoint import convert_checkpoint

    model, config, classes, report = convert_checkpoint(official_state(official[2]), fmt="odin",
                                                        preset="odin_swin_b", classes="scannet20")
    return model.eval(), config, classes, report


@pytest.fixture(scope="module")
def rows(converted):
    return torch.tensor(odin_class_rows(converted[2].ids, "scannet20"))


@pytest.fixture(scope="module")
def ours_3d(official, converted):
    with torch.no_grad():
        return converted[0](scene_batch(official[0]))


@pytest.fixture(scope="module")
def ours_2d(official, converted):
    with torch.no_grad():
        return converted[0](ImageBatch(rgb=official[0]["2d.rgb"][None]))


def test_fixture_is_the_official_swin_b_config(official):
    _, meta, manifest = official
    assert meta["official_commit"] == "9c67a0b09f18715e1333b3c379964e2eb7b05ffd"
    assert meta["config"] == "configs/scannet_context/swin_3d.yaml + scripts/scannet/scannet_swin.sh"
    # Swin-B: 18 blocks in stage 3, cross-view layers (2/6/2) after stages 2-4, none after stage 1
    assert "backbone.layers.2.blocks.17.attn.qkv.weight" in manifest
    assert manifest["backbone.patch_embed.proj.weight"] == [128, 3, 4, 4]
    assert not any(k.startswith("backbone.layers.0.cross_view_attn") for k in manifest)
    assert {k.split(".")[2] for k in manifest if k.startswith("backbone.layers.") and ".cross_view_attn." in k} \
        == {"1", "2", "3"}


def test_convert_weights_loads_every_official_key_in_official_mode(official, converted):
    manifest = official[2]
    _, config, _, report = converted
    assert config.token_mode == "official" and config.backbone.name == "swin_base"
    assert report.complete, report.summary()
    assert len(report.loaded) == len(manifest) - len(report.dropped)
    assert report.dropped == ["criterion.empty_weight"]


def test_3d_logits_of_every_decoder_output_match(official, ours_3d, rows):
    assert_3d_logits_match(ours_3d, official[0], rows)


def test_3d_final_instances_and_semantics_match(official, ours_3d, rows, converted):
    tensors = official[0]
    assert_3d_final_instances_and_semantics_match(ours_3d, tensors, rows, converted[2])
    assert tensors["3d.instances.masks"].unique(dim=0).shape[0] >= 50  # non-trivial: 80 distinct masks


def test_2d_logits_match(official, ours_2d, rows):
    tensors = official[0]
    assert_class_logits_match(ours_2d.class_logits[:, 0], tensors["2d.class_logits"], rows)
    masks = ours_2d.mask_logits[-1, 0]  # [Q,h,w] at stride 4 of the padded image
    assert masks.shape == tensors["2d.final_mask_logits"].shape == (100, 8, 16)
    assert (masks - tensors["2d.final_mask_logits"]).abs().max() <= TOL


def test_2d_final_instances_match(official, ours_2d, rows):
    assert_2d_final_instances_match(ours_2d, official[0], rows)

"""A Mask2Former COCO instance checkpoint, converted by ``convert-weights``, is the official model.

``fixtures/mask2former_official_parity.safetensors`` holds one forward of the official
``MaskFormer`` meta-architecture (configs/coco/instance-segmentation/maskformer2_R50_bs16_50ep
.yaml, eval mode, instance inference) on a 60x84 image padded to 64x96, with every official
weight filled by ``fixtures/mask2former_harness/seeded_weights.py`` (how it was made:
tests/fixtures/README.md, "Mask2Former COCO instance parity"). The same seeded state dict goes
through our conversion (``odinseg.checkpoint.convert_checkpoint``, what the command runs, and the
command itself once); our model must reproduce the class and mask logits of all 10 decoder
outputs and the final instances in fp32: floats to 1e-4, classes and masks exactly.
"""

from __future__ import annotations

import importlib.util
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from odinseg.errors import InputError

FIXTURES = Path(__file__).parent / "fixtures"
FIXTURE = FIXTURES / "mask2former_official_parity.safetensors"
TOLERANCE = 1e-4


def _seeded_weights():
    spec = importlib.util.spec_from_file_location(
        "seeded_weights", FIXTURES / "mask2former_harness" / "seeded_weights.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_official(path: Path) -> dict:
    """A Mask2Former parity fixture: its tensors, the official state dict's manifest (key ->
    shape, in order), the unpadded image size and the metadata."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    with safe_open(str(path), "pt") as handle:
        meta = handle.metadata()
    return {"tensors": load_file(str(path)), "manifest": json.loads(meta["manifest"]),
            "image_hw": tuple(json.loads(meta["image_hw"])), "meta": meta}


@pytest.fixture(scope="module")
def official():
    return load_official(FIXTURE)


@pytest.fixture(scope="module")
def official_state(official):
    return _seeded_weights().seeded_state(official["manifest"])


@pytest.fixture(scope="module")
def converted(official_state):
    from odinseg.checkpoint import convert_checkpoint

    return convert_checkpoint(official_state, fmt="mask2former", preset="mask2former_r50")


def test_fixture_records_the_official_run(official):
    meta = official["meta"]
    assert meta["mask2former_commit"] == "9b0651c6c1d5b3af2e6da0589b719c514ec0d69a"
    assert meta["config"] == "configs/coco/instance-segmentation/maskformer2_R50_bs16_50ep.yaml"
    t = official["tensors"]
    assert t["image"].shape == (3, 60, 84) and t["image"].dtype == torch.uint8
    assert t["pred_logits"].shape == (10, 1, 100, 81)
    assert t["pred_masks"].shape == (10, 1, 100, 16, 24)  # stride 4 of the padded 64x96
    assert len(official["manifest"]) == 558
    # the outputs are not degenerate: queries disagree on classes and masks
    final = t["pred_logits"][-1, 0, :, :-1].argmax(-1)
    assert final.unique().numel() >= 10
    assert len(set(t["instances.classes"].tolist())) >= 10


def test_every_official_weight_lands_in_our_model(converted, official_state):
    model, config, classes, report = converted
    assert report.complete, report.summary()
    assert report.dropped == ["criterion.empty_weight"]  # the loss's class weights
    assert set(report.loaded) == set(model.state_dict())
    assert len(report.loaded) == len(official_state) - 1
    assert config.only_2d and config.pixel_decoder.output_conv_kernel == 3
    assert classes.name == "coco" and len(classes) == 80
    assert model.mask_decoder.pe_layer is None and not model.backbone_fusion and model.decoder_fusion is None


def test_logits_of_every_decoder_output_match_official(converted, official):
    from odinseg.model.batch import ImageBatch

    model = converted[0]
    t = official["tensors"]
    with torch.no_grad():
        out = model(ImageBatch(t["image"][None]))
    assert out.padded_hw == (64, 96) and out.image_hw == (60, 84)
    class_diff = (out.class_logits - t["pred_logits"]).abs().max().item()
    mask_diff = (out.mask_logits - t["pred_masks"]).abs().max().item()
    assert class_diff <= TOLERANCE, f"class logits differ by {class_diff:.2e}"
    assert mask_diff <= TOLERANCE, f"mask logits differ by {mask_diff:.2e}"


def test_instances_match_official_instance_inference(converted, official):
    from odinseg.inference.api import Segmenter

    model, _, classes, _ = converted
    t = official["tensors"]
    height, width = official["image_hw"]
    result = Segmenter(model, classes).segment_image(t["image"])
    model_classes = np.array([classes.index_of(i) for i in result.label_ids.tolist()])
    scores = result.scores.numpy()
    order = np.lexsort((model_classes, -scores))  # the fixture's order: descending score
    official_masks = np.unpackbits(t["instances.masks_packed"].numpy(), axis=1, count=height * width)
    assert len(order) == len(official_masks) == 100  # Mask2Former's TEST.DETECTIONS_PER_IMAGE
    np.testing.assert_allclose(scores[order], t["instances.scores"].numpy(), rtol=0, atol=TOLERANCE)
    np.testing.assert_array_equal(model_classes[order], t["instances.classes"].numpy())
    ours = result.masks.numpy()[order].reshape(len(order), -1)
    np.testing.assert_array_equal(ours, official_masks.astype(bool))


def test_convert_weights_command_writes_the_official_model(converted, official_state, tmp_path, capsys):
    """The command on a model-zoo style .pkl (numpy arrays under "model") -> a checkpoint folder
    that loads into exactly the converted model, with COCO's classes."""
    from odinseg.cli import main
    from odinseg.inference.api import load_model

    pkl = tmp_path / "model_final.pkl"
    with open(pkl, "wb") as handle:
        pickle.dump({"model": {k: v.numpy() for k, v in official_state.items()}, "__author__": "seeded"}, handle)
    out = tmp_path / "m2f"
    assert main(["convert-weights", str(pkl), str(out), "--format", "mask2former", "--preset", "mask2former_r50"]) == 0
    printed = capsys.readouterr().out
    assert "missing: 0" in printed and "mismatched: 0" in printed and "dropped: 1" in printed
    segmenter = load_model(out)
    assert segmenter.classes.name == "coco" and segmenter.classes.ids[:3] == (1, 2, 3)
    assert segmenter.model.config.only_2d
    expected = converted[0].state_dict()
    loaded = segmenter.model.state_dict()
    assert set(loaded) == set(expected)
    for key, value in expected.items():
        torch.testing.assert_close(loaded[key], value, rtol=0, atol=0)


def test_two_d_only_model_refuses_scenes(converted):
    from odinseg.model.batch import SceneBatch

    model = converted[0]
    scene = SceneBatch(rgb=torch.zeros(1, 3, 32, 32, dtype=torch.uint8), depth=torch.ones(1, 32, 32),
                       intrinsics=torch.eye(3)[None], cam_to_world=torch.eye(4)[None],
                       view_offsets=torch.tensor([0, 1]))
    with pytest.raises(InputError, match="2D-only"):
        model(scene)


# ---------------------------------------------------------------------------- bad input


def _cli_error(capsys, *argv) -> str:
    from odinseg.cli import main

    assert main(["convert-weights", *argv]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.mark.parametrize("suffix", [".pkl", ".pth", ".safetensors"])
def test_truncated_weight_file_is_a_one_line_error(tmp_path, capsys, suffix):
    from safetensors.torch import save_file

    state = {"backbone.stem.conv1.weight": torch.randn(64, 3, 7, 7),
             "sem_seg_head.predictor.query_feat.weight": torch.randn(100, 256)}
    full = tmp_path / f"full{suffix}"
    if suffix == ".pkl":
        with open(full, "wb") as handle:
            pickle.dump({"model": {k: v.numpy() for k, v in state.items()}}, handle)
    elif suffix == ".pth":
        torch.save({"model": state}, full)
    else:
        save_file(state, str(full))
    cut = tmp_path / f"model_final{suffix}"
    data = full.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    line = _cli_error(capsys, str(cut), str(tmp_path / "out"), "--format", "mask2former",
                      "--preset", "mask2former_r50")
    assert str(cut) in line
    assert {".pkl": "truncated pickle", ".pth": "truncated, corrupt", ".safetensors": "unreadable"}[suffix] in line


def test_unofficial_torch_file_is_a_one_line_error(tmp_path, capsys):
    import argparse

    # a training script's checkpoint: its arguments pickled as an argparse.Namespace
    torch.save({"model": {"a": torch.zeros(1)}, "args": argparse.Namespace(lr=0.1)}, tmp_path / "custom.pth")
    line = _cli_error(capsys, str(tmp_path / "custom.pth"), str(tmp_path / "out"), "--format", "mask2former",
                      "--preset", "mask2former_r50")
    assert "custom.pth" in line and "not a plain weights file" in line and "weights_only=False" not in line


def test_key_layout_of_neither_odin_nor_mask2former_is_named(tmp_path, capsys):
    from safetensors.torch import save_file

    save_file({"encoder.layer.0.weight": torch.zeros(2, 2), "head.bias": torch.zeros(2)},
              str(tmp_path / "other.safetensors"))
    line = _cli_error(capsys, str(tmp_path / "other.safetensors"), str(tmp_path / "out"), "--format", "mask2former",
                      "--preset", "mask2former_r50")
    assert "other.safetensors" in line and "neither an ODIN nor a Mask2Former" in line


def test_pkl_of_a_state_dict_with_its_metadata_loads(tmp_path):
    """A detectron2 .pkl whose "model" is a pickled ``state_dict()`` (an OrderedDict carrying the
    ``_metadata`` versions MaskFormerHead reads) loads; the metadata is not a weight."""
    from collections import OrderedDict

    from odinseg.model.convert import load_weights_file

    state = OrderedDict([("sem_seg_head.predictor.query_feat.weight", np.arange(6, dtype=np.float32).reshape(2, 3))])
    state._metadata = OrderedDict([("", {"version": 1}), ("sem_seg_head", {"version": 2})])
    for protocol in (2, 5):
        with open(tmp_path / "model_final.pkl", "wb") as handle:
            pickle.dump({"model": state, "__author__": "zoo"}, handle, protocol=protocol)
        loaded = load_weights_file(tmp_path / "model_final.pkl")
        assert list(loaded) == ["sem_seg_head.predictor.query_feat.weight"]
        torch.testing.assert_close(loaded["sem_seg_head.predictor.query_feat.weight"], torch.arange(6.0).view(2, 3))


def test_wrong_format_and_own_checkpoint_are_named(official_state, tmp_path):
    from odinseg.checkpoint import convert_checkpoint
    from odinseg.model.convert import checkpoint_layout

    assert checkpoint_layout(official_state) == "mask2former"
    with pytest.raises(InputError, match="a Mask2Former checkpoint, not --format odin: pass --format mask2former"):
        convert_checkpoint(official_state, fmt="odin", preset="odin_r50", name="m2f.pkl")
    odin_like = {**official_state, "sem_seg_head.predictor.pe_layer.position_embedding_head.0.bias": torch.zeros(256)}
    assert checkpoint_layout(odin_like) == "odin"
    with pytest.raises(InputError, match="an official ODIN checkpoint, not --format mask2former"):
        convert_checkpoint(odin_like, fmt="mask2former", preset="mask2former_r50", name="odin.pth")
    assert checkpoint_layout({"mask_decoder.query_feat.weight": torch.zeros(1)}) == "odinseg"
    with pytest.raises(InputError, match="already odinseg weights"):
        convert_checkpoint({"backbone.conv1.weight": torch.zeros(1), "mask_decoder.query_feat.weight": torch.zeros(1)},
                           fmt="mask2former", preset="mask2former_r50")


def test_truncated_state_dict_does_not_fill_the_model(official_state):
    from odinseg.checkpoint import convert_checkpoint

    half = dict(list(official_state.items())[: len(official_state) // 2])
    with pytest.raises(InputError, match="does not fill mask2former_r50 .*missing"):
        convert_checkpoint(half, fmt="mask2former", preset="mask2former_r50", name="half.pkl")


# ---------------------------------------------------------------------------- the 2D-only model


def test_coco_class_list_is_cocos_80_thing_categories():
    from odinseg.data.classes import coco

    classes = coco()
    assert len(classes) == 80 and classes.ids == tuple(sorted(classes.ids))
    assert classes.instance_ids == classes.ids
    # COCO's ids skip 12, 26, 29, 30, 45, 66, 68, 69, 71 and 83 (instances_val2017.json)
    assert set(range(1, 91)) - set(classes.ids) == {12, 26, 29, 30, 45, 66, 68, 69, 71, 83}
    assert (classes.name_of(1), classes.name_of(13), classes.name_of(90)) == ("person", "stop sign", "toothbrush")
    assert classes.index_of(67) == 60  # dining table: Mask2Former's contiguous class 60


def test_only_2d_model_has_no_3d_parts_and_keeps_the_default_unchanged():
    from dataclasses import replace

    from odinseg.model.batch import ImageBatch
    from odinseg.model.odin import ODIN
    from odinseg.model.presets import odin_tiny

    base = odin_tiny(num_classes=5, dim=32)
    torch.manual_seed(0)
    default = ODIN(base)
    assert any(k.startswith("mask_decoder.pe_layer.") for k in default.state_dict())
    assert default.backbone_fusion and default.decoder_fusion is not None
    with pytest.raises(InputError, match="only_2d"):
        ODIN(replace(base, pixel_decoder=replace(base.pixel_decoder, output_conv_kernel=3)))
    config = replace(base, only_2d=True, pixel_decoder=replace(base.pixel_decoder, output_conv_kernel=3))
    torch.manual_seed(0)
    model = ODIN(config).eval()
    assert model.three_d_modules() == []
    extra = set(model.state_dict()) - set(default.state_dict())
    assert extra == set()  # only removals, the 3x3 output conv has no bias
    removed = set(default.state_dict()) - set(model.state_dict())
    assert all(k.startswith(("backbone_fusion.", "decoder_fusion.", "mask_decoder.pe_layer.",
                             "pixel_decoder.output_conv.0.bias")) for k in removed)
    with torch.no_grad():
        out = model(ImageBatch(torch.zeros(1, 3, 40, 56, dtype=torch.uint8)))
    assert out.class_logits.shape == (7, 1, 50, 6) and out.mask_logits.shape == (7, 1, 50, 16, 16)

"""Parity of the open-vocabulary head with ODIN's (MODEL.OPEN_VOCAB, the joint ScanNet + COCO
checkpoint's head) on fixtures its code produced (tests/fixtures/README.md, "Open-vocabulary
fixtures"): the official decoder with its LanguageEncoder (a tiny RoBERTa from
tests/fixtures/tiny_roberta), text projector, token positions, text cross-attention and
``open_vocab_class_pred``, seeded weights, fed ODIN's prompt and ``positive_map_od`` for
ScanNet-20 (ODIN's names verbatim, fits) and COCO (truncated at 128 tokens: most classes
score -100), in 3D (the piece-wise fixture's scene) and in 2D. The weights go through
``convert_odin`` into our decoder with ``prompt_mode="official"``; class and mask logits of
all 4 outputs must match, float32 (<= 3e-5 abs) and float64 (<= 1e-9 of the largest value).
Skipped without transformers."""

from __future__ import annotations

import ast
import dataclasses
import re
from pathlib import Path

import pytest
import torch

pytest.importorskip("transformers")

from odinseg.errors import InputError  # noqa: E402
from odinseg.model import convert  # noqa: E402
from odinseg.model.batch import SceneBatch  # noqa: E402
from odinseg.model.odin import ODIN  # noqa: E402
from odinseg.model.open_vocab import encode_classes, open_vocab_config  # noqa: E402
from odinseg.model.presets import odin_tiny  # noqa: E402
from odinseg.model.text import build_prompt, official_clean_name  # noqa: E402
from tests.test_official_parity import FIXTURE as SCENE_FIXTURE  # noqa: E402
from tests.test_official_parity import _load, assert_matches, decoder_inputs  # noqa: E402

FIXTURES = Path(__file__).parent / "fixtures"
FIXTURE = FIXTURES / "odin_official_open_vocab.safetensors"
FIXTURE_FLOAT64 = FIXTURES / "odin_official_open_vocab_float64.safetensors"
TINY_ROBERTA = FIXTURES / "tiny_roberta"
TEXT_ENCODER_PREFIX = "sem_seg_head.predictor.lang_encoder.text_encoder."


@pytest.fixture(scope="module", params=["float32", "float64"])
def official(request):
    tensors, meta = _load(FIXTURE)
    if request.param == "float64":
        outputs, meta64 = _load(FIXTURE_FLOAT64)
        assert meta64["dtype"] == "torch.float64" and meta64["official_commit"] == meta["official_commit"]
        tensors = {**{k: v.double() if v.is_floating_point() else v for k, v in tensors.items()}, **outputs}
        meta = meta64
    return tensors, meta


def official_source(tensors) -> dict[str, torch.Tensor]:
    return {k[len("official."):]: v for k, v in tensors.items() if k.startswith("official.")}


def converted_decoder_model(tensors, meta, dtype: torch.dtype) -> ODIN:
    """odin_tiny(dim=32) with the official open-vocabulary decoder's sizes, the text head in
    official prompt mode on the tiny RoBERTa, and the fixture's weights converted into it."""
    config = odin_tiny(num_classes=20, dim=32)
    config.token_mode = "official"
    config.decoder = dataclasses.replace(config.decoder, num_queries=6, layers=3, ffn_dim=64)
    config = open_vocab_config(config, encoder_path=str(TINY_ROBERTA), max_tokens=int(meta["max_seq_len"]),
                               prompt_mode="official")
    torch.manual_seed(0)
    model = ODIN(config).eval()
    source = official_source(tensors)
    state, report = convert.convert_odin(source, model)
    assert not report.unexpected and not report.mismatched, report.summary()
    assert set(report.dropped) == {k for k in source if k.startswith(TEXT_ENCODER_PREFIX)}
    assert len(state) + len(report.dropped) == len(source)  # every other official key landed
    assert not [k for k in report.missing if k.startswith("mask_decoder.")]  # the whole decoder is official
    encoder = model.mask_decoder.class_head.text_encoder.encoder
    assert convert.check_text_encoder(source, encoder, folder=str(TINY_ROBERTA)) == len(report.dropped)
    model.load_state_dict({**model.state_dict(), **state})
    return model.to(dtype)


@pytest.fixture(scope="module")
def ours(official):
    tensors, meta = official
    dtype = tensors["scannet20.3d.class_logits"].dtype
    model = converted_decoder_model(tensors, meta, dtype)
    scene, scene_meta = _load(SCENE_FIXTURE)  # the scene make_fixtures.scene() draws, as the harness uses
    depth = (scene["scene.depth_mm"] / 1000).to(dtype)
    views, height, width = depth.shape
    batch = SceneBatch(rgb=torch.zeros(views, 3, height, width, dtype=torch.uint8), depth=depth,
                       intrinsics=scene["scene.intrinsics"].to(dtype), cam_to_world=scene["scene.cam_to_world"].to(dtype),
                       view_offsets=torch.tensor([0, views]))
    pad = ast.literal_eval(scene_meta["padding"])
    levels, _, _ = model._levels(batch, (height + pad[0], width + pad[1]))
    return model, levels


def assert_class_logits(actual, expected, positive_map_od, what):
    """Classes with tokens within the bounds; classes without (truncated away) exactly -100."""
    present = torch.zeros(expected.shape[-1], dtype=torch.bool)
    present[positive_map_od[positive_map_od >= 0]] = True
    assert torch.equal(expected[..., ~present], torch.full_like(expected[..., ~present], -100.0)), what
    assert torch.equal(actual[..., ~present], expected[..., ~present]), what
    assert_matches(actual[..., present], expected[..., present], f"{what} class logits")


def prompts(meta) -> dict[str, list[str]]:
    return ast.literal_eval(meta["prompts"])


def test_the_prompt_and_token_map_are_odins(official, ours):
    tensors, meta = official
    model, _ = ours
    for name, names in prompts(meta).items():
        text = encode_classes(model, names)
        expected = tensors[f"{name}.positive_map_od"]
        assert torch.equal(text.token_class[0], expected), name
        assert torch.equal(text.padding[0], tensors[f"{name}.text_padding"]), name
    assert text.prompt.names[-1] == " background "  # "__background__" cleaned ODIN's way
    # ScanNet-20 fits (every class has tokens); the COCO prompt is truncated at 128 tokens
    assert set(tensors["scannet20.positive_map_od"].tolist()) == set(range(-1, 21))
    assert 0 < len(set(tensors["coco.positive_map_od"].tolist()) - {-1}) < 81


def test_3d_class_and_mask_logits_match(official, ours):
    tensors, meta = official
    model, levels = ours
    decoder_levels, targets = decoder_inputs(tensors, levels)
    for name, names in prompts(meta).items():
        with torch.no_grad():
            class_logits, mask_logits = model.mask_decoder.forward_3d(decoder_levels, targets,
                                                                      text=encode_classes(model, names))
        expected = tensors[f"{name}.3d.class_logits"]
        assert class_logits.shape == expected.shape == (4, 1, 6, len(names) + 1)
        assert_class_logits(class_logits, expected, tensors[f"{name}.positive_map_od"], f"{name} 3D")
        assert_matches(mask_logits[0], tensors[f"{name}.3d.mask_logits"][:, 0], f"{name} 3D mask logits")


def test_2d_class_and_mask_logits_match(official, ours):
    tensors, meta = official
    model, _ = ours
    maps = [tensors[f"decoder2d.input_{i}"] for i in range(3)]
    for name, names in prompts(meta).items():
        with torch.no_grad():
            class_logits, mask_logits = model.mask_decoder.forward_2d(maps, tensors["decoder2d.mask_features"],
                                                                      text=encode_classes(model, names))
        assert_class_logits(class_logits, tensors[f"{name}.2d.class_logits"], tensors[f"{name}.positive_map_od"],
                            f"{name} 2D")
        assert_matches(mask_logits, tensors[f"{name}.2d.mask_logits"][:, :, :, 0], f"{name} 2D mask logits")


def test_our_prompt_mode_does_not_reproduce_the_checkpoint(official, ours):
    """The official switch matters: our prompt (lowercased, stripped, "__background__" as
    typed) on the same weights moves the ScanNet-20 class logits far off."""
    tensors, meta = official
    model, _ = ours
    names = prompts(meta)["scannet20"]
    official_text = encode_classes(model, names)
    config = model.mask_decoder.class_head.text_encoder.config
    config.prompt_mode = "ours"
    try:
        ours_text = encode_classes(model, names)
    finally:
        config.prompt_mode = "official"
    assert ours_text.prompt.text != official_text.prompt.text
    maps = [tensors[f"decoder2d.input_{i}"] for i in range(3)]
    with torch.no_grad():
        logits, _ = model.mask_decoder.forward_2d(maps, tensors["decoder2d.mask_features"], text=ours_text)
    assert (logits - tensors["scannet20.2d.class_logits"]).abs().max() > 0.05


def test_official_cleaning():
    assert official_clean_name("__background__") == " background "
    assert official_clean_name(" bathtub") == " bathtub"  # ODIN's NAME_MAP20 keeps the space
    assert official_clean_name("Chair (office) x") == "Chair x"
    assert official_clean_name("a   b") == "a  b"  # one pass: three spaces become two
    prompt = build_prompt(["shower_curtain", "Chair"], mode="official")
    assert prompt.text == "shower curtain. Chair.  background "
    assert [prompt.text[a:b] for a, b in prompt.spans] == ["shower curtain", "Chair", " background "]
    with pytest.raises(InputError, match="prompt_mode"):
        build_prompt(["chair"], mode="glip")


def test_a_different_text_encoder_is_refused(official, ours):
    tensors, _ = official
    model, _ = ours
    encoder = model.mask_decoder.class_head.text_encoder.encoder
    source = official_source(tensors)
    key = TEXT_ENCODER_PREFIX + "encoder.layer.0.attention.self.query.weight"
    source[key] = source[key] + 1e-3
    with pytest.raises(InputError, match="differs from .*max abs difference 0.001"):
        convert.check_text_encoder(source, encoder, folder="f")
    source[key] = source[key][:, :16]
    with pytest.raises(InputError, match="is \\(32, 16\\)"):
        convert.check_text_encoder(source, encoder, folder="f")
    with pytest.raises(InputError, match="class_rows: an open-vocabulary checkpoint"):
        convert.convert_odin(official_source(tensors), model, class_rows=list(range(20)))


# ---------------------------------------------------------------------------- the joint checkpoint


@pytest.fixture(scope="module")
def joint(tmp_path_factory):
    """A seeded open-vocabulary checkpoint in the official joint layout (odin_tiny's sizes,
    tests/test_reproduce_kit.tiny_official_checkpoint) and its convert-weights folder."""
    from odinseg.cli import main
    from tests.test_reproduce_kit import tiny_official_checkpoint

    folder = tmp_path_factory.mktemp("joint")
    source = folder / "scannet_coco_joint.pth"
    tiny_official_checkpoint(source, "scannet20", open_vocab=True)
    out = folder / "ckpt"
    assert main(["convert-weights", str(source), str(out), "--format", "odin", "--preset", "odin_tiny",
                 "--classes", "scannet20", "--text-encoder", str(TINY_ROBERTA)]) == 0
    return source, out


def test_joint_checkpoint_converts_with_odins_prompt(joint):
    from odinseg.checkpoint import build_model
    from odinseg.data.classes import scannet20

    source, folder = joint
    model, classes, _ = build_model(folder)
    head = model.mask_decoder.class_head
    assert model.config.token_mode == "official" and model.config.class_head.kind == "text"
    assert head.text_encoder.config == dataclasses.replace(head.text_encoder.config, path=str(TINY_ROBERTA.resolve()),
                                                           max_tokens=128, prompt_mode="official")
    # ODIN's ScanNet-20 prompt verbatim (odin/global_vars.py NAME_MAP20), in its class order;
    # model class i is the class list's id i, named as our benchmark names it
    assert head.class_names[12:17] == ("refridgerator", "shower curtain", "toilet", "sink", " bathtub")
    assert classes.ids == (3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39, 1, 2)
    assert [classes.name_of(i) for i in classes.ids] == [scannet20().name_of(i) for i in classes.ids]
    pairs = dict(zip(head.class_names, classes.names, strict=True))  # prompt name -> benchmark name
    assert pairs["refridgerator"] == "refrigerator" and pairs[" bathtub"] == "bathtub" and pairs["wall"] == "wall"
    assert classes.stuff_classes == (18, 19)  # wall and floor: never instances
    official = torch.load(source, weights_only=True)["model"]
    for theirs, ours in (("lang_pos_embed.weight", head.text_encoder.pos_embed.weight),
                         ("lang_encoder.text_projector.0.weight", head.text_encoder.proj.weight),
                         ("class_embed.weight", head.class_embed.weight),
                         ("transformer_text_cross_attention_layers.1.norm.bias",
                          model.mask_decoder.transformer_text_cross_attention_layers[1].norm.bias)):
        assert torch.equal(official["sem_seg_head.predictor." + theirs], ours.detach())


def test_joint_checkpoint_segments_a_scene(joint, tmp_path):
    """odinseg segment on a scene folder with the converted checkpoint: ScanNet-20 instances
    (wall and floor never instances) scored through the text head; evaluate runs in
    tests/test_reproduce_kit.py (the docs/reproduce.md joint rows)."""
    import json

    from odinseg.cli import main
    from tests.test_inference_api import room_scene
    from tests.test_inference_cli import write_plain_folder

    _, folder = joint
    frames = write_plain_folder(room_scene(num_views=2, hw=(24, 32)), tmp_path / "frames")
    out = tmp_path / "out"
    assert main(["segment", str(frames), "--out", str(out), "--checkpoint", str(folder), "--short-edge", "0",
                 "--min-score", "0"]) == 0
    predictions = json.loads((out / "predictions.json").read_text())
    assert predictions["class_list"] == "scannet20" and predictions["num_instances"] > 0
    labels = {i["label"] for i in predictions["instances"]}
    assert labels and not labels & {"wall", "floor"}


@pytest.mark.parametrize("case", ["no encoder", "closed checkpoint", "label set", "other encoder"])
def test_joint_conversion_errors_are_one_line(joint, tmp_path, capsys, case):
    import shutil

    import transformers

    from odinseg.cli import main
    from tests.test_reproduce_kit import tiny_official_checkpoint

    source, _ = joint
    args = ["convert-weights", str(source), str(tmp_path / "out"), "--format", "odin", "--preset", "odin_tiny",
            "--classes", "scannet20", "--text-encoder", str(TINY_ROBERTA)]
    if case == "no encoder":
        args = args[:-2]
        expected = "open-vocabulary ODIN checkpoint .*pass --text-encoder"
    elif case == "closed checkpoint":
        tiny_official_checkpoint(tmp_path / "closed.pth", "scannet20")
        args[1] = str(tmp_path / "closed.pth")
        expected = "has no open-vocabulary text head"
    elif case == "label set":
        args[args.index("--classes") + 1] = "matterport3d"
        expected = "prompt is known for 'scannet20' and 'coco'"
    else:  # the same architecture and tokenizer, other weights: not the encoder it was trained with
        other = tmp_path / "roberta"
        shutil.copytree(TINY_ROBERTA, other)
        config = transformers.RobertaConfig.from_pretrained(str(other))
        torch.manual_seed(1)
        transformers.RobertaModel(config).save_pretrained(str(other))
        args[-1] = str(other)
        expected = "text encoder .* differs from .*roberta-base folder the checkpoint was trained with"
    assert main(args) != 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(expected, err), err

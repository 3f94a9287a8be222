"""End-to-end parity with the WHOLE official ODIN model (tests/fixtures/README.md, "End-to-end
fixtures"): the official meta-architecture with its R50 ScanNet config ran once, with seeded
weights (tests/official_weights.py), in 3D mode on a 3-view posed RGB-D scene with depth holes,
an empty view and a padded size, and in 2D mode on one padded image. The same weights go
through our ``convert-weights`` path (``odinseg.checkpoint.convert_checkpoint``: odin_r50, ScanNet-20,
ODIN's class order, official token mode set automatically) and our model must reproduce, in
fp32, the class logits and mask logits of all 10 decoder outputs (max abs difference <= 1e-4)
and the official final instances (masks, classes exactly; scores <= 2e-4) and semantics, both
from the post-processing functions and from the public ``Segmenter``; and in fp64 the class
logits and final mask logits of the official model run again in float64, to 1e-9 relative.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from odinseg.model.batch import ImageBatch, SceneBatch
from odinseg.model.convert import odin_class_rows
from odinseg.model.postprocess import image_mask_logits, instances_from_logits, semantic_from_logits
from tests.official_weights import official_state

FIXTURES = Path(__file__).parent / "fixtures"
# fp32 max abs difference; measured spread (tests/fixtures/README.md): official fp32 reruns on
# two CPUs differ by <= 3.4e-5 on mask logits (values up to 16), the official fp32 run from its
# fp64 run by <= 3.1e-5; ours from official fp32 by <= 2.5e-5
TOL = 1e-4
# fp64 (odin_official_e2e_float64.safetensors, the official model run again in float64): max
# abs difference over the tensor's largest magnitude
FLOAT64_REL = 1e-9
# an instance score averages sigmoids over its mask, so it carries the logits' error and the
# pixels at the threshold: 1.06e-4 measured on a second x86_64 CPU (2D, a 0.11 score)
SCORE_TOL = 2e-4
pytestmark = pytest.mark.slow  # a ResNet-50 ODIN built, filled and run twice: ~30-40 s on 2 loaded cores


@pytest.fixture(scope="module")
def official():
    from safetensors import safe_open

    with safe_open(str(FIXTURES / "odin_official_e2e.safetensors"), framework="pt") as file:
        tensors = {k: file.get_tensor(k) for k in file.keys()}
        meta = file.metadata()
    manifest = json.loads((FIXTURES / "odin_official_e2e_manifest.json").read_text())
    return tensors, meta, manifest


@pytest.fixture(scope="module")
def converted(official):
    from odinseg.checkpoint import convert_checkpoint

    _, _, manifest = official
    model, config, classes, report = convert_checkpoint(official_state(manifest), fmt="odin", preset="odin_r50",
                                                   classes="scannet20")
    return model.eval(), config, classes, report


@pytest.fixture(scope="module")
def rows(converted):
    """Row of the official class head for each of our classes (ODIN orders ScanNet-20 its way)."""
    _, _, classes, _ = converted
    return torch.tensor(odin_class_rows(classes.ids, "scannet20"))


def scene_batch(tensors) -> SceneBatch:
    """The fixture's scene as the official loader saw it, but with the raw (holey) depth:
    official mode inpaints inside the model."""
    points = tensors["scene.points"]
    return SceneBatch(rgb=tensors["scene.rgb"], depth=tensors["scene.depth_mm"] / 1000,
                      intrinsics=tensors["scene.intrinsics"], cam_to_world=tensors["scene.cam_to_world"],
                      view_offsets=torch.tensor([0, 3]), points=points, point_offsets=torch.tensor([0, len(points)]),
                      segments=tensors["scene.segments"])


@pytest.fixture(scope="module")
def ours_3d(official, converted):
    with torch.no_grad():
        return converted[0](scene_batch(official[0]))


@pytest.fixture(scope="module")
def ours_2d(official, converted):
    tensors, _, _ = official
    with torch.no_grad():
        return converted[0](ImageBatch(rgb=tensors["2d.rgb"][None]))


def assert_same_instances(classes, masks, scores, reference_classes, reference_masks, reference_scores,
                          ambiguous: torch.Tensor | None = None):
    """The same instances in any order: ours (classes [K], masks [K,N] bool, scores [K]) and
    the reference pair one to one (an optimal assignment, so near-equal scores cannot
    mispair) such that each pair has the same class, scores within SCORE_TOL and equal masks
    except at ``ambiguous [N]`` points (where a mask logit lies within TOL of 0, so the
    threshold at 0 may fall either way on another CPU)."""
    from scipy.optimize import linear_sum_assignment

    assert len(classes) == len(reference_classes)
    free = ambiguous if ambiguous is not None else torch.zeros(masks.shape[1], dtype=torch.bool)
    differing = ((masks[:, None] != reference_masks[None]) & ~free).sum(-1).double()  # [K,K]
    compatible = (classes[:, None] == reference_classes[None]) & \
        ((scores[:, None] - reference_scores[None]).abs() <= SCORE_TOL)
    cost = torch.where(compatible, differing, torch.full_like(differing, 1e9))
    ours, theirs = linear_sum_assignment(cost.numpy())
    bad = [(int(i), int(j)) for i, j in zip(ours, theirs) if not compatible[i, j] or differing[i, j] > 0]
    assert not bad, f"{len(bad)} instances without an equal partner (e.g. ours {bad[0][0]})"


def near_zero(logits: torch.Tensor) -> torch.Tensor:
    """Points [N] where any query's mask logit (logits [Q,N]) is within TOL of 0."""
    return (logits.abs() <= TOL).any(0)


def assert_class_logits_match(class_logits: torch.Tensor, reference: torch.Tensor, rows: torch.Tensor) -> None:
    """Ours [L,Q,C+1] (our class order) against the official [L,Q,C+1] (official row order)."""
    assert class_logits.shape == reference.shape == (10, 100, 21)
    assert (class_logits[..., :-1] - reference[..., rows]).abs().max() <= TOL
    assert (class_logits[..., -1] - reference[..., -1]).abs().max() <= TOL


def assert_3d_logits_match(ours_3d, tensors, rows) -> None:
    """Class logits and per-target-point mask logits of every decoder output: the official
    segments' logits broadcast to points vs ours gathered through point_to_token."""
    assert_class_logits_match(ours_3d.class_logits[:, 0], tensors["3d.class_logits"], rows)
    reference_masks = tensors["3d.segment_mask_logits"][..., tensors["3d.point_to_segment"]]  # [L,Q,M]
    masks = ours_3d.mask_logits[0][..., ours_3d.point_to_token[0]]
    assert masks.shape == reference_masks.shape
    assert (masks - reference_masks).abs().max() <= TOL


def assert_3d_final_instances_and_semantics_match(ours_3d, tensors, rows, classes) -> None:
    """ODIN.inference_scannet_ghost (wall and floor skipped, top 100, score = class probability
    x mean sigmoid over the mask's target points) and inference_scannet_ghost_semantic."""
    class_logits = ours_3d.class_logits[-1, 0]
    point_logits = ours_3d.mask_logits[0][-1][:, ours_3d.point_to_token[0]]
    skip = [classes.ids.index(i) for i in classes.ids if i not in classes.instance_ids]
    masks, model_classes, scores = instances_from_logits(class_logits, point_logits, ignore_classes=skip)
    assert len(scores) == len(tensors["3d.instances.scores"]) == 100
    assert_same_instances(rows[model_classes] + 1, masks, scores,  # 1-based rows of the 18 kept classes
                          tensors["3d.instances.classes"], tensors["3d.instances.masks"].bool(),
                          tensors["3d.instances.scores"])
    semantic = semantic_from_logits(class_logits, point_logits)
    assert torch.equal(rows[semantic], tensors["3d.semantic"])


def assert_2d_final_instances_match(ours_2d, tensors, rows) -> None:
    """ODIN.inference_video / prepare_2d: top 100 over all 20 classes (SKIP_CLASSES_2D unset),
    masks bilinear to the padded size and cropped, score x mean sigmoid inside the mask."""
    logits = image_mask_logits(ours_2d.mask_logits[-1, 0], ours_2d.padded_hw, ours_2d.image_hw)  # [Q,H,W]
    masks, model_classes, scores = instances_from_logits(ours_2d.class_logits[-1, 0], logits.flatten(1))
    assert len(scores) == len(tensors["2d.instances.scores"]) == 100
    ambiguous = near_zero(logits.flatten(1))
    assert ambiguous.float().mean() < 0.01  # measured 0.24% of the pixels (R50): not a loophole
    assert_same_instances(rows[model_classes], masks, scores,  # prepare_2d keeps 0-based labels
                          tensors["2d.instances.classes"], tensors["2d.instances.masks"].bool().flatten(1),
                          tensors["2d.instances.scores"], ambiguous)


def test_fixture_is_the_official_commit(official):
    assert official[1]["official_commit"] == "9c67a0b09f18715e1333b3c379964e2eb7b05ffd"


def test_convert_weights_loads_every_official_key_in_official_mode(official, converted):
    _, _, manifest = official
    _, config, _, report = converted
    assert config.token_mode == "official"  # set by the converter, not by this test
    assert report.complete, report.summary()
    assert len(report.loaded) == len(manifest) - len(report.dropped)
    assert report.dropped == ["criterion.empty_weight"]  # the loss's no-object weight buffer


def test_3d_logits_of_every_decoder_output_match(official, ours_3d, rows):
    assert_3d_logits_match(ours_3d, official[0], rows)


def test_3d_final_instances_and_semantics_match(official, ours_3d, rows, converted):
    tensors, _, _ = official
    assert_3d_final_instances_and_semantics_match(ours_3d, tensors, rows, converted[2])
    assert tensors["3d.instances.masks"].any(1).sum() >= 10  # non-trivial: many non-empty masks


def test_2d_logits_of_every_decoder_output_match(official, ours_2d, rows):
    tensors, _, _ = official
    assert_class_logits_match(ours_2d.class_logits[:, 0], tensors["2d.class_logits"], rows)
    masks = ours_2d.mask_logits[:, 0]  # [L,Q,h,w] at stride 4 of the padded image
    assert masks.shape == tensors["2d.mask_logits"].shape == (10, 100, 8, 16)
    assert (masks - tensors["2d.mask_logits"]).abs().max() <= TOL


def test_2d_final_instances_match(official, ours_2d, rows):
    assert_2d_final_instances_match(ours_2d, official[0], rows)


def test_our_default_token_mode_does_not_reproduce_them(official, converted, rows):
    """The scene exercises what official mode changes (holes, an empty view, padding, world
    frame): the same weights in our default token mode miss the official logits by far."""
    tensors, _, _ = official
    model = converted[0]
    model.config.token_mode = "valid"
    try:
        with torch.no_grad():
            out = model(scene_batch(tensors))
    finally:
        model.config.token_mode = "official"
    assert (out.class_logits[:, 0, :, :-1] - tensors["3d.class_logits"][..., rows]).abs().max() > 0.1


def test_segmenter_gives_the_official_instances(official, converted, ours_2d):
    """The public API on the converted checkpoint (one pass over all views, native size):
    ``segment_scene`` gives the official 3D instances and semantics, ``segment_image`` the
    official 2D instances (prepare_2d keeps every class: SKIP_CLASSES_2D is unset), in label ids."""
    from odinseg.data.scene import Scene
    from odinseg.inference.api import Segmenter, SegmenterConfig
    from odinseg.model.convert import _ODIN_SCANNET20_ORDER

    tensors, _, _ = official
    model, _, classes, _ = converted
    segmenter = Segmenter(model, classes, config=SegmenterConfig(views_per_pass=0))
    label_of_row = torch.tensor(_ODIN_SCANNET20_ORDER)  # ODIN's head row -> NYU40 id
    scene = Scene(rgb=tensors["scene.rgb"], depth=tensors["scene.depth_mm"] / 1000,
                  intrinsics=tensors["scene.intrinsics"], cam_to_world=tensors["scene.cam_to_world"],
                  points=tensors["scene.points"], segments=tensors["scene.segments"])
    result = segmenter.segment_scene(scene)
    assert_same_instances(result.label_ids, result.masks, result.scores,
                          label_of_row[tensors["3d.instances.classes"] - 1], tensors["3d.instances.masks"].bool(),
                          tensors["3d.instances.scores"])
    assert torch.equal(result.semantic, label_of_row[tensors["3d.semantic"]])
    image = segmenter.segment_image(tensors["2d.rgb"])
    logits = image_mask_logits(ours_2d.mask_logits[-1, 0], ours_2d.padded_hw, ours_2d.image_hw)
    assert_same_instances(image.label_ids, image.masks.flatten(1), image.scores,
                          label_of_row[tensors["2d.instances.classes"]], tensors["2d.instances.masks"].bool().flatten(1),
                          tensors["2d.instances.scores"], near_zero(logits.flatten(1)))


def test_float64_run_matches_the_official_float64_run(official, converted, rows):
    """Our converted model in float64 against the official model run in float64 (every module,
    input and shim in double): class logits of all 10 outputs and the final mask logits, 3D and
    2D, to FLOAT64_REL of each tensor's largest magnitude (the run's own inputs: its float32
    arithmetic made the points and poses, and another CPU may round them differently)."""
    import copy

    from safetensors.torch import load_file

    reference = load_file(str(FIXTURES / "odin_official_e2e_float64.safetensors"))  # with its run's inputs
    model = copy.deepcopy(converted[0]).double()
    batch = scene_batch({**reference, "scene.depth_mm": reference["scene.depth_mm"].double()})
    with torch.no_grad():
        out_3d = model(batch)
        out_2d = model(ImageBatch(rgb=reference["2d.rgb"][None]))

    def relative(actual, expected):
        assert actual.dtype == expected.dtype == torch.float64
        return ((actual - expected).abs().max() / expected.abs().max()).item()

    for out, name in ((out_3d, "3d"), (out_2d, "2d")):
        class_logits, expected = out.class_logits[:, 0], reference[f"{name}.class_logits"]
        assert relative(class_logits[..., :-1], expected[..., rows]) <= FLOAT64_REL, name
        assert relative(class_logits[..., -1], expected[..., -1]) <= FLOAT64_REL, name
    assert relative(out_2d.mask_logits[-1, 0], reference["2d.final_mask_logits"]) <= FLOAT64_REL
    expected = reference["3d.final_segment_mask_logits"][:, reference["3d.point_to_segment"]]
    assert relative(out_3d.mask_logits[0][-1][:, out_3d.point_to_token[0]], expected) <= FLOAT64_REL

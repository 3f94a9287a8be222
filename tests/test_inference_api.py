"""The Python API on a randomly initialised odin_tiny saved as a checkpoint folder: loading,
3D / 2D segmentation against the model + post-processing composed by hand, multi-pass
merging, translation invariance, streaming, and one-line errors."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import pytest
import torch

import odinseg
from odinseg.checkpoint import save_model
from odinseg.data.classes import scannet20
from odinseg.data.scene import Scene
from odinseg.errors import InputError
from odinseg.geometry.sensor_cloud import sensor_cloud
from odinseg.inference.api import Segmenter, _merge_passes, export_checkpoint, load_model
from odinseg.model.batch import ImageBatch, SceneBatch
from odinseg.model.odin import ODIN
from odinseg.model.postprocess import instances_from_logits, semantic_from_logits
from odinseg.model.presets import odin_tiny

sys.path.insert(0, str(Path(__file__).parent))
from test_geometry_sensor_cloud import room_views  # noqa: E402

NATIVE = {"short_edge": None}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    config = odin_tiny(num_classes=20)
    model = ODIN(config)
    return save_model(model, config, scannet20(), tmp_path_factory.mktemp("ckpt") / "odin_tiny_random", half=True)


@pytest.fixture(scope="module")
def segmenter(checkpoint) -> Segmenter:
    return load_model(checkpoint, **NATIVE)


def room_scene(num_views: int = 4, hw=(36, 48), seed: int = 0) -> Scene:
    depth, K, poses, rgb = room_views(num_views=num_views, hw=hw, seed=seed)
    return Scene(rgb=rgb, depth=depth, intrinsics=K, cam_to_world=poses, scene_id="room",
                 frame_ids=list(range(10, 10 + num_views)))


@pytest.fixture(scope="module")
def scene4() -> Scene:
    return room_scene(num_views=4)


@pytest.fixture(scope="module")
def result_last3(segmenter, scene4):
    """Views 1..3 of scene4 through segment_scene (shared by several tests)."""
    return segmenter.segment_scene(scene4[1:4])


def test_load_model_upcasts_fp16_and_is_lazy_at_top_level(checkpoint, segmenter):
    from safetensors.torch import load_file

    stored = load_file(str(checkpoint / "model.safetensors"))
    assert all(t.dtype == torch.float16 for t in stored.values() if t.is_floating_point())
    state = segmenter.model.state_dict()
    for name, tensor in stored.items():
        assert state[name].dtype == (torch.float32 if tensor.is_floating_point() else tensor.dtype)
        torch.testing.assert_close(state[name], tensor.to(state[name].dtype), rtol=0, atol=0)
    assert odinseg.load_model is load_model
    assert segmenter.classes == scannet20()
    assert not segmenter.model.training


def test_segment_scene_is_the_model_plus_postprocessing(segmenter, scene4, result_last3):
    scene, result = scene4[1:4], result_last3
    # reference: the scene re-centred on its 16 cm-lattice origin (float64), the same targets
    # through the model and the contract's post-processing
    local, origin = segmenter.recentre(scene)
    steps = origin / 0.16
    assert torch.allclose(steps, steps.round(), atol=1e-9)
    torch.testing.assert_close(local.cam_to_world[:, :3, 3].double() + origin,
                               scene.cam_to_world[:, :3, 3].double(), rtol=0, atol=1e-6)
    targets = segmenter.prepare_targets(local)
    points, _, _ = sensor_cloud(local.depth, local.intrinsics, local.cam_to_world, local.rgb)
    torch.testing.assert_close(targets.points, points)
    torch.testing.assert_close(result.points, (points.double() + origin).float())
    with torch.inference_mode():
        out = segmenter.model(SceneBatch.from_scenes([targets]))
    class_logits, token_logits = out.class_logits[-1, 0], out.mask_logits[0][-1]
    ignore = [scannet20().index_of(1), scannet20().index_of(2)]  # wall, floor
    masks, classes, scores = instances_from_logits(class_logits, token_logits, ignore_classes=ignore)
    p2t = out.point_to_token[0]
    assert result.num_points == points.shape[0]
    assert result.num_instances == masks.shape[0] == 50
    order = torch.argsort(-scores, stable=True)
    torch.testing.assert_close(result.scores, scores[order])
    assert torch.equal(result.masks, masks[order][:, p2t])
    ids = torch.tensor(scannet20().ids)
    assert torch.equal(result.label_ids, ids[classes[order]])
    assert not set(result.label_ids.tolist()) & {1, 2}
    assert torch.equal(result.semantic, ids[semantic_from_logits(class_logits, token_logits)[p2t]])
    assert result.pixel_points.shape == (3, 36, 48) and result.frame_ids == [11, 12, 13]
    assert result.frame_masks(2).shape == (50, 36, 48)
    assert (result.pixel_points[scene.depth > 0] >= 0).all()


def test_mesh_targets_and_translation_by_the_16cm_grid(segmenter, scene4):
    scene = scene4[1:4]
    g = torch.Generator().manual_seed(0)
    points = torch.rand(700, 3, generator=g) * torch.tensor([4.0, 3.0, 2.5])
    mesh = dataclasses.replace(scene, points=points, segments=torch.arange(700) // 7)
    result = segmenter.segment_scene(mesh)
    assert torch.equal(result.points, points) and result.masks.shape[1] == 700
    # segments given: every mask is constant over a segment
    blocks = result.masks.reshape(result.num_instances, 100, 7)
    assert torch.equal(blocks.all(-1), blocks.any(-1))
    # the model's internal frame sits on the 16 cm grid: such a translation changes nothing
    offset = torch.tensor([1.6, -3.2, 0.48])
    moved = segmenter.segment_scene(mesh.translated(offset))
    torch.testing.assert_close(moved.points, points + offset, atol=1e-5, rtol=0)
    assert torch.equal(moved.masks, result.masks)
    torch.testing.assert_close(moved.scores, result.scores, atol=1e-4, rtol=0)


def test_multi_pass_merge():
    a = torch.tensor([[1, 1, 1, 0, 0, 0], [0, 0, 0, 1, 1, 0]], dtype=torch.bool)
    b = torch.tensor([[1, 1, 0, 0, 0, 0], [0, 0, 0, 1, 1, 0], [0, 0, 0, 1, 1, 0]], dtype=torch.bool)
    c = torch.tensor([[1, 1, 1, 1, 0, 0]], dtype=torch.bool)
    passes = [(a, torch.tensor([3, 4]), torch.tensor([0.9, 0.6])),
              (b, torch.tensor([3, 4, 5]), torch.tensor([0.8, 0.5, 0.4])),
              (c, torch.tensor([3]), torch.tensor([0.3]))]
    masks, classes, scores = _merge_passes(passes, merge_iou=0.5)
    # class 3: a0 (seed), b0 (IoU 2/3) and c0 (IoU 3/4) -> one group, majority mask
    # class 4: a1 + b1; class 5: b2 alone (another class)
    assert classes.tolist() == [3, 4, 5]
    torch.testing.assert_close(scores, torch.tensor([(0.9 + 0.8 + 0.3) / 3, (0.6 + 0.5) / 3, 0.4 / 3]))
    assert masks[0].tolist() == [True, True, True, False, False, False]
    assert masks[1].tolist() == a[1].tolist() and masks[2].tolist() == b[2].tolist()
    # one pass never merges with itself
    same = [(torch.ones(2, 4, dtype=torch.bool), torch.tensor([3, 3]), torch.tensor([0.5, 0.4]))]
    assert _merge_passes(same, merge_iou=0.5)[0].shape[0] == 2


def with_options(segmenter: Segmenter, **options) -> Segmenter:
    """The same model with other inference options."""
    return Segmenter(segmenter.model, segmenter.classes, config=dataclasses.replace(segmenter.config, **options))


def test_long_scenes_run_in_interleaved_passes(segmenter, scene4, result_last3, monkeypatch):
    segmenter = with_options(segmenter, views_per_pass=2)
    seen = []
    run_pass = segmenter._run_pass
    monkeypatch.setattr(segmenter, "_run_pass", lambda views: seen.append(views.frame_ids) or run_pass(views))
    two_passes = segmenter.segment_scene(scene4[1:4])
    assert seen == [[11, 13], [12]]  # interleaved: each pass spans the trajectory
    assert two_passes.num_points == result_last3.num_points
    assert (two_passes.scores[:-1] >= two_passes.scores[1:]).all()
    assert 50 <= two_passes.num_instances <= 100


def test_views_per_pass_zero_runs_all_views_in_one_pass(segmenter, scene4, result_last3, monkeypatch):
    segmenter = with_options(segmenter, views_per_pass=0)
    seen = []
    run_pass = segmenter._run_pass
    monkeypatch.setattr(segmenter, "_run_pass", lambda views: seen.append(views.frame_ids) or run_pass(views))
    one_pass = segmenter.segment_scene(scene4[1:4])
    assert seen == [[11, 12, 13]]
    assert torch.equal(one_pass.masks, result_last3.masks) and torch.equal(one_pass.scores, result_last3.scores)
    with pytest.raises(InputError, match="views_per_pass: expected >= 0"):
        with_options(segmenter, views_per_pass=-1)


def test_segment_image_matches_the_model_and_resizes_back(segmenter):
    g = torch.Generator().manual_seed(3)
    rgb = torch.randint(0, 256, (3, 50, 70), dtype=torch.uint8, generator=g)
    result = segmenter.segment_image(rgb.permute(1, 2, 0).numpy())  # HWC numpy accepted
    with torch.inference_mode():
        out = segmenter.model(ImageBatch(rgb[None]))
    logits = torch.nn.functional.interpolate(out.mask_logits[-1, 0][None], size=out.padded_hw,
                                             mode="bilinear", align_corners=False)[0, :, :50, :70]
    masks, classes, scores = instances_from_logits(out.class_logits[-1, 0], logits.flatten(1),
                                                   ignore_classes=segmenter.ignore_classes)
    order = torch.argsort(-scores, stable=True)  # ids in score order (issue 26 item 6), as in 3D
    assert torch.equal(result.masks, masks.reshape(-1, 50, 70)[order])
    torch.testing.assert_close(result.scores, scores[order])
    assert torch.equal(result.label_ids, torch.tensor(segmenter.classes.ids)[classes[order]])
    small = with_options(segmenter, short_edge=32).segment_image(rgb)
    assert small.masks.shape[1:] == (50, 70) and small.semantic.shape == (50, 70)
    # reference: segment the downscaled image natively, then upsample its masks
    from odinseg.data.scene import resize_image

    low = torch.from_numpy(resize_image(rgb.permute(1, 2, 0).numpy(), (32, 45), nearest=False)).permute(2, 0, 1)
    native = segmenter.segment_image(low)
    torch.testing.assert_close(small.scores, native.scores)
    up = torch.nn.functional.interpolate(native.masks[:, None].float(), size=(50, 70), mode="bilinear",
                                         align_corners=False)[:, 0] > 0.5
    assert torch.equal(small.masks, up)


def test_checkpoint_errors_are_one_line(tmp_path, checkpoint):
    with pytest.raises(InputError, match="not a checkpoint folder"):
        load_model(tmp_path / "missing")
    broken = tmp_path / "broken"
    broken.mkdir()
    for name in ("config.yaml", "classes.json"):
        (broken / name).write_bytes((checkpoint / name).read_bytes())
    with pytest.raises(InputError, match="model.safetensors: not found"):
        load_model(broken)
    (broken / "model.safetensors").write_bytes(b"\x00garbage")
    with pytest.raises(InputError, match="unreadable safetensors"):
        load_model(broken)
    (broken / "model.safetensors").write_bytes((checkpoint / "model.safetensors").read_bytes())
    (broken / "config.yaml").write_text("decoder:\n  num_queries: 7\n  layerz: 2\n")
    with pytest.raises(InputError, match="layerz"):
        load_model(broken)
    (broken / "config.yaml").write_bytes((checkpoint / "config.yaml").read_bytes())
    data = json.loads((checkpoint / "classes.json").read_text())
    data["ids"], data["names"], data["instance_ids"] = data["ids"][:5], data["names"][:5], [3, 4, 5]
    (broken / "classes.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match="predicts 20 classes"):
        load_model(broken, **NATIVE).segment_image(torch.zeros(3, 32, 32, dtype=torch.uint8))
    with pytest.raises(InputError, match="not a Segmenter option"):
        load_model(checkpoint, views_per_pas=3)


def test_export_checkpoint_writes_a_shippable_folder(tmp_path, checkpoint, segmenter):
    shipped = export_checkpoint(checkpoint, tmp_path / "shipped", short_edge=120, views_per_pass=12)
    assert sorted(p.name for p in shipped.iterdir()) == ["classes.json", "config.yaml", "inference.yaml",
                                                         "model.safetensors"]
    loaded = load_model(shipped, views_per_pass=7)  # explicit options win over inference.yaml
    assert loaded.config.short_edge == 120 and loaded.config.views_per_pass == 7
    for name, tensor in loaded.model.state_dict().items():
        assert torch.equal(tensor, segmenter.model.state_dict()[name])
    with pytest.raises(InputError, match="no trained weights"):
        export_checkpoint("odin_tiny", tmp_path / "x")


def test_model_size_and_where_it_came_from(tmp_path, checkpoint):
    shipped = export_checkpoint(checkpoint, tmp_path / "shipped", short_edge=120)
    loaded = load_model(shipped)
    assert loaded.model_size(480, 640) == (120, 160) and loaded.model_size(120, 160) == (120, 160)
    assert loaded.model_size(100, 90) == (100, 90)  # never upscaled
    assert loaded.describe_model_size(480, 640) == (
        f"model input: views at 160x120 (from 640x480), short_edge 120 from the checkpoint's "
        f"{shipped / 'inference.yaml'}")
    assert load_model(shipped, short_edge=None).describe_model_size(480, 640) == (
        "model input: views at 640x480, native size from the options")
    plain = load_model(checkpoint)  # no inference.yaml: the SegmenterConfig default
    assert not (checkpoint / "inference.yaml").exists()
    assert plain.describe_model_size(480, 640).endswith("views at 320x240 (from 640x480), short_edge 240 "
                                                        "from the default")


def test_shipped_model_sees_160x120_for_640x480():
    # README / MODEL_CARD say so: the shipped inference.yaml's short_edge is 120
    import yaml

    from odinseg.checkpoint import resolve_checkpoint

    folder = resolve_checkpoint(None)
    assert yaml.safe_load((folder / "inference.yaml").read_text())["short_edge"] == 120
    root = Path(__file__).resolve().parents[1]
    assert "160x120" in (root / "README.md").read_text() and "short_edge: 120" in (root / "README.md").read_text()
    assert "160x120" in (root / "MODEL_CARD.md").read_text()


def test_training_checkpoint_runs_at_its_trained_size(tmp_path, checkpoint, caplog):
    """A training checkpoint (RUN/checkpoints/step_<N>, no inference.yaml) sees views at the
    short edge of the frames it was trained on (data.image_size in its state.json), not 240;
    inference.yaml and explicit options still win; frames at their own size or an unreadable
    state.json leave the default."""
    import dataclasses

    import yaml

    from odinseg.config import config_to_dict
    from odinseg.train.checkpoint import save_checkpoint
    from odinseg.train.experiment import ExperimentConfig

    model = load_model(checkpoint).model

    def training_checkpoint(run: str, image_size) -> Path:
        config = ExperimentConfig()
        config = dataclasses.replace(config, data=dataclasses.replace(config.data, image_size=image_size))
        return save_checkpoint(tmp_path / run, 7, model_state=model.state_dict(),
                               model_config=yaml.safe_load((checkpoint / "config.yaml").read_text()),
                               classes=scannet20().to_json(), tensors={},
                               state={"step": 7, "config": config_to_dict(config)})

    trained = training_checkpoint("run120", (120, 160))
    loaded = load_model(trained)
    assert loaded.config.short_edge == 120 and loaded.model_size(480, 640) == (120, 160)
    assert loaded.describe_model_size(480, 640) == (
        "model input: views at 160x120 (from 640x480), short_edge 120 from the training checkpoint's "
        f"data.image_size 120x160 ({trained / 'state.json'})")
    assert load_model(trained, short_edge=240).config.short_edge == 240  # the options win
    assert load_model(training_checkpoint("run_portrait", (320, 200))).config.short_edge == 200
    assert load_model(training_checkpoint("run_native", None)).describe_model_size(480, 640).endswith(
        "short_edge 240 from the default")
    exported = export_checkpoint(trained, tmp_path / "shipped", short_edge=180)
    assert load_model(exported).config.short_edge == 180  # an inference.yaml wins
    (trained / "state.json").write_text("{not json")
    with caplog.at_level("WARNING"):
        assert load_model(trained).config.short_edge == 240
    assert "no training image size readable" in caplog.text

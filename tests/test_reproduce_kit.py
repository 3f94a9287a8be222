"""docs/reproduce.md cannot rot: every ``odinseg`` command on that page runs here, end to end,
on tiny raw fixtures of its dataset (the writers of the prepare tests, from each format's
documentation) and tiny official-layout ODIN checkpoints with random weights (the layout
tests/test_convert.py spells out; for Mask2Former COCO the R50 or Swin-B parity fixture's
manifest with seeded values), with ``--preset odin_tiny`` for ``odin_r50`` /
``odin_swin_b`` (those layouts are covered by test_convert.py), ``--device cpu``, one
worker, prepare at the fixture's frame size and test sizes of at most 32 pixels (everything
else as written). The numbers are not checked: that needs the real data and weights."""

from __future__ import annotations

import importlib.util
import json
import re
import shlex
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from odinseg.cli import main
from odinseg.evaluation import get_benchmark

pytestmark = pytest.mark.filterwarnings("ignore:.*non-finite poses:UserWarning")

DOC = Path(__file__).resolve().parents[1] / "docs" / "reproduce.md"
# section heading prefix -> dataset group (ScanNet200 runs on the ScanNet preparation)
GROUPS = {"ScanNet v2": "scannet", "ScanNet200": "scannet", "Matterport3D": "matterport3d", "S3DIS": "s3dis",
          "AI2THOR": "ai2thor", "COCO": "coco"}
SUBSTITUTE = {"odin_r50": "odin_tiny", "odin_swin_b": "odin_tiny", "cuda": "cpu"}
FIXTURE_SIZE = {"scannet": (48, 64), "matterport3d": (32, 40), "s3dis": (24, 24)}  # the raw fixtures' frames


def doc_commands() -> dict[str, list[str]]:
    """{dataset group: its odinseg command lines, in page order} from the bash blocks."""
    groups: dict[str, list[str]] = {}
    group, in_block = None, False
    for line in DOC.read_text().splitlines():
        if line.startswith("## "):
            group = next((g for prefix, g in GROUPS.items() if line[3:].startswith(prefix)), None)
        elif line.startswith("```"):
            in_block = line.strip() == "```bash" and not in_block
        elif in_block and line.startswith("odinseg "):
            assert group is not None, f"docs/reproduce.md: command outside a dataset section: {line}"
            groups.setdefault(group, []).append(line)
    return groups


def argv(line: str, paths: dict[str, Path], group: str, *, tiny: bool = True) -> list[str]:
    """The command's arguments with fixture paths, tiny presets (unless not ``tiny``), CPU, one
    worker, the fixture's frame size for prepare and a test size of at most 32 pixels (speed)."""
    text = re.sub(r"\$(\w+)", lambda m: str(paths[m.group(1)]), line)
    words = shlex.split(text)[1:]
    out = []
    for i, word in enumerate(words):
        if i and (words[i - 1] == "--device" or (tiny and words[i - 1] == "--preset")):
            word = SUBSTITUTE.get(word, word)
        elif i and words[i - 1] == "--workers":
            word = "1"
        elif i and words[i - 1] == "--short-edge" and int(word) > 0:
            word = str(min(int(word), 32))
        out.append(word)
    if out[0] == "prepare" and group in FIXTURE_SIZE:
        out += ["--image-size", *map(str, FIXTURE_SIZE[group])]
    return out


def tiny_official_checkpoint(path: Path, classes: str, *, open_vocab: bool = False) -> None:
    """An official ODIN checkpoint (ResNet-18 at odin_tiny's sizes) with random weights and the
    class head of ``classes``; ``open_vocab``: the joint ScanNet + COCO layout instead (the text
    head, with tests/fixtures/tiny_roberta as its frozen RoBERTa, test_convert.official_joint_state)."""
    from test_convert import official_joint_state, official_odin_resnet18_state

    from odinseg.data.classes import CLASS_LISTS
    from odinseg.model.odin import ODIN
    from odinseg.model.presets import odin_tiny

    torch.manual_seed(0)
    model = ODIN(odin_tiny(num_classes=20))
    state = official_odin_resnet18_state(model)
    num = len(CLASS_LISTS[classes]())
    generator = torch.Generator().manual_seed(num)
    d = state["sem_seg_head.predictor.class_embed.weight"].shape[1]
    state["sem_seg_head.predictor.class_embed.weight"] = torch.randn(num + 1, d, generator=generator)
    state["sem_seg_head.predictor.class_embed.bias"] = torch.randn(num + 1, generator=generator)
    state["criterion.empty_weight"] = torch.ones(num + 1)
    if open_vocab:
        state = official_joint_state(state, layers=model.config.decoder.layers)
    for key, value in state.items():  # tame the values so that activations stay finite
        if not value.is_floating_point() or ".lang_encoder.text_encoder." in key:  # RoBERTa: the folder's
            continue
        if key.endswith("running_var") or (value.dim() == 1 and key.endswith(".weight")):
            state[key] = torch.ones_like(value)  # norm scales and variances
        elif key.endswith("running_mean"):
            state[key] = torch.zeros_like(value)
        else:
            state[key] = value * 0.02
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model": state, "iteration": 1}, path)


TINY_ROBERTA = Path(__file__).parent / "fixtures" / "tiny_roberta"
MASK2FORMER_FIXTURES = {"mask2former_r50": "mask2former_official_parity.safetensors",
                        "mask2former_swin_b": "mask2former_swin_b_official_parity.safetensors"}


def tiny_mask2former_checkpoint(path: Path, preset: str) -> None:
    """A Mask2Former COCO model-zoo .pkl of ``preset`` (R50 or Swin-B) with the official keys
    and shapes (its parity fixture's manifest) and seeded values (seeded_weights.py)."""
    import importlib.util
    import pickle

    from safetensors import safe_open

    fixtures = Path(__file__).parent / "fixtures"
    with safe_open(str(fixtures / MASK2FORMER_FIXTURES[preset]), "pt") as handle:
        manifest = json.loads(handle.metadata()["manifest"])
    spec = importlib.util.spec_from_file_location("seeded_weights", fixtures / "mask2former_harness" / "seeded_weights.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    state = module.seeded_state(manifest)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as handle:
        pickle.dump({"model": {k: v.numpy() for k, v in state.items()}}, handle)


def write_coco(root: Path) -> None:
    """Two images and their instances file (COCO's format: polygons, original category ids)."""
    from PIL import Image

    rng = np.random.default_rng(0)
    (root / "val2017").mkdir(parents=True)
    (root / "annotations").mkdir()
    images, annotations = [], []
    for image_id in (139, 285):
        Image.fromarray(rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)).save(root / "val2017" / f"{image_id:012d}.jpg")
        images.append({"id": image_id, "file_name": f"{image_id:012d}.jpg", "height": 24, "width": 32})
        annotations.append({"id": image_id + 1, "image_id": image_id, "category_id": 62, "iscrowd": 0, "area": 80.0,
                            "bbox": [2, 2, 10, 8], "segmentation": [[2, 2, 12, 2, 12, 10, 2, 10]]})
    categories = [{"id": 1, "name": "person", "supercategory": "person"},
                  {"id": 62, "name": "chair", "supercategory": "furniture"}]
    (root / "annotations" / "instances_val2017.json").write_text(
        json.dumps({"images": images, "annotations": annotations, "categories": categories}))


def write_raw(group: str, raw: Path) -> None:
    if group == "coco":
        write_coco(raw)
    elif group == "scannet":
        from test_prepare_scannet import write_raw_scene, write_tsv

        write_raw_scene(raw, "scene0011_00", 3)
        write_tsv(raw / "scannetv2-labels.combined.tsv")
        (raw / "scannetv2_val.txt").write_text("scene0011_00\n")
    elif group == "matterport3d":
        from test_prepare_matterport3d import write_house

        write_house(raw / "v1" / "scans", "2azQ1b91cZZ", zipped=True)  # an official validation house
    elif group == "s3dis":
        from test_prepare_s3dis import camera_pose, write_frame, write_room

        write_room(raw / "Stanford3dDataset_v1.2", 5, "office_2", ["chair_1", "table_1", "wall_1"], 2)
        for frame in range(2):
            write_frame(raw / "area_5a", "bb2", "office_2", frame, camera_pose(frame), frame)
    else:
        from test_prepare_ai2thor import write_house

        write_house(raw, "scene_1300", 2)


def test_the_page_lists_every_dataset_and_row():
    groups = doc_commands()
    assert set(groups) == {"scannet", "matterport3d", "s3dis", "ai2thor", "coco"}
    counts = {g: sum(line.startswith("odinseg evaluate") for line in lines) for g, lines in groups.items()}
    assert counts == {"scannet": 7, "matterport3d": 4, "s3dis": 3, "ai2thor": 2, "coco": 3}
    for group, lines in groups.items():
        if group != "coco":  # COCO needs no preparation
            assert lines[0].startswith("odinseg prepare ")  # prepared before converting and evaluating


@pytest.mark.slow
@pytest.mark.parametrize("group", ["scannet", "matterport3d", "s3dis", "ai2thor", "coco"])
def test_every_command_runs_end_to_end(group, tmp_path, capsys):
    paths = {name: tmp_path / name.lower() for name in ("RAW", "DATA", "WEIGHTS", "CKPT", "RUNS")}
    write_raw(group, paths["RAW"] / group)
    runs = []
    joint_checkpoints = set()  # converted only where transformers is installed (the openvocab extra)
    for line in doc_commands()[group]:
        args = argv(line, paths, group)
        if "--text-encoder" in args and args[0] == "convert-weights":  # the joint checkpoint: needs transformers
            if importlib.util.find_spec("transformers") is None:
                joint_checkpoints.add(args[2])
                continue
            shutil.copytree(TINY_ROBERTA, args[args.index("--text-encoder") + 1], dirs_exist_ok=True)
            tiny_official_checkpoint(Path(args[1]), args[args.index("--classes") + 1], open_vocab=True)
        elif args[0] == "convert-weights" and "mask2former" in args:
            tiny_mask2former_checkpoint(Path(args[1]), args[args.index("--preset") + 1])
        elif args[0] == "convert-weights":
            tiny_official_checkpoint(Path(args[1]), args[args.index("--classes") + 1])
        elif args[0] == "evaluate" and args[args.index("--checkpoint") + 1] in joint_checkpoints:
            continue
        assert main(args) == 0, f"docs/reproduce.md: {line}\n{capsys.readouterr().err}"
        if args[0] == "evaluate":
            runs.append((Path(args[args.index("--out") + 1]), args))
    for out, args in runs:
        if "--coco" in args:
            assert set(json.loads((out / "coco.json").read_text())["classes"]) == {"person", "chair"}
            continue
        instance = json.loads((out / "instance.json").read_text())
        semantic = json.loads((out / "semantic.json").read_text())
        name = args[args.index("--benchmark") + 1] if "--benchmark" in args else None
        if name is not None:
            benchmark = get_benchmark(name)
            assert list(semantic["classes"]) == list(benchmark.classes.names)
            assert list(instance["classes"]) == list(benchmark.instance_names)
        timing = json.loads((out / "timing.json").read_text())
        assert all(np.isfinite(t["seconds"]) and t["points"] > 0 for t in timing.values())


@pytest.mark.slow
def test_the_scannet_r50_row_runs_with_its_real_preset(tmp_path, capsys):
    """The ScanNet ODIN-R50 row exactly as written (``--preset odin_r50``), on a checkpoint with
    every key and shape of the official R50 ScanNet model (the end-to-end parity fixture's
    manifest) and seeded values (tests/official_weights.py)."""
    from tests.official_weights import official_state

    paths = {name: tmp_path / name.lower() for name in ("RAW", "DATA", "WEIGHTS", "CKPT", "RUNS")}
    write_raw("scannet", paths["RAW"] / "scannet")
    manifest = json.loads((Path(__file__).parent / "fixtures" / "odin_official_e2e_manifest.json").read_text())
    lines = [line for line in doc_commands()["scannet"]
             if line.startswith("odinseg prepare") or "scannet_r50" in line]
    assert [line.split()[1] for line in lines] == ["prepare", "convert-weights", "evaluate"]
    for line in lines:
        args = argv(line, paths, "scannet", tiny=False)
        if args[0] == "convert-weights":
            assert args[args.index("--preset") + 1] == "odin_r50"
            Path(args[1]).parent.mkdir(parents=True)
            torch.save({"model": official_state(manifest)}, args[1])
        assert main(args) == 0, f"docs/reproduce.md: {line}\n{capsys.readouterr().err}"
    result = json.loads((paths["RUNS"] / "scannet_r50" / "instance.json").read_text())
    assert set(result["classes"]) == set(get_benchmark("scannet").instance_names)

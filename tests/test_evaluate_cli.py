"""``odinseg evaluate`` and the dataset label spaces it scores with: the class lists against
the official lists' facts, the 21-class mapping, its scores against ``odinseg eval`` on the
same files, resume and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from odinseg.cli import main
from odinseg.data.classes import (
    SCANNET20,
    ai2thor,
    matterport3d,
    matterport3d21,
    matterport3d_to_nyu40,
    s3dis,
)
from odinseg.errors import InputError
from odinseg.evaluation import get_benchmark

pytestmark = pytest.mark.filterwarnings("ignore:.*non-finite poses:UserWarning")


def test_class_lists_hold_the_official_facts():
    mp = matterport3d()
    assert len(mp) == 160 and mp.names[:4] == ("wall", "door", "ceiling", "floor") and mp.name_of(160) == "alarm"
    assert set(mp.instance_ids) == set(mp.ids)  # the official evaluation scores all 160
    mapped = {i: n for i, n in matterport3d_to_nyu40().items() if n}
    assert len(mapped) == 42 and set(mapped.values()) == set(SCANNET20) | {22}  # ScanNet-20 + ceiling
    assert mapped[mp.ids[mp.names.index("refridgerator")]] == 24  # the official spelling
    assert matterport3d21().names == tuple(n for i, n in sorted({**SCANNET20, 22: "ceiling"}.items()))
    assert s3dis().names[0] == "ceiling" and s3dis().name_of(13) == "clutter" and len(s3dis().instance_ids) == 13
    thor = ai2thor()
    assert len(thor) == 117 and thor.names[-2:] == ("Wall", "Floor") and thor.name_of(40) == "Chair"
    assert 116 not in thor.instance_ids and len(thor.instance_ids) == 115
    assert get_benchmark("matterport3d21").label_ids == get_benchmark("scannet").label_ids  # NYU40


def test_each_class_list_has_its_benchmark_for_training_and_validation():
    from odinseg.data.classes import CLASS_LISTS, ClassList
    from odinseg.evaluation.benchmarks import BENCHMARK_OF_CLASSES, benchmark_for_classes
    from odinseg.train.data import class_list

    assert set(BENCHMARK_OF_CLASSES) == set(CLASS_LISTS) - {"coco"}  # COCO is 2D: scored with pycocotools
    for name, factory in CLASS_LISTS.items():
        assert class_list(name) == factory()
        if name in BENCHMARK_OF_CLASSES:
            assert benchmark_for_classes(factory()).classes == factory()
    other = ClassList(name="scannet20-seen", ids=(1, 3), names=("wall", "cabinet"), instance_ids=(3,))
    assert benchmark_for_classes(other).name == "scannet"


def test_odin_class_rows_of_the_identity_heads():
    from odinseg.model.convert import odin_class_rows

    assert odin_class_rows(s3dis().ids, "s3dis") == list(range(13))
    assert odin_class_rows(ai2thor().ids, "ai2thor")[-1] == 116
    with pytest.raises(InputError, match="class ids 1..N"):
        odin_class_rows((2, 3), "s3dis")


def test_official_frame_subsampling():
    from odinseg.cli.evaluate import official_frames

    assert official_frames(10, 4).tolist() == [0, 2, 4, 6]  # k = 10 // 4, not spread to the end
    assert official_frames(339, 170).tolist() == list(range(170))  # k = 1: the first 170
    assert official_frames(3, 5).tolist() == [0, 1, 2]


def test_coco_test_size_is_detectron2_resize_shortest_edge():
    from odinseg.cli.evaluate import coco_test_size

    assert coco_test_size(480, 640, 800, 1333) == (800, 1067)  # up, as COCO's 640x480 images are
    assert coco_test_size(300, 1000, 800, 1333) == (400, 1333)  # the longer edge capped
    assert coco_test_size(1600, 1200, 800, 1333) == (1067, 800)


def test_predictions_map_onto_the_21_classes():
    from odinseg.cli.evaluate import _map_to_21
    from odinseg.inference.results import SceneInstances

    ids = {n: i for i, n in zip(matterport3d().ids, matterport3d().names)}
    labels = torch.tensor([ids["chair"], ids["pillow"], ids["coffee table"]])
    result = SceneInstances(points=torch.zeros(3, 3), masks=torch.eye(3, dtype=torch.bool), label_ids=labels,
                            scores=torch.tensor([0.9, 0.8, 0.7]), semantic=labels.clone(), classes=matterport3d())
    mapped = _map_to_21(result)
    assert mapped.label_ids.tolist() == [5, 39] and mapped.scores.tolist() == pytest.approx([0.9, 0.7])
    assert mapped.masks.tolist() == [[True, False, False], [False, False, True]]
    assert mapped.semantic.tolist() == [5, 0, 39] and mapped.classes.name == "matterport3d21"


@pytest.fixture(scope="module")
def prepared_s3dis(tmp_path_factory):
    from test_prepare_s3dis import camera_pose, write_frame, write_room

    from odinseg.checkpoint import save_model
    from odinseg.data.prepare.s3dis import prepare_s3dis
    from odinseg.model.odin import ODIN
    from odinseg.model.presets import odin_tiny

    root = tmp_path_factory.mktemp("raw")
    write_room(root / "Stanford3dDataset_v1.2", 5, "office_2", ["chair_1", "table_1", "wall_1"], 2)
    write_room(root / "Stanford3dDataset_v1.2", 5, "office_3", ["board_1", "chair_2"], 3)
    for frame in range(2):
        write_frame(root / "area_5a", "bb2", "office_2", frame, camera_pose(frame), frame)
        write_frame(root / "area_5a", "cc2", "office_3", frame, camera_pose(frame + 7), frame + 7)
    data = tmp_path_factory.mktemp("data")
    prepare_s3dis(root, data, progress=False)
    torch.manual_seed(0)
    config = odin_tiny(num_classes=13)
    checkpoint = tmp_path_factory.mktemp("ckpt") / "s3dis_tiny"
    save_model(ODIN(config), config, s3dis(), checkpoint)
    return data, checkpoint


def test_scores_equal_odinseg_eval_on_the_same_files_and_rerun_resumes(prepared_s3dis, tmp_path):
    data, checkpoint = prepared_s3dis
    run = tmp_path / "run"
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--data", str(data), "--out", str(run),
                 "--short-edge", "16"]) == 0
    timing = json.loads((run / "timing.json").read_text())
    assert sorted(timing) == ["area_5_office_2", "area_5_office_3"] and timing["area_5_office_2"]["views"] == 2
    for task in ("instance", "semantic"):
        assert main(["eval", "--task", task, "--benchmark", "s3dis", "--pred", str(run / "predictions" / task),
                     "--gt", str(data / f"gt_{task}"), "--json", str(tmp_path / f"{task}.json")]) == 0
        assert json.loads((tmp_path / f"{task}.json").read_text()) == json.loads((run / f"{task}.json").read_text())
    stamp = (run / "predictions" / "instance" / "area_5_office_3.txt").stat().st_mtime_ns
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--data", str(data), "--out", str(run),
                 "--short-edge", "16"]) == 0
    assert (run / "predictions" / "instance" / "area_5_office_3.txt").stat().st_mtime_ns == stamp
    semantic = json.loads((run / "semantic.json").read_text())
    assert list(semantic["classes"]) == list(s3dis().names)


def test_bad_input(prepared_s3dis, tmp_path, capsys):
    data, checkpoint = prepared_s3dis
    cases = [
        (["--benchmark", "scannet"], "--benchmark scannet: the checkpoint predicts 's3dis' classes"),
        (["--split", "test"], "splits/test.txt: split list not found"),
        (["--max-frames", "0"], "--max-frames: expected an integer >= 1"),
    ]
    for extra, message in cases:
        code = main(["evaluate", "--checkpoint", str(checkpoint), "--data", str(data), "--out", str(tmp_path / "o"),
                     *extra])
        err = capsys.readouterr().err.strip().splitlines()
        assert code != 0 and len(err) == 1 and message in err[0], err
    (data / "gt_semantic" / "area_5_office_3.txt").rename(tmp_path / "moved.txt")
    try:
        assert main(["evaluate", "--checkpoint", str(checkpoint), "--data", str(data), "--out", str(tmp_path / "o")]) != 0
        assert "gt_semantic/area_5_office_3.txt: semantic ground truth of area_5_office_3 not found" in capsys.readouterr().err
    finally:
        (tmp_path / "moved.txt").rename(data / "gt_semantic" / "area_5_office_3.txt")


def test_per_frame_intrinsics_need_every_frame(tmp_path):
    from odinseg.data.scannet import read_scannet_scene
    from odinseg.errors import InputError

    for sub in ("color", "depth", "pose", "intrinsic"):
        (tmp_path / sub).mkdir()
    from PIL import Image

    for i in range(2):
        Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "color" / f"{i}.png")
        Image.fromarray(np.full((8, 8), 1000, np.uint16)).save(tmp_path / "depth" / f"{i}.png")
        np.savetxt(tmp_path / "pose" / f"{i}.txt", np.eye(4))
    np.savetxt(tmp_path / "intrinsic" / "0.txt", np.array([[5.0, 0, 4], [0, 6, 4], [0, 0, 1]]))
    with pytest.raises(InputError, match=r"intrinsic: per-frame intrinsics but no 1.txt for frame 1"):
        read_scannet_scene(tmp_path, load_labels=False, load_mesh=False)
    np.savetxt(tmp_path / "intrinsic" / "1.txt", np.array([[7.0, 0, 3], [0, 8, 3], [0, 0, 1]]))
    scene = read_scannet_scene(tmp_path, load_labels=False, load_mesh=False)
    assert scene.intrinsics[:, 0, 0].tolist() == [5.0, 7.0] and scene.intrinsics[1, 1, 2] == 3.0


def test_coco_mode_scores_equal_odinseg_eval_on_its_results(tmp_path):
    pytest.importorskip("pycocotools")
    from PIL import Image

    from odinseg.checkpoint import save_model
    from odinseg.data.classes import ClassList
    from odinseg.model.odin import ODIN
    from odinseg.model.presets import odin_tiny

    images = tmp_path / "images"
    images.mkdir()
    rng = np.random.default_rng(0)
    entries, annotations = [], []
    for image_id in (4, 9):
        Image.fromarray(rng.integers(0, 256, (32, 40, 3), dtype=np.uint8)).save(images / f"{image_id}.png")
        entries.append({"id": image_id, "file_name": f"{image_id}.png", "height": 32, "width": 40})
        annotations.append({"id": image_id * 10, "image_id": image_id, "category_id": 3, "iscrowd": 0, "area": 120.0,
                            "bbox": [4, 4, 12, 10], "segmentation": [[4, 4, 16, 4, 16, 14, 4, 14]]})
    gt = {"images": entries, "annotations": annotations,
          "categories": [{"id": 1, "name": "person"}, {"id": 3, "name": "car"}]}
    (tmp_path / "instances.json").write_text(json.dumps(gt))
    torch.manual_seed(0)
    config = odin_tiny(num_classes=3)
    classes = ClassList(name="coco-mini", ids=(1, 3, 5), names=("person", "car", "bus"), instance_ids=(1, 3, 5))
    save_model(ODIN(config), config, classes, tmp_path / "ckpt")
    out = tmp_path / "run"
    assert main(["evaluate", "--checkpoint", str(tmp_path / "ckpt"), "--coco", str(tmp_path / "instances.json"),
                 "--images", str(images), "--out", str(out), "--short-edge", "48"]) == 0  # upscaled, as COCO's
    results = json.loads((out / "coco_results.json").read_text())
    assert results and {r["category_id"] for r in results} <= {1, 3} and {r["image_id"] for r in results} == {4, 9}
    assert main(["eval", "--task", "coco", "--gt", str(tmp_path / "instances.json"), "--pred",
                 str(out / "coco_results.json"), "--json", str(tmp_path / "coco.json")]) == 0
    assert json.loads((tmp_path / "coco.json").read_text()) == json.loads((out / "coco.json").read_text())
    assert main(["evaluate", "--checkpoint", str(tmp_path / "ckpt"), "--coco", str(tmp_path / "instances.json"),
                 "--out", str(out)]) != 0  # --images missing


def test_split_all_is_every_scene_folder(tmp_path):
    from odinseg.cli.evaluate import _scenes

    for scene in ("scene0001_00", "scene0000_00"):
        for sub in ("color", "pose"):
            (tmp_path / scene / sub).mkdir(parents=True)
    for other in ("gt_instance", "gt_semantic", "splits", ".cache"):  # what synth and prepare write beside them
        (tmp_path / other).mkdir()
    assert _scenes(tmp_path, "all") == ["scene0000_00", "scene0001_00"]
    with pytest.raises(InputError, match="no scene folders"):
        _scenes(tmp_path / "gt_instance", "all")


def _files(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_two_gloo_processes_share_the_scenes_and_equal_one_process(prepared_s3dis, tmp_path):
    import os
    import subprocess
    import sys

    from test_train_ddp import free_port

    data, checkpoint = prepared_s3dis
    args = ["evaluate", "--checkpoint", str(checkpoint), "--data", str(data), "--short-edge", "16"]
    torch.set_num_threads(1)
    assert main([*args, "--out", str(tmp_path / "one")]) == 0
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_addr=127.0.0.1",
               "-m", "odinseg", *args, "--out", str(tmp_path / "two")]
    run = subprocess.run(command[:4] + [f"--master_port={free_port()}"] + command[4:], capture_output=True,
                         text=True, timeout=600, env=env)
    assert run.returncode == 0, run.stderr[-3000:]
    one, two = tmp_path / "one", tmp_path / "two"
    for name in ("instance.json", "semantic.json"):
        assert (two / name).read_bytes() == (one / name).read_bytes()
    predictions = _files(one / "predictions")
    assert len(predictions) > 4 and _files(two / "predictions") == predictions  # byte for byte
    timing = json.loads((two / "timing.json").read_text())
    assert {s: t["rank"] for s, t in timing.items()} == {"area_5_office_2": 0, "area_5_office_3": 1}  # i % 2
    assert [t["rank"] for t in json.loads((one / "timing.json").read_text()).values()] == [0, 0]
    assert not list(two.glob("timing.rank*.json"))  # merged by rank 0
    # resume: rank 1's scene lost -> only it runs again, on rank 1; the scores are unchanged
    for path in (two / "predictions").rglob("area_5_office_3*"):
        path.unlink() if path.is_file() else None
    stamp = (two / "predictions" / "instance" / "area_5_office_2.txt").stat().st_mtime_ns
    run = subprocess.run(command[:4] + [f"--master_port={free_port()}"] + command[4:], capture_output=True,
                         text=True, timeout=600, env=env)
    assert run.returncode == 0, run.stderr[-3000:]
    assert (two / "predictions" / "instance" / "area_5_office_2.txt").stat().st_mtime_ns == stamp
    assert _files(two / "predictions") == predictions
    assert (two / "instance.json").read_bytes() == (one / "instance.json").read_bytes()
    assert set(json.loads((two / "timing.json").read_text())) == {"area_5_office_2", "area_5_office_3"}


def test_a_failing_rank_stops_every_rank_with_its_name(prepared_s3dis, tmp_path):
    import os
    import shutil
    import subprocess
    import sys

    from test_train_ddp import free_port

    data, checkpoint = prepared_s3dis
    broken = tmp_path / "data"
    shutil.copytree(data, broken)
    shutil.rmtree(broken / "area_5_office_3" / "depth")  # rank 1's scene cannot be read
    run = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
                          "--master_addr=127.0.0.1", f"--master_port={free_port()}", "-m", "odinseg", "evaluate",
                          "--checkpoint", str(checkpoint), "--data", str(broken), "--short-edge", "16", "--out",
                          str(tmp_path / "run")], capture_output=True, text=True, timeout=600,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode != 0
    assert "evaluate: rank(s) 1 failed (see their errors)" in run.stderr, run.stderr[-3000:]
    assert (tmp_path / "run" / "predictions" / "instance" / "area_5_office_2.txt").is_file()  # rank 0's is kept
    assert not (tmp_path / "run" / "instance.json").exists()

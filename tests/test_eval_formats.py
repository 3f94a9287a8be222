"""ScanNet submission files, benchmark class lists and the ``odinseg eval`` command."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from odinseg.cli import main
from odinseg.data.classes import ClassList, scannet20
from odinseg.errors import InputError
from odinseg.evaluation.benchmarks import benchmark_from_tsv, get_benchmark, scannet_benchmark
from odinseg.evaluation.instance import evaluate_instances
from odinseg.evaluation.scannet_format import (
    read_instance_predictions,
    read_int_file,
    scene_pairs,
    vertex_predictions,
    write_instance_predictions,
    write_int_file,
    write_semantic_predictions,
)
from odinseg.evaluation.semantic import evaluate_semantic

SCANNET = scannet_benchmark()
CHAIR, TABLE = 5, 7


def small_dataset(num_points: int = 600):
    rng = np.random.default_rng(0)
    gts, preds = {}, {}
    for k in range(3):
        gt = np.zeros(num_points, dtype=np.int64)
        gt[0:200] = CHAIR * 1000 + 1
        gt[200:350] = TABLE * 1000 + 2
        gt[350:500] = 1 * 1000 + 3  # wall
        masks = np.zeros((4, num_points), dtype=bool)
        masks[0, 0:190] = True
        masks[1, 200:360] = True
        masks[2, 350:500] = True
        masks[3, rng.integers(0, num_points, 200)] = True
        preds[f"scene000{k}_00"] = [(m, lab, float(s)) for m, lab, s in
                                    zip(masks, [CHAIR, TABLE, 1, CHAIR], rng.random(4))]
        gts[f"scene000{k}_00"] = gt
    return preds, gts


def write_dataset(tmp_path, preds, gts):
    pred_dir, gt_dir = tmp_path / "pred", tmp_path / "gt"
    for scene in gts:
        masks = np.array([p[0] for p in preds[scene]])
        write_instance_predictions(pred_dir, scene, masks, [p[1] for p in preds[scene]], [p[2] for p in preds[scene]])
        write_int_file(gt_dir / f"{scene}.txt", gts[scene])
    return pred_dir, gt_dir


def test_instance_files_round_trip_exactly(tmp_path):
    preds, gts = small_dataset()
    pred_dir, _ = write_dataset(tmp_path, preds, gts)
    scene = "scene0000_00"
    lines = (pred_dir / f"{scene}.txt").read_text().splitlines()
    assert lines[0].startswith(f"pred_mask/{scene}_0.txt 5 ")
    assert (pred_dir / "pred_mask" / f"{scene}_0.txt").read_text().splitlines()[:2] == ["1", "1"]
    back = read_instance_predictions(pred_dir, scene, 600, benchmark=SCANNET)
    for (m0, l0, s0), (m1, l1, s1) in zip(preds[scene], back):
        np.testing.assert_array_equal(m0, m1)
        assert (l0, s0) == (l1, s1)  # scores are written with full precision
    # a mask written as other nonzero integers, like some methods do
    (pred_dir / "pred_mask" / f"{scene}_0.txt").write_text("".join(f"{7 * int(v)}\n" for v in preds[scene][0][0]))
    np.testing.assert_array_equal(read_instance_predictions(pred_dir, scene, 600)[0][0], preds[scene][0][0])


def test_read_int_file_errors(tmp_path):
    path = tmp_path / "x.txt"
    path.write_text("1\n2\nabc\n4\n")
    with pytest.raises(InputError, match=r"x.txt line 3: expected one integer, got b'abc'"):
        read_int_file(path)
    for text in ("1\n2 3\n", "1\n\n3\n", "1\n99999999999999999999\n"):
        path.write_text(text)
        with pytest.raises(InputError, match="x.txt line 2: expected one integer"):
            read_int_file(path)
    path.write_text("1\n0\n1\n")
    with pytest.raises(InputError, match=r"x.txt: 3 lines, expected 4 \(from the mesh\)"):
        read_int_file(path, num_lines=4, expected="from the mesh")
    with pytest.raises(InputError, match="missing.txt: cannot read"):
        read_int_file(tmp_path / "missing.txt")
    np.testing.assert_array_equal(read_int_file(path), [1, 0, 1])


@pytest.mark.parametrize("line, message", [
    ("pred_mask/scene0000_00_0.txt 5", "line 2: expected '<relative mask path> <label id> <score>'"),
    ("pred_mask/scene0000_00_0.txt 41 0.5", "line 2: label id 41 is not in the scannet label space"),
    ("pred_mask/scene0000_00_0.txt 5 1.5", r"line 2: score 1.5 is outside \[0, 1\]"),
    ("pred_mask/scene0000_00_0.txt 5 nan", r"line 2: score nan is outside \[0, 1\]"),
    ("pred_mask/scene0000_00_0.txt 5.5 0.5", "line 2: label id '5.5' is not an integer"),
    ("pred_mask/scene0000_00_2.txt x 0.5", "line 2: expected a numeric label id and score"),
    ("/etc/passwd 5 0.5", "line 2: mask path '/etc/passwd' must be relative"),
    ("../outside.txt 5 0.5", "line 2: mask path '../outside.txt' points outside the prediction folder"),
    ("pred_mask/scene0000_00_1.txt 5 0.5", "line 2: mask file 'pred_mask/scene0000_00_1.txt' already listed on line 1"),
    ("pred_mask/nothing.txt 5 0.5", "nothing.txt: cannot read"),
])
def test_prediction_file_errors_name_file_and_line(tmp_path, line, message):
    preds, gts = small_dataset()
    pred_dir, _ = write_dataset(tmp_path, preds, gts)
    path = pred_dir / "scene0000_00.txt"
    first = path.read_text().splitlines()[1]
    path.write_text(first + "\n" + line + "\n")
    with pytest.raises(InputError, match=message) as error:
        read_instance_predictions(pred_dir, "scene0000_00", 600, benchmark=SCANNET)
    assert str(path) in str(error.value) or "nothing.txt" in str(error.value)
    assert "\n" not in str(error.value)


def test_vertex_predictions_map_tokens_and_class_indices():
    classes = scannet20()
    masks = np.array([[True, False, True], [False, True, False]])  # [K=2, T=3]
    point_to_token = np.array([0, 0, 1, 2, 2])
    vertex_masks, label_ids, scores = vertex_predictions(masks, [4, 0], [0.5, 0.25], classes,
                                                         point_to_token=point_to_token)
    np.testing.assert_array_equal(vertex_masks, [[1, 1, 0, 1, 1], [0, 0, 1, 0, 0]])
    np.testing.assert_array_equal(label_ids, [5, 1])  # chair, wall
    with pytest.raises(InputError, match="class indices"):
        vertex_predictions(masks, [20, 0], [0.5, 0.25], classes)


def test_scene_pairs_errors(tmp_path):
    preds, gts = small_dataset()
    pred_dir, gt_dir = write_dataset(tmp_path, preds, gts)
    (pred_dir / "semantic_instance_evaluation.txt").write_text("")  # the official script's output
    assert [p[0] for p in scene_pairs(pred_dir, gt_dir)] == sorted(gts)
    (pred_dir / "scene0002_00.txt").unlink()
    with pytest.raises(InputError, match="scene0002_00.txt: missing prediction for ground-truth scene"):
        scene_pairs(pred_dir, gt_dir)
    (pred_dir / "scene0002_00.txt").write_text("")
    (pred_dir / "scene0009_00.txt").write_text("")
    with pytest.raises(InputError, match="scene0009_00.txt: prediction file does not match any ground-truth"):
        scene_pairs(pred_dir, gt_dir)


def test_benchmark_from_tsv(tmp_path):
    path = tmp_path / "mine.tsv"
    path.write_text("id\tname\tinstance\tsplit\n1\tfloor\t0\thead\n4\tmug\t1\ttail\n9\tbook\t\thead\n")
    bench = benchmark_from_tsv(path)
    assert bench.classes == ClassList("mine", (1, 4, 9), ("floor", "mug", "book"), (4, 9))
    assert bench.splits == {"head": (1, 9), "tail": (4,)} and bench.instance_splits()["head"] == (9,)
    assert get_benchmark(path) == bench
    path.write_text("id\tname\n1\ta\n1\tb\n")
    with pytest.raises(InputError, match="mine.tsv line 3: duplicate class id 1"):
        benchmark_from_tsv(path)
    path.write_text("number\tname\n1\ta\n")
    with pytest.raises(InputError, match="columns 'id' and 'name'"):
        benchmark_from_tsv(path)
    with pytest.raises(InputError, match="benchmark 'scannet100'"):
        get_benchmark("scannet100")


def test_cli_instance_table_and_json(tmp_path, capsys):
    preds, gts = small_dataset()
    pred_dir, gt_dir = write_dataset(tmp_path, preds, gts)
    out = tmp_path / "result.json"
    assert main(["eval", "--task", "instance", "--benchmark", "scannet", "--pred", str(pred_dir),
                 "--gt", str(gt_dir), "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "what           :             AP         AP_50%         AP_25%" in table
    assert "average" in table and "chair" in table and "nan" in table
    written = json.loads(out.read_text())
    expected = evaluate_instances(preds, gts, SCANNET)
    assert set(written) == {"all_ap", "all_ap_50%", "all_ap_25%", "classes"}
    assert list(written["classes"]) == list(SCANNET.instance_names)
    assert written["classes"]["bed"] == {"ap": None, "ap50%": None, "ap25%": None}  # NaN as null
    assert written["all_ap"] == expected["all_ap"]
    assert written["classes"]["chair"]["ap"] == expected["classes"]["chair"]["ap"]


def test_cli_scannet200_and_tsv_benchmarks(tmp_path, capsys):
    gt = np.zeros(300, dtype=np.int64)
    gt[:200] = 2 * 1000 + 1  # ScanNet200 chair
    write_int_file(tmp_path / "gt" / "s.txt", gt)
    write_instance_predictions(tmp_path / "pred", "s", gt[None] > 0, [2], [0.5])
    assert main(["eval", "--task", "instance", "--benchmark", "scannet200", "--pred",
                 str(tmp_path / "pred"), "--gt", str(tmp_path / "gt"), "--json", str(tmp_path / "r.json")]) == 0
    assert "average head" in capsys.readouterr().out
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["head_ap"] == 1.0 and result["tail_ap"] is None
    (tmp_path / "mine.tsv").write_text("id\tname\n2\tchair\n")
    assert main(["eval", "--task", "instance", "--benchmark", str(tmp_path / "mine.tsv"), "--pred",
                 str(tmp_path / "pred"), "--gt", str(tmp_path / "gt")]) == 0
    assert "chair" in capsys.readouterr().out


def test_cli_semantic(tmp_path, capsys):
    rng = np.random.default_rng(1)
    gts = {f"s{k}": rng.integers(0, 41, 500) for k in range(2)}
    preds = {s: np.where(rng.random(500) < 0.5, g, rng.integers(0, 41, 500)) for s, g in gts.items()}
    for s in gts:
        write_semantic_predictions(tmp_path / "pred", s, preds[s])
        write_int_file(tmp_path / "gt" / f"{s}.txt", gts[s])
    assert main(["eval", "--task", "semantic", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt"),
                 "--json", str(tmp_path / "r.json")]) == 0
    assert "shower curtain" in capsys.readouterr().out
    written = json.loads((tmp_path / "r.json").read_text())
    expected = evaluate_semantic(preds, gts, SCANNET)
    assert set(written) == {"miou", "classes"} and written["miou"] == expected["miou"]
    assert not math.isnan(written["classes"]["wall"]["iou"])


@pytest.mark.parametrize("breakage, message", [
    ("missing", "missing prediction for ground-truth scene 'scene0001_00'"),
    ("lines", "scene0001_00_2.txt: 599 lines, expected 600 (one per vertex, as in"),
    ("label", "scene0001_00.txt line 1: label id 99 is not in the scannet label space"),
    ("score", r"scene0001_00.txt line 1: score 7 is outside \[0, 1\]"),
    ("unreadable", "scene0001_00_1.txt: cannot read"),
    ("gt", "gt/scene0001_00.txt line 2: expected one integer"),
])
def test_cli_errors_are_one_line(tmp_path, capsys, breakage, message):
    preds, gts = small_dataset()
    pred_dir, gt_dir = write_dataset(tmp_path, preds, gts)
    scene = "scene0001_00"
    pred_file = pred_dir / f"{scene}.txt"
    first, *rest = pred_file.read_text().splitlines()
    if breakage == "missing":
        pred_file.unlink()
    elif breakage == "lines":
        mask = pred_dir / "pred_mask" / f"{scene}_2.txt"
        mask.write_text("\n".join(mask.read_text().splitlines()[:-1]) + "\n")
    elif breakage == "label":
        pred_file.write_text("\n".join([first.split()[0] + " 99 0.5", *rest]) + "\n")
    elif breakage == "score":
        pred_file.write_text("\n".join([first.split()[0] + " 5 7", *rest]) + "\n")
    elif breakage == "unreadable":
        mask = pred_dir / "pred_mask" / f"{scene}_1.txt"
        mask.unlink()
        mask.mkdir()
    else:
        (gt_dir / f"{scene}.txt").write_text("5001\n5001.0\n")
    code = main(["eval", "--task", "instance", "--pred", str(pred_dir), "--gt", str(gt_dir)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert message in err or __import__("re").search(message, err), err


def test_cli_module_import_is_light_and_exports_are_lazy():
    import subprocess
    import sys

    code = ("import sys, odinseg.cli.eval, odinseg.evaluation as e; "
            "assert 'numpy' not in sys.modules, 'numpy imported'; "
            "assert callable(e.evaluate_instances) and 'numpy' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_write_int_file_bytes_equal_one_formatted_line_per_value(tmp_path):
    """Integer files (labels, GT ids) are one decimal integer and '\\n' per value, in order:
    byte for byte the per-value formatting, for negative, large, unsigned and empty input."""
    rng = np.random.default_rng(0)
    cases = [rng.integers(-5, 40, 264_832), rng.integers(0, 2**40, 1000), np.array([7], dtype=np.uint16),
             rng.integers(0, 2**31, (30, 4)).astype(np.int32), np.zeros(0, dtype=np.int64)]
    for i, values in enumerate(cases):
        path = write_int_file(tmp_path / f"{i}.txt", values)
        assert path.read_bytes() == "".join(f"{int(v)}\n" for v in values.reshape(-1).tolist()).encode()

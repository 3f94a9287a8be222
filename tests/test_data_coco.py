"""COCO export of labelled frames and the COCO instances reader: masks, categories, boxes and
areas checked against pycocotools' own decoding and the official COCOeval (GT as predictions
gives AP 1)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from odinseg.data.classes import scannet20
from odinseg.data.coco import CocoInstances, export_coco, frame_instances
from odinseg.data.scene import Scene
from odinseg.errors import InputError
from odinseg.evaluation import evaluate_coco, masks_to_coco_results

pytest.importorskip("pycocotools", reason="needs pycocotools (the coco extra)")

H, W = 12, 16
CHAIR, TABLE, WALL = 5, 7, 1


def labelled_scene() -> Scene:
    semantic = torch.zeros(2, H, W, dtype=torch.int64)
    instance = torch.zeros(2, H, W, dtype=torch.int64)
    semantic[0, 1:5, 2:6], instance[0, 1:5, 2:6] = CHAIR, 3     # chair
    semantic[0, 6:11, 1:15], instance[0, 6:11, 1:15] = TABLE, 4  # table, a few chair pixels inside
    semantic[0, 6, 1:4] = CHAIR
    semantic[0, 0, :], instance[0, 0, :] = WALL, 1              # wall: not an instance class
    instance[1, 2:4, 2:4] = 9                                   # void only: skipped
    semantic[1, 5:9, 8:12], instance[1, 5:9, 8:12] = CHAIR, 3    # the chair seen again
    gen = torch.Generator().manual_seed(0)
    return Scene(rgb=torch.randint(0, 256, (2, 3, H, W), dtype=torch.uint8, generator=gen),
                 depth=torch.ones(2, H, W), intrinsics=torch.tensor([[10.0, 0, 8], [0, 10, 6], [0, 0, 1]]).expand(2, 3, 3).clone(),
                 cam_to_world=torch.eye(4).repeat(2, 1, 1), semantic=semantic, instance=instance,
                 scene_id="scene0000_00", frame_ids=[0, 20])


def test_frame_instances_majority_and_skips():
    scene = labelled_scene()
    out = frame_instances(scene.semantic[0].numpy(), scene.instance[0].numpy(), scannet20())
    assert [c for _, c in out] == [CHAIR, TABLE]
    assert np.array_equal(out[1][0], scene.instance[0].numpy() == 4)
    assert frame_instances(scene.semantic[1].numpy(), scene.instance[1].numpy(), scannet20())[0][1] == CHAIR
    assert len(frame_instances(scene.semantic[1].numpy(), scene.instance[1].numpy(), scannet20())) == 1


def test_export_matches_pycocotools_and_reads_back(tmp_path):
    from pycocotools.coco import COCO

    scene = labelled_scene()
    path = export_coco([scene], scannet20(), tmp_path)
    coco = COCO(str(path))
    assert sorted(coco.getImgIds()) == [1, 2] and len(coco.getAnnIds()) == 3
    assert {c["id"] for c in coco.loadCats(coco.getCatIds())} == set(scannet20().instance_ids)
    assert coco.loadImgs(1)[0]["file_name"] == "scene0000_00_000000.png"
    for ann in coco.loadAnns(coco.getAnnIds()):
        view = ann["image_id"] - 1
        inst = {(0, CHAIR): 3, (0, TABLE): 4, (1, CHAIR): 3}[(view, ann["category_id"])]
        expected = scene.instance[view].numpy() == inst
        assert np.array_equal(coco.annToMask(ann).astype(bool), expected)
        rows, cols = np.nonzero(expected)
        assert ann["bbox"] == [cols.min(), rows.min(), cols.max() - cols.min() + 1, rows.max() - rows.min() + 1]
        assert ann["area"] == expected.sum()

    dataset = CocoInstances(path)
    rgb, masks, categories, image_id = dataset[0]
    assert len(dataset) == 2 and image_id == 1
    assert torch.equal(rgb, scene.rgb[0])  # png: lossless
    assert categories.tolist() == [CHAIR, TABLE]
    assert torch.equal(masks[1], scene.instance[0] == 4)

    # the official protocol on GT-as-predictions
    results = []
    for i in range(len(dataset)):
        _, masks, categories, image_id = dataset[i]
        results += masks_to_coco_results(image_id, masks.numpy(), categories.numpy(), np.ones(len(categories)))
    (tmp_path / "results.json").write_text(json.dumps(results))
    result = evaluate_coco(str(path), str(tmp_path / "results.json"))
    assert result["AP"] == pytest.approx(1.0) and result["AP50"] == pytest.approx(1.0)
    # a confident false table (a diagonal line) ranked above the true one lowers AP
    results[1]["score"] = 0.5
    results += masks_to_coco_results(1, np.eye(H, W, dtype=bool)[None], np.array([TABLE]), np.array([0.9]))
    (tmp_path / "results.json").write_text(json.dumps(results))
    assert evaluate_coco(str(path), str(tmp_path / "results.json"))["AP"] < 1.0


def test_bad_inputs(tmp_path):
    scene = labelled_scene()
    unlabelled = Scene(rgb=scene.rgb, depth=scene.depth, intrinsics=scene.intrinsics, cam_to_world=scene.cam_to_world)
    with pytest.raises(InputError, match="semantic and instance"):
        export_coco([unlabelled], scannet20(), tmp_path)
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(InputError, match="not a COCO instances file"):
        CocoInstances(tmp_path / "bad.json")
    path = export_coco([scene], scannet20(), tmp_path / "set")
    (tmp_path / "set" / "images" / "scene0000_00_000020.png").unlink()
    with pytest.raises(InputError, match="cannot read"):
        CocoInstances(path)[1]


def test_cli_exports_scannet_layout(tmp_path, capsys):
    from odinseg.cli import main
    from odinseg.data.scannet import write_label_tsv, write_scannet_scene

    scene = labelled_scene()
    root = tmp_path / "scans"
    write_scannet_scene(scene, root / "scene0000_00")
    write_label_tsv(root / "scannetv2-labels.combined.tsv", scannet20())
    (root / "splits").mkdir()
    (root / "splits" / "val.txt").write_text("scene0000_00\n")
    assert main(["coco-export", str(root), str(tmp_path / "coco"), "--split", "val", "--frame-stride", "1"]) == 0
    dataset = CocoInstances(tmp_path / "coco" / "instances.json")
    assert len(dataset) == 2
    _, masks, categories, _ = dataset[0]
    assert categories.tolist() == [CHAIR, TABLE] and torch.equal(masks[1], scene.instance[0] == 4)
    assert main(["coco-export", str(root), str(tmp_path / "x"), "--split", "test"]) == 2
    assert "splits/test.txt" in capsys.readouterr().err

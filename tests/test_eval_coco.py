"""COCO mask AP through pycocotools on a hand-made set whose AP is known."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

pytest.importorskip("pycocotools")
from pycocotools import mask as mask_utils  # noqa: E402

from odinseg.cli import main  # noqa: E402
from odinseg.errors import InputError  # noqa: E402
from odinseg.evaluation.coco import evaluate_coco, masks_to_coco_results, write_coco_results  # noqa: E402
from odinseg.evaluation.report import json_ready  # noqa: E402

CAT, DOG = 3, 17  # original, non-contiguous category ids


def box(h: int, w: int, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
    mask = np.zeros((h, w), dtype=bool)
    mask[r0:r1, c0:c1] = True
    return mask


def ground_truth() -> tuple[dict, dict]:
    masks = {"a": box(20, 20, 0, 5, 0, 5), "b": box(20, 20, 10, 16, 10, 16), "c": box(30, 30, 5, 15, 5, 15)}
    annotations = []
    for k, (name, image_id, category) in enumerate([("a", 1, CAT), ("b", 1, CAT), ("c", 2, DOG)], start=1):
        rle = mask_utils.encode(np.asfortranarray(masks[name].astype(np.uint8)))
        annotations.append({"id": k, "image_id": image_id, "category_id": category, "iscrowd": 0,
                            "area": float(mask_utils.area(rle)), "bbox": list(mask_utils.toBbox(rle)),
                            "segmentation": {"size": rle["size"], "counts": rle["counts"].decode()}})
    gt = {"images": [{"id": 1, "height": 20, "width": 20}, {"id": 2, "height": 30, "width": 30}],
          "categories": [{"id": CAT, "name": "cat"}, {"id": DOG, "name": "dog"}],
          "annotations": annotations}
    return gt, masks


def predictions(masks: dict) -> list[dict]:
    image1 = np.stack([masks["a"], box(20, 20, 0, 5, 12, 17), masks["b"]])  # TP .9, FP .8, TP .7
    dog = box(30, 30, 5, 14, 5, 13)  # 72 of the GT's 100 pixels: IoU 0.72
    return (masks_to_coco_results(1, image1, [CAT, CAT, CAT], [0.9, 0.8, 0.7])
            + masks_to_coco_results(2, dog[None], [DOG], [0.9]))


# cat: precision [1, .5, 2/3] at recall [.5, .5, 1], interpolated [1, 2/3, 2/3]: 51 of the 101
# recall points (0 .. 0.5) at 1, 50 at 2/3, at every IoU threshold. dog: one TP while the
# threshold is <= 0.72, i.e. at 0.50 .. 0.70: 5 of 10 thresholds.
CAT_AP = (51 + 50 * 2 / 3) / 101
DOG_AP = 0.5


def test_known_ap():
    gt, masks = ground_truth()
    result = evaluate_coco(gt, predictions(masks))
    assert result["classes"]["cat"]["ap"] == pytest.approx(CAT_AP, abs=1e-12)
    assert result["classes"]["dog"]["ap"] == pytest.approx(DOG_AP, abs=1e-12)
    assert result["AP"] == pytest.approx((CAT_AP + DOG_AP) / 2, abs=1e-12)
    assert result["AP50"] == pytest.approx((CAT_AP + 1) / 2, abs=1e-12)
    assert result["AP75"] == pytest.approx(CAT_AP / 2, abs=1e-12)
    assert result["APs"] == pytest.approx(result["AP"], abs=1e-12)  # every GT is small
    assert math.isnan(result["APm"]) and math.isnan(result["APl"])  # COCO's -1: no GT there


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # pycocotools' decode on numpy 2
def test_results_format_and_bbox_is_ignored():
    gt, masks = ground_truth()
    results = predictions(masks)
    assert all(set(r) == {"image_id", "category_id", "score", "segmentation"} for r in results)
    assert isinstance(results[0]["segmentation"]["counts"], str)
    decoded = mask_utils.decode({"size": results[0]["segmentation"]["size"],
                                 "counts": results[0]["segmentation"]["counts"].encode()})
    np.testing.assert_array_equal(decoded.astype(bool), masks["a"])
    # a (wrong) bbox would make pycocotools use box areas; it is dropped before evaluation
    with_boxes = [dict(r, bbox=[0.0, 0.0, 40.0, 40.0]) for r in results]  # "medium" boxes
    assert json_ready(evaluate_coco(gt, with_boxes)) == json_ready(evaluate_coco(gt, results))


def test_no_predictions_and_errors(tmp_path):
    gt, masks = ground_truth()
    result = evaluate_coco(gt, [])
    assert result["AP"] == 0.0 and result["classes"]["cat"]["ap"] == 0.0
    good = predictions(masks)
    with pytest.raises(InputError, match="category_id 1 is not a ground-truth category"):
        evaluate_coco(gt, [dict(good[0], category_id=1)])
    with pytest.raises(InputError, match="image_id 9"):
        evaluate_coco(gt, [dict(good[0], image_id=9)])
    with pytest.raises(InputError, match="differs from the image size"):
        evaluate_coco(gt, [dict(good[0], image_id=2)])
    with pytest.raises(InputError, match=r"outside \[0, 1\]"):
        evaluate_coco(gt, [dict(good[0], score=2.0)])
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="bad.json: cannot read"):
        evaluate_coco(gt, tmp_path / "bad.json")


def test_cli(tmp_path, capsys):
    gt, masks = ground_truth()
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    write_coco_results(tmp_path / "results.json", predictions(masks))
    code = main(["eval", "--task", "coco", "--gt", str(tmp_path / "gt.json"),
                 "--pred", str(tmp_path / "results.json"), "--json", str(tmp_path / "out.json")])
    assert code == 0
    assert "cat" in capsys.readouterr().out
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["AP"] == pytest.approx((CAT_AP + DOG_AP) / 2) and out["APm"] is None

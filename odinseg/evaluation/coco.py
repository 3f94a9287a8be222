"""2D instance segmentation AP with pycocotools (``COCOeval``, iouType ``segm``).

Results are compressed RLE masks with the dataset's original category ids and no ``bbox``
field: with a bbox present, pycocotools takes the box area as the instance area, which
changes the small/medium/large split (detectron2 drops it for the same reason).
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np

from odinseg.errors import InputError
from odinseg.evaluation.instance import _as_numpy

STAT_NAMES: tuple[str, ...] = ("AP", "AP50", "AP75", "APs", "APm", "APl",
                               "AR1", "AR10", "AR100", "ARs", "ARm", "ARl")


def _require_pycocotools():
    try:
        from pycocotools import mask as mask_utils
        from pycocotools.coco import COCO
        from pycocotools.cocoeval import COCOeval
    except ImportError:
        raise InputError("COCO evaluation needs pycocotools: pip install 'odinseg[coco]'") from None
    return mask_utils, COCO, COCOeval


def masks_to_coco_results(image_id: int, masks, category_ids, scores) -> list[dict]:
    """``masks [K, H, W]`` bool, ``category_ids [K]`` original COCO category ids,
    ``scores [K]`` in [0, 1] -> COCO results entries (compressed RLE, no bbox)."""
    mask_utils, _, _ = _require_pycocotools()
    masks = _as_numpy(masks)
    category_ids = _as_numpy(category_ids).reshape(-1)
    scores = _as_numpy(scores).astype(np.float64).reshape(-1)
    if masks.ndim != 3 or not (len(masks) == len(category_ids) == len(scores)):
        raise InputError(f"image {image_id}: expected masks [K, H, W], category_ids [K], scores [K], got "
                         f"{masks.shape}, {category_ids.shape}, {scores.shape}")
    if not np.all((scores >= 0) & (scores <= 1)):
        raise InputError(f"image {image_id}: scores must be in [0, 1]")
    if len(masks) == 0:
        return []
    # pycocotools encodes Fortran-ordered [H, W, K] uint8
    rles = mask_utils.encode(np.asfortranarray((masks != 0).transpose(1, 2, 0).astype(np.uint8)))
    return [
        {"image_id": int(image_id), "category_id": int(c), "score": float(s),
         "segmentation": {"size": [int(v) for v in rle["size"]], "counts": rle["counts"].decode("ascii")}}
        for rle, c, s in zip(rles, category_ids.tolist(), scores.tolist())
    ]


def write_coco_results(path: str | Path, results: list[dict]) -> Path:
    """Writes a COCO results JSON (a list of entries)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results))
    return path


def _load_json(source, what: str):
    if isinstance(source, (str, Path)):
        try:
            return json.loads(Path(source).read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise InputError(f"{source}: cannot read {what} JSON ({error})") from None
    return source


def _check_results(results, gt: dict, where: str) -> list[dict]:
    if not isinstance(results, list):
        raise InputError(f"{where}: expected a JSON list of result entries")
    images = {img["id"]: (img["height"], img["width"]) for img in gt["images"]}
    categories = {cat["id"] for cat in gt["categories"]}
    checked = []
    for k, entry in enumerate(results):
        at = f"{where} entry {k}"
        if not isinstance(entry, dict) or not {"image_id", "category_id", "segmentation", "score"} <= set(entry):
            raise InputError(f"{at}: expected image_id, category_id, segmentation and score")
        if entry["image_id"] not in images:
            raise InputError(f"{at}: image_id {entry['image_id']} is not in the ground truth")
        if entry["category_id"] not in categories:
            raise InputError(f"{at}: category_id {entry['category_id']} is not a ground-truth category "
                             f"(use the original ids, e.g. {sorted(categories)[:5]})")
        score = entry["score"]
        if not isinstance(score, (int, float)) or not 0.0 <= score <= 1.0:
            raise InputError(f"{at}: score {score!r} is outside [0, 1]")
        segmentation = entry["segmentation"]
        if not isinstance(segmentation, dict) or not {"size", "counts"} <= set(segmentation):
            raise InputError(f"{at}: segmentation must be a compressed RLE {{'size', 'counts'}}")
        if tuple(segmentation["size"]) != tuple(images[entry["image_id"]]):
            raise InputError(f"{at}: mask size {segmentation['size']} differs from the image size "
                             f"{list(images[entry['image_id']])}")
        checked.append({key: value for key, value in entry.items() if key != "bbox"})
    return checked


def evaluate_coco(gt_json, results_json) -> dict:
    """Mask AP of ``results_json`` (path or list) against ``gt_json`` (path or COCO dict).

    Returns the 12 COCO stats (``AP``, ``AP50``, ..., ``ARl``; fractions, NaN where COCO
    reports -1) and ``classes: {name: {"ap"}}`` (AP@[.5:.95] per category, area all,
    100 detections). No predictions at all give AP 0 for every category with GT.
    """
    _, COCO, COCOeval = _require_pycocotools()
    gt = _load_json(gt_json, "COCO ground-truth")
    if not isinstance(gt, dict) or not {"images", "annotations", "categories"} <= set(gt):
        raise InputError(f"{gt_json if isinstance(gt_json, (str, Path)) else 'ground truth'}: expected a "
                         "COCO instances dict with images, annotations and categories")
    where = str(results_json) if isinstance(results_json, (str, Path)) else "results"
    results = _check_results(_load_json(results_json, "COCO results"), gt, where)
    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt = COCO()
        coco_gt.dataset = gt
        coco_gt.createIndex()
        if results:
            coco_dt = coco_gt.loadRes(results)
        else:  # loadRes cannot take an empty list
            coco_dt = COCO()
            coco_dt.dataset = {"images": list(gt["images"]), "categories": list(gt["categories"]),
                               "annotations": []}
            coco_dt.createIndex()
        evaluator = COCOeval(coco_gt, coco_dt, iouType="segm")
        evaluator.evaluate()
        evaluator.accumulate()
        evaluator.summarize()
    out: dict = {name: (float(v) if v >= 0 else float("nan"))
                 for name, v in zip(STAT_NAMES, evaluator.stats)}
    precision = evaluator.eval["precision"]  # [T, R, K, A, M]
    out["classes"] = {}
    for k, category_id in enumerate(evaluator.params.catIds):
        values = precision[:, :, k, 0, -1]
        values = values[values > -1]
        name = coco_gt.cats[category_id].get("name", str(category_id))
        out["classes"][name] = {"ap": float(values.mean()) if values.size else float("nan")}
    return out

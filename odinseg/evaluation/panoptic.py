"""3D panoptic quality (PQ, SQ, RQ; Kirillov et al., CVPR 2019) on target points.

Inputs per scene, one value per point (the ScanNet GT encoding, ``label * 1000 + instance``):

- GT: points of a *thing* class form one segment per value; points of a *stuff* class form
  one segment per class (their instance ids are ignored); any other value (0, classes
  outside both lists) is void.
- prediction: the same encoding (:meth:`odinseg.inference.results.SceneInstances.panoptic`):
  a thing segment per value, a stuff segment per class; 0 or other classes = unassigned.

Per class: a predicted and a GT segment of that class match when IoU > 0.5 (unique at that
threshold), where the IoU leaves out the predicted segment's points on GT void. Matches are
TP; unmatched GT segments FN; unmatched predicted segments FP, unless more than half of their
points lie on GT void (then ignored). Over all scenes, per class: PQ = sum IoU(TP) / (TP +
FP/2 + FN/2), SQ = sum IoU(TP) / TP (0 without TP), RQ = TP / (TP + FP/2 + FN/2); a class
with TP + FP + FN = 0 is left out (NaN); PQ/SQ/RQ of all, things and stuff are the means over
the classes left in (the COCO panoptic convention).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from odinseg.data.classes import LABEL_DIVISOR as DIVISOR
from odinseg.errors import InputError

STUFF = (1, 2, 22)  # wall, floor, ceiling


def _segments(values: np.ndarray, things: np.ndarray, stuff: np.ndarray) -> np.ndarray:
    """values [M] -> segment key per point: the value for things, label * DIVISOR for stuff,
    0 for void."""
    labels = values // DIVISOR
    return np.where(np.isin(labels, things), values, np.where(np.isin(labels, stuff), labels * DIVISOR, 0))


class PanopticEvaluator:
    """Accumulates scenes (module docstring). ``things`` / ``stuff``: class ids."""

    def __init__(self, things: Sequence[int], stuff: Sequence[int] = STUFF) -> None:
        self.things = np.asarray(sorted(set(int(t) for t in things)), dtype=np.int64)
        self.stuff = np.asarray(sorted(set(int(s) for s in stuff)), dtype=np.int64)
        if np.intersect1d(self.things, self.stuff).size:
            raise InputError("panoptic classes: a class is both a thing and stuff")
        self.classes = np.concatenate([self.things, self.stuff])
        self.tp = dict.fromkeys(self.classes.tolist(), 0)
        self.fp = dict.fromkeys(self.classes.tolist(), 0)
        self.fn = dict.fromkeys(self.classes.tolist(), 0)
        self.iou = dict.fromkeys(self.classes.tolist(), 0.0)
        self.scene_ids: list[str] = []

    def add(self, scene_id: str, gt, pred) -> None:
        """One scene: gt [M], pred [M] integer values (module docstring)."""
        gt = np.asarray(gt).reshape(-1)
        pred = np.asarray(pred).reshape(-1)
        if gt.shape != pred.shape:
            raise InputError(f"scene {scene_id!r}: {pred.size} predicted values for {gt.size} GT points")
        if not (np.issubdtype(gt.dtype, np.integer) and np.issubdtype(pred.dtype, np.integer)):
            raise InputError(f"scene {scene_id!r}: expected integer panoptic values")
        if scene_id in self.scene_ids:
            raise InputError(f"scene {scene_id!r} was added twice")
        self.scene_ids.append(scene_id)
        g = _segments(gt.astype(np.int64), self.things, self.stuff)
        p = _segments(pred.astype(np.int64), self.things, self.stuff)
        gt_keys, gt_area = np.unique(g[g > 0], return_counts=True)
        pred_keys, pred_area = np.unique(p[p > 0], return_counts=True)
        pairs, inter = np.unique(np.stack([g, p], 1), axis=0, return_counts=True)  # [P,2], [P]
        on_void = {int(b): int(n) for (a, b), n in zip(pairs, inter) if a == 0 and b > 0}
        gt_area_of = dict(zip(gt_keys.tolist(), gt_area.tolist()))
        pred_area_of = dict(zip(pred_keys.tolist(), pred_area.tolist()))
        matched_gt, matched_pred = set(), set()
        for (a, b), n in zip(pairs.tolist(), inter.tolist()):
            if a == 0 or b == 0 or a // DIVISOR != b // DIVISOR:
                continue
            union = gt_area_of[a] + pred_area_of[b] - n - on_void.get(b, 0)
            iou = n / union
            if iou > 0.5:
                label = a // DIVISOR
                self.tp[label] += 1
                self.iou[label] += iou
                matched_gt.add(a)
                matched_pred.add(b)
        for a in gt_keys.tolist():
            if a not in matched_gt:
                self.fn[a // DIVISOR] += 1
        for b, area in pred_area_of.items():
            if b not in matched_pred and on_void.get(b, 0) / area <= 0.5:
                self.fp[b // DIVISOR] += 1

    def per_class(self) -> dict[int, dict[str, float]]:
        """{class id: {"pq", "sq", "rq", "tp", "fp", "fn"}}; NaN figures without TP, FP or FN."""
        out = {}
        for c in self.classes.tolist():
            tp, fp, fn, iou = self.tp[c], self.fp[c], self.fn[c], self.iou[c]
            denominator = tp + 0.5 * fp + 0.5 * fn
            if denominator == 0:
                pq = sq = rq = float("nan")
            else:
                pq, rq = iou / denominator, tp / denominator
                sq = iou / tp if tp else 0.0
            out[c] = {"pq": pq, "sq": sq, "rq": rq, "tp": tp, "fp": fp, "fn": fn}
        return out

    def result(self, names: dict[int, str] | None = None) -> dict:
        """``{"pq", "sq", "rq", "things": {...}, "stuff": {...}, "classes": {name: {...}}}``
        (NaN means: no class with a segment)."""
        table = self.per_class()

        def mean(ids: np.ndarray) -> dict[str, float]:
            rows = [table[c] for c in ids.tolist() if not np.isnan(table[c]["pq"])]
            return {k: float(np.mean([r[k] for r in rows])) if rows else float("nan")
                    for k in ("pq", "sq", "rq")}

        names = names or {}
        everything = mean(self.classes)
        return {**everything, "things": mean(self.things), "stuff": mean(self.stuff),
                "classes": {names.get(c, str(c)): row for c, row in table.items()}}

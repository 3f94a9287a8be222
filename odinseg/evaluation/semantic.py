"""Per-vertex semantic IoU as ScanNet's ``evaluate_semantic_label.py`` computes it.

A confusion matrix over the vertices whose GT is one of the benchmark's semantic classes
(other GT is void and skipped); a prediction outside the classes counts against the GT
class (an extra "unknown" column). IoU = tp / (tp + fp + fn), NaN when that is 0; the mean
IoU (ours: the script prints per-class IoU only) is the nanmean.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from odinseg.errors import InputError
from odinseg.evaluation.benchmarks import Benchmark
from odinseg.evaluation.instance import _as_numpy, _lookup, check_scene_sets


def _semantic_lookup(benchmark: Benchmark) -> np.ndarray:
    """Dense table label id -> semantic class index (-1 when not a semantic class)."""
    ids = benchmark.classes.ids
    table = np.full(max(benchmark.label_ids) + 1, -1, dtype=np.int64)
    table[list(ids)] = np.arange(len(ids))
    return table


class SemanticEvaluator:
    """Accumulates the ``[C, C+1]`` confusion matrix (rows GT, last column: unknown)."""

    def __init__(self, benchmark: Benchmark) -> None:
        self.benchmark = benchmark
        self._table = _semantic_lookup(benchmark)
        self._label_ids = np.fromiter(benchmark.label_ids, dtype=np.int64)
        num_classes = len(benchmark.classes)
        self.confusion = np.zeros((num_classes, num_classes + 1), dtype=np.int64)
        self.scene_ids: list[str] = []

    def add(self, scene_id: str, gt, pred) -> None:
        """``gt [M]`` label ids (void = anything not a class), ``pred [M]`` label ids of the
        benchmark's label space, 0 for "no prediction" (counts as wrong)."""
        if scene_id in self.scene_ids:
            raise InputError(f"scene {scene_id!r} was added twice")
        gt, pred = _as_numpy(gt), _as_numpy(pred)
        for name, values in (("ground truth", gt), ("prediction", pred)):
            if values.ndim != 1 or not np.issubdtype(values.dtype, np.integer):
                raise InputError(f"scene {scene_id!r}: {name} must be a 1-D integer array, "
                                 f"got {values.dtype} {values.shape}")
        if pred.shape != gt.shape:
            raise InputError(f"scene {scene_id!r}: {pred.shape[0]} predicted labels for "
                             f"{gt.shape[0]} ground-truth vertices")
        unknown = (pred != 0) & ~np.isin(pred, self._label_ids)
        if unknown.any():
            v = int(np.flatnonzero(unknown)[0])
            raise InputError(f"scene {scene_id!r}: vertex {v} has predicted label {pred[v]}, which is "
                             f"not in the {self.benchmark.name} label space (0 = no prediction)")
        num_classes = len(self.benchmark.classes)
        gt_index = _lookup(self._table, gt.astype(np.int64))
        pred_index = _lookup(self._table, pred.astype(np.int64))
        valid = gt_index >= 0
        pred_index = np.where(pred_index >= 0, pred_index, num_classes)  # unknown column
        flat = gt_index[valid] * (num_classes + 1) + pred_index[valid]
        self.confusion += np.bincount(flat, minlength=num_classes * (num_classes + 1)).reshape(
            num_classes, num_classes + 1)
        self.scene_ids.append(scene_id)

    def class_counts(self) -> tuple[np.ndarray, np.ndarray]:
        """``(tp [C], tp + fp + fn [C])``."""
        tp = np.diagonal(self.confusion).copy()
        fn = self.confusion.sum(axis=1) - tp  # includes predictions outside the classes
        fp = self.confusion[:, :-1].sum(axis=0) - tp  # rows are valid GT only
        return tp, tp + fp + fn

    def result(self) -> dict:
        """``{"miou", "classes": {name: {"iou"}}}`` plus ``"<split>_miou"``."""
        tp, denominator = self.class_counts()
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = np.where(denominator > 0, tp / np.maximum(denominator, 1), np.nan)
        index = {class_id: c for c, class_id in enumerate(self.benchmark.classes.ids)}

        def mean(rows) -> float:
            values = iou[rows]
            return float(np.nanmean(values)) if (~np.isnan(values)).any() else float("nan")

        out: dict = {"miou": mean(np.arange(len(iou)))}
        out["classes"] = {name: {"iou": float(iou[c])}
                          for c, name in enumerate(self.benchmark.classes.names)}
        for split, ids in self.benchmark.splits.items():
            out[f"{split}_miou"] = mean(np.array([index[i] for i in ids], dtype=np.int64))
        return out


def evaluate_semantic(preds: Mapping, gts: Mapping, benchmark: Benchmark) -> dict:
    """Semantic IoU. ``preds[scene]``, ``gts[scene]``: label id per vertex ``[M]``."""
    evaluator = SemanticEvaluator(benchmark)
    for scene_id in check_scene_sets(preds, gts):
        evaluator.add(scene_id, gts[scene_id], preds[scene_id])
    return evaluator.result()

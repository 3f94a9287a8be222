"""3D instance AP exactly as ScanNet's ``evaluate_semantic_instance.py`` computes it.

The protocol (docs/design.md#evaluation-protocol): ground truth value ``v`` per vertex (instance id ``v``,
class ``v // 1000``); predictions and GT under 100 vertices are dropped; for every class and
IoU threshold the GT instances, in ascending id order, greedily take the first unused
prediction (file order) with IoU strictly above the threshold, further matches of a taken GT
are false positives; an unmatched prediction is a false positive unless its share of void /
small-GT vertices exceeds the threshold; AP integrates the precision-recall curve with the
script's trapezoid rule.

The work splits in two: per scene, the threshold-independent statistics (vertex counts and
the intersections of every prediction with every GT instance of its class; the only part
that touches vertices, vectorised as one bincount), then the matching and AP on those
small tables. Scenes are added one at a time, so any number of them streams through.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from odinseg.data.classes import LABEL_DIVISOR  # GT value = class id * 1000 + instance
from odinseg.errors import InputError
from odinseg.evaluation.benchmarks import Benchmark

# IoU thresholds of the script: 0.50, 0.55, ..., 0.90 (the "AP"), then 0.25. The float values
# (e.g. 0.6000000000000001) matter for the strict comparisons, so they are built the same way.
OVERLAPS: np.ndarray = np.append(np.arange(0.5, 0.95, 0.05), 0.25)
MIN_REGION_SIZE = 100
BACKENDS = ("fast", "reference")

_AP_THRESHOLDS = np.flatnonzero(~np.isclose(OVERLAPS, 0.25))
_AP50 = int(np.flatnonzero(np.isclose(OVERLAPS, 0.5))[0])
_AP25 = int(np.flatnonzero(np.isclose(OVERLAPS, 0.25))[0])


@dataclass
class SceneStatistics:
    """Threshold-independent counts of one scene (classes are instance-class indices).

    GT instances of evaluated classes in ascending id order: ``gt_ids [G]``,
    ``gt_classes [G]``, ``gt_sizes [G]``. Kept predictions (evaluated class, >= 100
    vertices) in input order: ``pred_classes [P]``, ``pred_scores [P]``, ``pred_sizes [P]``,
    ``pred_void [P]`` (vertices on void GT). Pairs of a prediction and a GT instance of its
    class that intersect, sorted by (GT, prediction): ``pair_gt [E]``, ``pair_pred [E]``,
    ``pair_intersection [E]``.
    """

    gt_ids: np.ndarray
    gt_classes: np.ndarray
    gt_sizes: np.ndarray
    pred_classes: np.ndarray
    pred_scores: np.ndarray
    pred_sizes: np.ndarray
    pred_void: np.ndarray
    pair_gt: np.ndarray
    pair_pred: np.ndarray
    pair_intersection: np.ndarray


def _as_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor, without importing torch
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _class_lookup(benchmark: Benchmark) -> np.ndarray:
    """Dense table label id -> instance-class index (-1 when not evaluated as an instance)."""
    instance_ids = benchmark.classes.instance_ids
    table = np.full(max(benchmark.label_ids) + 1, -1, dtype=np.int64)
    table[list(instance_ids)] = np.arange(len(instance_ids))
    return table


def _lookup(table: np.ndarray, ids: np.ndarray) -> np.ndarray:
    inside = (ids >= 0) & (ids < len(table))
    return np.where(inside, table[np.clip(ids, 0, len(table) - 1)], -1)


def _gt_instances(gt: np.ndarray, table: np.ndarray):
    """GT instances of evaluated classes and the instance index of every vertex (G = void)."""
    values, sizes = np.unique(gt, return_counts=True)
    inverse = np.searchsorted(values, gt)  # [M] (faster than unique's return_inverse)
    classes = _lookup(table, values // LABEL_DIVISOR)
    is_instance = classes >= 0  # value 0 (and any class-0 value) is void: class ids are > 0
    index_of_value = np.where(is_instance, np.cumsum(is_instance) - 1, int(is_instance.sum()))
    return values[is_instance], classes[is_instance], sizes[is_instance], index_of_value[inverse]


def _intersections_fast(masks: np.ndarray, vertex_instance: np.ndarray, num_gt: int) -> np.ndarray:
    """``[P, G+1]`` vertex counts of every mask on every GT instance (last column: void).

    Per prediction one ``bincount`` of the instance indices of its vertices: work in the
    mask sizes, exact integers (no float matrix product, no BLAS threads).
    """
    out = np.empty((masks.shape[0], num_gt + 1), dtype=np.int64)
    for p, mask in enumerate(masks):
        out[p] = np.bincount(vertex_instance[mask], minlength=num_gt + 1)
    return out


def _intersections_reference(masks: np.ndarray, vertex_instance: np.ndarray, num_gt: int) -> np.ndarray:
    """Loop over predictions and GT instances, as the script counts them."""
    out = np.zeros((masks.shape[0], num_gt + 1), dtype=np.int64)
    for p, mask in enumerate(masks):
        for g in range(num_gt + 1):
            out[p, g] = np.count_nonzero(mask & (vertex_instance == g))
    return out


def scene_statistics(gt, masks, label_ids, scores, benchmark: Benchmark, *, backend: str = "fast",
                     scene_id: str = "") -> SceneStatistics:
    """Counts of one scene. ``gt [M]`` int, ``masks [K, M]`` (nonzero = inside),
    ``label_ids [K]`` benchmark label ids, ``scores [K]`` in [0, 1]."""
    if backend not in BACKENDS:
        raise InputError(f"backend {backend!r}: expected one of {list(BACKENDS)}")
    where = f"scene {scene_id!r}" if scene_id else "scene"
    gt = _as_numpy(gt)
    if gt.ndim != 1 or not np.issubdtype(gt.dtype, np.integer):
        raise InputError(f"{where}: ground truth must be a 1-D integer array [M], got {gt.dtype} {gt.shape}")
    if gt.size and gt.min() < 0:
        raise InputError(f"{where}: ground truth values must be >= 0 (class*1000+instance), got {gt.min()}")
    masks = _as_numpy(masks)
    if masks.size == 0:
        masks = masks.reshape(0, gt.shape[0])
    label_ids = _as_numpy(label_ids).reshape(-1)
    scores = _as_numpy(scores).astype(np.float64).reshape(-1)
    if masks.ndim != 2 or masks.shape[1] != gt.shape[0]:
        raise InputError(f"{where}: masks must be [K, {gt.shape[0]}] (one value per GT vertex), got {masks.shape}")
    if not (len(label_ids) == len(scores) == masks.shape[0]):
        raise InputError(f"{where}: {masks.shape[0]} masks but {len(label_ids)} label ids and {len(scores)} scores")
    if len(label_ids) and not np.issubdtype(label_ids.dtype, np.integer):
        if not np.all(np.isfinite(label_ids)) or np.any(label_ids != np.round(label_ids)):
            raise InputError(f"{where}: label ids must be integers")
    label_ids = label_ids.astype(np.int64)
    unknown = ~np.isin(label_ids, np.fromiter(benchmark.label_ids, dtype=np.int64))
    if unknown.any():
        k = int(np.flatnonzero(unknown)[0])
        raise InputError(f"{where}: prediction {k} has label id {label_ids[k]}, which is not in the "
                         f"{benchmark.name} label space")
    bad = ~((scores >= 0) & (scores <= 1))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InputError(f"{where}: prediction {k} has score {scores[k]}, expected a value in [0, 1]")

    table = _class_lookup(benchmark)
    gt_ids, gt_classes, gt_sizes, vertex_instance = _gt_instances(gt.astype(np.int64), table)
    num_gt = len(gt_ids)
    classes = table[label_ids]  # label ids are in the label space, so inside the table
    evaluated = np.flatnonzero(classes >= 0)  # wall/floor-like predictions are skipped
    if len(evaluated) < len(masks):
        masks = masks[evaluated]
    if masks.dtype != np.bool_:
        masks = masks != 0
    counts = (_intersections_fast if backend == "fast" else _intersections_reference)(
        masks, vertex_instance, num_gt)  # [P, G+1]
    sizes = counts.sum(axis=1)
    keep = sizes >= MIN_REGION_SIZE
    counts, sizes = counts[keep], sizes[keep]
    pred_classes = classes[evaluated][keep]
    pair_pred, pair_gt = np.nonzero(counts[:, :num_gt] * (pred_classes[:, None] == gt_classes[None, :]))
    order = np.lexsort((pair_pred, pair_gt))
    pair_pred, pair_gt = pair_pred[order], pair_gt[order]
    return SceneStatistics(
        gt_ids=gt_ids, gt_classes=gt_classes, gt_sizes=gt_sizes,
        pred_classes=pred_classes, pred_scores=scores[evaluated][keep], pred_sizes=sizes,
        pred_void=counts[:, num_gt], pair_gt=pair_gt, pair_pred=pair_pred,
        pair_intersection=counts[pair_pred, pair_gt],
    )


def _greedy_vectorised(cand_gt: np.ndarray, cand_pred: np.ndarray, scores: np.ndarray):
    """Greedy matching when no prediction is a candidate of two GT instances (always so for
    thresholds >= 0.5: IoU > 0.5 needs more than half the prediction). Each GT with candidates
    is matched at the highest candidate score; the other candidates are false positives at
    their own scores (the multiset the script's running max/min produces)."""
    s = scores[cand_pred]
    order = np.lexsort((-s, cand_gt))  # by GT, then score descending
    g, s = cand_gt[order], s[order]
    first = np.ones(len(g), dtype=bool)
    first[1:] = g[1:] != g[:-1]
    return g[first], s[first], g[~first], s[~first]


def _greedy_sequential(cand_gt: np.ndarray, cand_pred: np.ndarray, scores: np.ndarray):
    """The script's loop: GT in ascending order take their first unused candidate; further
    candidates of a taken GT are false positives at min(running max, score) and stay unused
    (so a later GT may still take them)."""
    used = np.zeros(len(scores), dtype=bool)
    tp_gt, tp_score, fp_gt, fp_score = [], [], [], []
    starts = np.flatnonzero(np.r_[True, cand_gt[1:] != cand_gt[:-1]]) if len(cand_gt) else []
    for start, end in zip(starts, [*starts[1:], len(cand_gt)]):
        gt, best = int(cand_gt[start]), None
        for p in cand_pred[start:end]:
            if used[p]:
                continue
            if best is None:
                best, used[p] = float(scores[p]), True
            else:
                fp_gt.append(gt)
                fp_score.append(min(best, float(scores[p])))
                best = max(best, float(scores[p]))
        if best is not None:
            tp_gt.append(gt)
            tp_score.append(best)
    return (np.array(tp_gt, dtype=np.int64), np.array(tp_score, dtype=np.float64),
            np.array(fp_gt, dtype=np.int64), np.array(fp_score, dtype=np.float64))


def match_scene(stats: SceneStatistics, overlap: float):
    """Per-threshold outcome of one scene: ``(classes, scores, is_true)`` of the TP/FP entries
    and the number of unmatched valid GT per class index (as a list of class indices)."""
    valid_gt = stats.gt_sizes >= MIN_REGION_SIZE  # (GT ids are >= 1000: class ids are > 0)
    inter = stats.pair_intersection.astype(np.float64)
    union = stats.gt_sizes[stats.pair_gt] + stats.pred_sizes[stats.pair_pred] - stats.pair_intersection
    iou = inter / union
    above = iou > overlap
    cand = above & valid_gt[stats.pair_gt]
    cand_gt, cand_pred = stats.pair_gt[cand], stats.pair_pred[cand]
    conflict = len(np.unique(cand_pred)) < len(cand_pred)
    greedy = _greedy_sequential if conflict else _greedy_vectorised
    tp_gt, tp_score, fp_gt, fp_score = greedy(cand_gt, cand_pred, stats.pred_scores)
    matched = np.zeros(len(stats.gt_ids), dtype=bool)
    matched[tp_gt] = True
    unmatched_classes = stats.gt_classes[valid_gt & ~matched]

    # Predictions above the threshold with no GT of their class (small GT count too) are
    # false positives unless mostly on void or small-GT vertices.
    found = np.zeros(len(stats.pred_scores), dtype=bool)
    found[stats.pair_pred[above]] = True
    ignored = stats.pred_void.astype(np.int64).copy()
    small = ~valid_gt[stats.pair_gt]
    np.add.at(ignored, stats.pair_pred[small], stats.pair_intersection[small])
    lone_fp = ~found & (ignored.astype(np.float64) / stats.pred_sizes <= overlap)

    classes = np.concatenate([stats.gt_classes[tp_gt], stats.gt_classes[fp_gt],
                              stats.pred_classes[lone_fp]])
    scores = np.concatenate([tp_score, fp_score, stats.pred_scores[lone_fp]])
    is_true = np.concatenate([np.ones(len(tp_gt)), np.zeros(len(fp_gt) + int(lone_fp.sum()))])
    return classes, scores, is_true, unmatched_classes


def average_precision(is_true: np.ndarray, scores: np.ndarray, hard_false_negatives: int) -> float:
    """The script's AP: precision/recall at every distinct score (predictions with score >= s),
    the artificial point (R=0, P=1), then sum_i p_i * (r_{i-1} - r_{i+1}) / 2."""
    order = np.argsort(scores)
    sorted_scores, true_cumsum = scores[order], np.cumsum(is_true[order])
    _, first = np.unique(sorted_scores, return_index=True)
    total_true = true_cumsum[-1] if len(true_cumsum) else 0.0
    below = np.append(true_cumsum, 0.0)[first - 1]  # true entries below each distinct score
    tp = total_true - below
    fp = len(sorted_scores) - first - tp
    fn = below + hard_false_negatives
    precision = np.append(tp / (tp + fp), 1.0)
    recall = np.append(tp / (tp + fn), 0.0)
    padded = np.concatenate([recall[:1], recall, [0.0]])
    step_widths = np.convolve(padded, [-0.5, 0, 0.5], "valid")
    return float(np.dot(precision, step_widths))


class InstanceEvaluator:
    """Accumulates scenes; ``result()`` gives the script's numbers.

    ``backend`` picks the per-scene intersection counting: ``"fast"`` (one bincount) or
    ``"reference"`` (loops over predictions and GT instances).
    """

    def __init__(self, benchmark: Benchmark, *, backend: str = "fast") -> None:
        if backend not in BACKENDS:
            raise InputError(f"backend {backend!r}: expected one of {list(BACKENDS)}")
        self.benchmark = benchmark
        self.backend = backend
        num_classes = len(benchmark.classes.instance_ids)
        self._entries: list[list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = [[] for _ in OVERLAPS]
        self._hard_fn = np.zeros((len(OVERLAPS), num_classes), dtype=np.int64)
        self._has_gt = np.zeros(num_classes, dtype=bool)
        self._has_pred = np.zeros(num_classes, dtype=bool)
        self.scene_ids: list[str] = []

    def add(self, scene_id: str, gt, masks, label_ids, scores) -> None:
        """Adds one scene: ``gt [M]``, ``masks [K, M]``, ``label_ids [K]``, ``scores [K]``."""
        if scene_id in self.scene_ids:
            raise InputError(f"scene {scene_id!r} was added twice")
        stats = scene_statistics(gt, masks, label_ids, scores, self.benchmark,
                                 backend=self.backend, scene_id=scene_id)
        self.add_statistics(scene_id, stats)

    def add_statistics(self, scene_id: str, stats: SceneStatistics) -> None:
        num_classes = len(self._has_gt)
        self.scene_ids.append(scene_id)
        self._has_gt[stats.gt_classes[stats.gt_sizes >= MIN_REGION_SIZE]] = True
        self._has_pred[stats.pred_classes] = True
        for o, overlap in enumerate(OVERLAPS):
            classes, scores, is_true, unmatched = match_scene(stats, float(overlap))
            self._entries[o].append((classes, scores, is_true))
            self._hard_fn[o] += np.bincount(unmatched, minlength=num_classes)

    def ap_matrix(self) -> np.ndarray:
        """``[C, O]`` AP per instance class and threshold (``OVERLAPS`` order); NaN = no GT."""
        num_classes = len(self._has_gt)
        ap = np.full((num_classes, len(OVERLAPS)), np.nan)
        for o in range(len(OVERLAPS)):
            entries = self._entries[o]
            classes = np.concatenate([e[0] for e in entries]) if entries else np.zeros(0, np.int64)
            scores = np.concatenate([e[1] for e in entries]) if entries else np.zeros(0)
            is_true = np.concatenate([e[2] for e in entries]) if entries else np.zeros(0)
            by_class = np.argsort(classes, kind="stable")
            bounds = np.searchsorted(classes[by_class], np.arange(num_classes + 1))
            for c in range(num_classes):
                if not self._has_gt[c]:
                    continue
                if not self._has_pred[c]:
                    ap[c, o] = 0.0
                    continue
                rows = by_class[bounds[c]:bounds[c + 1]]
                ap[c, o] = average_precision(is_true[rows], scores[rows], int(self._hard_fn[o, c]))
        return ap

    def result(self) -> dict:
        """``{"all_ap", "all_ap_50%", "all_ap_25%", "classes": {name: {"ap", "ap50%",
        "ap25%"}}}`` plus ``"<split>_ap"``, ``"<split>_ap_50%"``, ``"<split>_ap_25%"``."""
        return instance_averages(self.ap_matrix(), self.benchmark)


def _nanmean(values: np.ndarray) -> float:
    finite = ~np.isnan(values)
    return float(np.nanmean(values)) if finite.any() else float("nan")


def instance_averages(ap: np.ndarray, benchmark: Benchmark) -> dict:
    """The script's ``compute_averages`` (nanmean over classes x thresholds), plus splits."""

    def means(rows: np.ndarray) -> tuple[float, float, float]:
        # The script averages a [thresholds, classes] copy; the same layout gives the same bits.
        block = ap[rows]
        return (_nanmean(np.ascontiguousarray(block[:, _AP_THRESHOLDS].T)),
                _nanmean(block[:, _AP50]), _nanmean(block[:, _AP25]))

    instance_ids = benchmark.classes.instance_ids
    everything = np.arange(len(instance_ids))
    out: dict = {}
    out["all_ap"], out["all_ap_50%"], out["all_ap_25%"] = means(everything)
    out["classes"] = {
        name: {"ap": float(np.average(ap[c, _AP_THRESHOLDS])), "ap50%": float(ap[c, _AP50]),
               "ap25%": float(ap[c, _AP25])}
        for c, name in enumerate(benchmark.instance_names)
    }
    index = {class_id: c for c, class_id in enumerate(instance_ids)}
    for split, ids in benchmark.instance_splits().items():
        rows = np.array([index[i] for i in ids], dtype=np.int64)
        out[f"{split}_ap"], out[f"{split}_ap_50%"], out[f"{split}_ap_25%"] = means(rows)
    return out


def _stack_predictions(scene_id: str, preds, num_points: int):
    """``list of (mask [M], label_id, score)`` -> ``masks [K, M], label_ids [K], scores [K]``."""
    if not isinstance(preds, Sequence):
        raise InputError(f"scene {scene_id!r}: predictions must be a list of (mask, label_id, score)")
    masks = np.zeros((len(preds), num_points), dtype=bool)
    label_ids = np.zeros(len(preds), dtype=np.int64)
    scores = np.zeros(len(preds), dtype=np.float64)
    for k, pred in enumerate(preds):
        try:
            mask, label_id, score = pred
        except (TypeError, ValueError):
            raise InputError(f"scene {scene_id!r}: prediction {k} is not a (mask, label_id, score) triple") from None
        mask = _as_numpy(mask).reshape(-1)
        if mask.shape[0] != num_points:
            raise InputError(f"scene {scene_id!r}: prediction {k} mask has {mask.shape[0]} values, "
                             f"expected {num_points} (one per GT vertex)")
        masks[k] = mask != 0
        label_value = float(_as_numpy(label_id))
        if label_value != round(label_value):
            raise InputError(f"scene {scene_id!r}: prediction {k} label id {label_value} is not an integer")
        label_ids[k] = int(label_value)
        scores[k] = float(_as_numpy(score))
    return masks, label_ids, scores


def check_scene_sets(preds: Mapping, gts: Mapping, what: str = "prediction") -> list[str]:
    """Scene ids present in both (sorted); a GT scene without a prediction (or the reverse)
    is an input error."""
    missing = sorted(set(gts) - set(preds))
    if missing:
        raise InputError(f"no {what} for ground-truth scene {missing[0]!r} ({len(missing)} missing)")
    extra = sorted(set(preds) - set(gts))
    if extra:
        raise InputError(f"{what} for scene {extra[0]!r} has no ground truth ({len(extra)} such scenes)")
    return sorted(gts)


def evaluate_instances(preds: Mapping, gts: Mapping, benchmark: Benchmark, *,
                       backend: str = "fast") -> dict:
    """ScanNet instance AP. ``gts[scene] = int [M]`` (class*1000+instance per vertex),
    ``preds[scene] = list of (mask bool [M], label_id, score)``. Returns the script's dict
    (docs/design.md#benchmark-files keys); NaN for classes without GT."""
    evaluator = InstanceEvaluator(benchmark, backend=backend)
    for scene_id in check_scene_sets(preds, gts):
        gt = _as_numpy(gts[scene_id])
        masks, label_ids, scores = _stack_predictions(scene_id, preds[scene_id], gt.reshape(-1).shape[0])
        evaluator.add(scene_id, gt, masks, label_ids, scores)
    return evaluator.result()

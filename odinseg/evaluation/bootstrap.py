"""Percentile bootstrap intervals over scenes, for scores that do not decompose per scene.

AP pools every scene's instances before ranking them, so an interval over scenes resamples
whole scenes with replacement and recomputes the score on each resample (Efron's percentile
bootstrap); a scene drawn twice enters as two copies.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from odinseg.errors import InputError


def bootstrap_intervals(units: Sequence[str], statistic: Callable[[list[str]], dict[str, float]], *,
                        resamples: int = 200, level: float = 0.95, seed: int = 0
                        ) -> dict[str, tuple[float, float]]:
    """{name: (low, high)} percentile intervals of the scores ``statistic`` returns.

    units: the scene ids; statistic(sample) scores a list of ids drawn with replacement
    (repeats included, same length as ``units``) and returns every score at once, so one
    resample is scored once. Resamples where a score is NaN (e.g. no ground truth drawn) are
    left out of that score's interval; all NaN gives (NaN, NaN).
    """
    if not units:
        raise InputError("bootstrap: expected at least one scene")
    if not 0 < level < 1 or resamples < 1:
        raise InputError(f"bootstrap: expected 0 < level < 1 and resamples >= 1, got {level}, {resamples}")
    rng = np.random.default_rng(seed)
    draws = [statistic([units[i] for i in rng.integers(0, len(units), len(units))]) for _ in range(resamples)]
    tail = (1 - level) / 2 * 100
    intervals = {}
    for name in draws[0]:
        values = np.array([draw[name] for draw in draws], dtype=np.float64)
        values = values[np.isfinite(values)]
        if values.size == 0:
            intervals[name] = (float("nan"), float("nan"))
            continue
        low, high = np.percentile(values, [tail, 100 - tail])
        intervals[name] = (float(low), float(high))
    return intervals


# ------------------------------------------------------------------ paired comparisons

# z_{1 - alpha/2} + z_{power} for a two-sided test at alpha 0.05 with 80 % power
MDE_FACTOR = 1.959963984540054 + 0.8416212335729143


class PooledScores:
    """Per-scene counts of one trained model's test run, rescored on any multiset of scenes.

    ``add(scene_id, stats, confusion)`` keeps a scene's instance ``SceneStatistics`` (matched
    against its GT once per overlap threshold) and its ``[C, C+1]`` semantic confusion;
    ``score(scene_ids)`` pools the listed scenes (repeats count again, as a bootstrap draw
    needs) exactly as the ScanNet scripts pool a test set: instances of every scene are ranked
    together per class (AP is not a mean of per-scene APs) and the confusions are summed.
    Returns ``{"mAP", "AP50", "AP25", "mIoU"}`` as fractions (NaN where undefined).
    """

    def __init__(self, benchmark=None) -> None:
        from odinseg.evaluation import scannet_benchmark

        self.benchmark = benchmark or scannet_benchmark()
        self._scenes: dict[str, tuple] = {}

    def add(self, scene_id: str, stats, confusion: np.ndarray | None = None) -> None:
        from odinseg.evaluation.instance import MIN_REGION_SIZE, OVERLAPS, match_scene

        num_classes = len(self.benchmark.classes.instance_ids)
        entries, hard_fn = [], np.zeros((len(OVERLAPS), num_classes), dtype=np.int64)
        for o, overlap in enumerate(OVERLAPS):
            classes, scores, is_true, unmatched = match_scene(stats, float(overlap))
            entries.append((classes, scores, is_true))
            hard_fn[o] = np.bincount(unmatched, minlength=num_classes)
        has_gt = np.zeros(num_classes, dtype=bool)
        has_gt[stats.gt_classes[stats.gt_sizes >= MIN_REGION_SIZE]] = True
        has_pred = np.zeros(num_classes, dtype=bool)
        has_pred[stats.pred_classes] = True
        self._scenes[scene_id] = (entries, hard_fn, has_gt, has_pred,
                                  None if confusion is None else np.asarray(confusion, dtype=np.int64))

    @property
    def scene_ids(self) -> list[str]:
        return list(self._scenes)

    def score(self, scene_ids: Sequence[str]) -> dict[str, float]:
        from odinseg.evaluation import InstanceEvaluator, SemanticEvaluator
        from odinseg.evaluation.instance import OVERLAPS

        missing = [s for s in scene_ids if s not in self._scenes]
        if missing:
            raise InputError(f"paired scores: no statistics for scene {missing[0]!r}")
        parts = [self._scenes[s] for s in scene_ids]
        evaluator = InstanceEvaluator(self.benchmark)
        evaluator._entries = [[p[0][o] for p in parts] for o in range(len(OVERLAPS))]
        evaluator._hard_fn = sum(p[1] for p in parts)
        evaluator._has_gt = np.any([p[2] for p in parts], axis=0)
        evaluator._has_pred = np.any([p[3] for p in parts], axis=0)
        instance = evaluator.result()
        out = {"mAP": instance["all_ap"], "AP50": instance["all_ap_50%"], "AP25": instance["all_ap_25%"]}
        confusions = [p[4] for p in parts if p[4] is not None]
        if len(confusions) == len(parts) and parts:
            semantic = SemanticEvaluator(self.benchmark)
            semantic.confusion = sum(confusions)
            out["mIoU"] = semantic.result()["miou"]
        else:
            out["mIoU"] = float("nan")
        return {k: float("nan") if v is None else float(v) for k, v in out.items()}


def paired_bootstrap(score: Callable[[str, int, list[str]], dict[str, float]], arms: tuple[str, str],
                     seeds: Sequence[int], scenes: Sequence[str], *, resamples: int = 2000,
                     level: float = 0.95, seed: int = 0) -> dict[str, dict]:
    """Paired, hierarchical bootstrap of the effect ``arms[0] - arms[1]``.

    ``score(arm, training_seed, scene_ids)`` is the pooled score of the model trained with
    that seed on a multiset of test scenes (:class:`PooledScores`). Both arms of one seed share
    the training seed (data order, initialisation) and the test scenes, so the effect of a
    seed is ``score(a, s, S) - score(b, s, S)`` on the same scenes S, and the effect is its
    mean over seeds. One draw resamples the seeds with replacement, then, for every drawn
    seed independently, the scenes with replacement (the same scene draw for both arms), and
    recomputes the pooled scores of each arm on its draw.

    Returns per metric: ``effect`` (on the data as measured), ``low``/``high`` (percentile
    interval at ``level``), ``se`` (the standard deviation of the draws), ``mde`` (the
    minimum detectable effect: ``MDE_FACTOR`` x se, two-sided alpha 0.05 and 80 % power, the
    normal approximation with the bootstrap standard error), ``per_seed`` (the effect of
    every seed on all scenes), ``per_scene`` (mean over seeds of each scene's own difference,
    descriptive: one scene's AP is noisy), ``wins`` (seeds with a positive effect), ``draws``
    (finite draws used).
    """
    seeds, scenes = [int(s) for s in seeds], list(scenes)
    if not seeds or not scenes:
        raise InputError("paired bootstrap: expected at least one seed and one scene")
    if not 0 < level < 1 or resamples < 1:
        raise InputError(f"paired bootstrap: expected 0 < level < 1 and resamples >= 1, got {level}, {resamples}")
    a, b = arms

    def difference(s: int, sample: list[str]) -> dict[str, float]:
        x, y = score(a, s, sample), score(b, s, sample)
        return {k: x[k] - y[k] for k in x}

    per_seed = {s: difference(s, scenes) for s in seeds}
    metrics = list(next(iter(per_seed.values())))
    single = {(s, c): difference(s, [c]) for s in seeds for c in scenes}
    per_scene = {}
    for c in scenes:
        per_scene[c] = {}
        for k in metrics:
            values = np.array([single[(s, c)][k] for s in seeds], dtype=np.float64)
            per_scene[c][k] = float(values[np.isfinite(values)].mean()) if np.isfinite(values).any() else float("nan")
    rng = np.random.default_rng(seed)
    draws = np.full((resamples, len(metrics)), np.nan)
    for r in range(resamples):
        drawn = rng.integers(0, len(seeds), len(seeds))
        values = []
        for i in drawn:
            sample = [scenes[j] for j in rng.integers(0, len(scenes), len(scenes))]
            d = difference(seeds[i], sample)
            values.append([d[k] for k in metrics])
        draws[r] = np.mean(values, axis=0)
    tail = (1 - level) / 2 * 100
    out = {}
    for m, name in enumerate(metrics):
        effects = np.array([per_seed[s][name] for s in seeds], dtype=np.float64)
        column = draws[:, m][np.isfinite(draws[:, m])]
        low, high = (np.percentile(column, [tail, 100 - tail]) if column.size else (np.nan, np.nan))
        se = float(column.std()) if column.size else float("nan")
        out[name] = {"effect": float(np.mean(effects)), "low": float(low), "high": float(high), "se": se,
                     "mde": MDE_FACTOR * se, "per_seed": {str(s): float(per_seed[s][name]) for s in seeds},
                     "per_scene": {c: per_scene[c][name] for c in scenes},
                     "wins": int(np.sum(effects > 0)), "draws": int(column.size)}
    return out

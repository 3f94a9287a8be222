"""Paired hierarchical bootstrap (odinseg.evaluation.bootstrap.paired_bootstrap) against
independent references: the exact distribution by enumerating every resample of a tiny
design, and the float64 closed form of the bootstrap variance of a mean difference; pooled
rescoring (PooledScores) against the evaluator run on the same scenes."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from odinseg.errors import InputError
from odinseg.evaluation.bootstrap import MDE_FACTOR, PooledScores, paired_bootstrap


def _ratio_score(table):
    """A pooled (non-additive) score: sum of hits / sum of totals over the drawn scenes."""
    def score(arm, seed, sample):
        hits = sum(table[arm][seed][c][0] for c in sample)
        total = sum(table[arm][seed][c][1] for c in sample)
        return {"rate": hits / total}
    return score


def test_matches_the_exact_distribution_of_a_tiny_design():
    rng = np.random.default_rng(3)
    seeds, scenes = [0, 1], ["s0", "s1"]
    table = {arm: {s: {c: (float(rng.integers(1, 9)), float(rng.integers(10, 20))) for c in scenes}
                   for s in seeds} for arm in ("a", "b")}
    score = _ratio_score(table)
    # every draw: seeds (2^2 ordered) then, per drawn seed, scenes (2^2 ordered): 4 * 16 outcomes
    exact = []
    for drawn in itertools.product(seeds, repeat=2):
        for samples in itertools.product(itertools.product(scenes, repeat=2), repeat=2):
            exact.append(np.mean([score("a", s, list(c))["rate"] - score("b", s, list(c))["rate"]
                                  for s, c in zip(drawn, samples)]))
    exact = np.array(exact)
    result = paired_bootstrap(score, ("a", "b"), seeds, scenes, resamples=20000, seed=5)["rate"]
    direct = np.mean([score("a", s, scenes)["rate"] - score("b", s, scenes)["rate"] for s in seeds])
    assert result["effect"] == pytest.approx(direct, abs=1e-12)
    assert result["se"] == pytest.approx(exact.std(), rel=0.03)
    assert result["low"] == pytest.approx(np.percentile(exact, 2.5), abs=0.25 * exact.std())
    assert result["high"] == pytest.approx(np.percentile(exact, 97.5), abs=0.25 * exact.std())
    assert result["mde"] == pytest.approx(2.8016 * result["se"], rel=1e-4)
    assert result["draws"] == 20000 and result["wins"] == int(sum(
        score("a", s, scenes)["rate"] > score("b", s, scenes)["rate"] for s in seeds))


def test_se_of_a_mean_difference_matches_the_closed_form():
    rng = np.random.default_rng(11)
    seeds, scenes = list(range(5)), [f"c{i}" for i in range(7)]
    d = rng.normal(0.03, 0.05, (5, 7)) + rng.normal(0, 0.02, (5, 1))  # seed effects + scene noise

    def score(arm, seed, sample):
        if arm == "b":
            return {"m": 0.0}
        return {"m": float(np.mean([d[seed, scenes.index(c)] for c in sample]))}

    # T = mean over S drawn seeds of X, X = mean of C scenes drawn from a uniformly drawn seed:
    # Var T = (Var_j m_j + E_j sigma_j^2 / C) / S (population variances)
    m, sigma2 = d.mean(1), d.var(1)
    closed = np.sqrt((m.var() + sigma2.mean() / 7) / 5)
    result = paired_bootstrap(score, ("a", "b"), seeds, scenes, resamples=6000, seed=2)["m"]
    assert result["effect"] == pytest.approx(d.mean(), abs=1e-12)
    assert result["se"] == pytest.approx(closed, rel=0.05)
    assert result["per_scene"]["c3"] == pytest.approx(d[:, 3].mean())
    assert MDE_FACTOR == pytest.approx(1.96 + 0.8416, abs=1e-3)


def test_identical_arms_have_zero_effect_and_bad_input_is_refused():
    score = lambda arm, seed, sample: {"x": float(len(sample) + seed)}  # noqa: E731
    result = paired_bootstrap(score, ("a", "b"), [0, 1], ["u"], resamples=50)["x"]
    assert result["effect"] == result["low"] == result["high"] == result["se"] == 0.0
    with pytest.raises(InputError, match="at least one seed"):
        paired_bootstrap(score, ("a", "b"), [], ["u"])


def test_pooled_scores_equal_the_evaluator_on_the_same_scenes():
    from odinseg.evaluation import InstanceEvaluator, SemanticEvaluator, scannet_benchmark
    from odinseg.evaluation.instance import scene_statistics

    benchmark = scannet_benchmark()
    rng = np.random.default_rng(0)
    pooled, scenes = PooledScores(benchmark), {}
    for k in range(3):
        n = 3000
        gt_inst = rng.integers(0, 6, n)
        labels = np.array([0, 3, 5, 5, 7, 39])[gt_inst]
        gt = np.where(gt_inst > 0, labels * 1000 + gt_inst, 0)
        masks = np.stack([(gt_inst == i) ^ (rng.random(n) < 0.1) for i in range(1, 6)] + [rng.random(n) < 0.2])
        pred_labels = np.array([3, 5, 5, 7, 39, 5])
        scores = rng.random(6)
        semantic_pred = np.where(rng.random(n) < 0.8, np.where(labels > 0, labels, 1), 4)
        sid = f"scene{k}"
        scenes[sid] = (gt, masks, pred_labels, scores, np.where(labels > 0, labels, 1), semantic_pred)
        stats = scene_statistics(gt, masks, pred_labels, scores, benchmark, scene_id=sid)
        sem = SemanticEvaluator(benchmark)
        sem.add(sid, scenes[sid][4], semantic_pred)
        pooled.add(sid, stats, sem.confusion)
    sample = ["scene0", "scene2", "scene2"]
    reference, semantic = InstanceEvaluator(benchmark), SemanticEvaluator(benchmark)
    for i, sid in enumerate(sample):  # a repeated scene enters as a copy
        gt, masks, pred_labels, scores, sem_gt, sem_pred = scenes[sid]
        reference.add(f"{sid}#{i}", gt, masks, pred_labels, scores)
        semantic.add(f"{sid}#{i}", sem_gt, sem_pred)
    expected = reference.result()
    got = pooled.score(sample)
    assert got["mAP"] == pytest.approx(expected["all_ap"], abs=1e-12)
    assert got["AP50"] == pytest.approx(expected["all_ap_50%"], abs=1e-12)
    assert got["AP25"] == pytest.approx(expected["all_ap_25%"], abs=1e-12)
    assert got["mIoU"] == pytest.approx(semantic.result()["miou"], abs=1e-12)
    with pytest.raises(InputError, match="no statistics"):
        pooled.score(["nope"])


def test_ablation_grid_pairs_runs_from_their_saved_scene_statistics(tmp_path):
    """benchmarks/ablations.py: per-scene counts round-trip through the run folders' .npz and
    the paired effect of full - none equals the mean over seeds of the pooled differences."""
    import json

    from _benchmark_scripts import load_benchmark

    from odinseg.evaluation import SemanticEvaluator, scannet_benchmark
    from odinseg.evaluation.instance import scene_statistics

    ab = load_benchmark("ablations")
    benchmark = scannet_benchmark()
    rng = np.random.default_rng(7)
    n = 2000
    gt_inst = rng.integers(0, 5, (3, n))
    labels = np.array([0, 3, 5, 7, 39])
    jobs, direct = [], {}
    for name, noise in (("full", 0.05), ("none", 0.3)):
        for seed in (0, 1):
            per_scene, pooled = {}, PooledScores(benchmark)
            for k in range(3):
                g = gt_inst[k]
                gt = np.where(g > 0, labels[g] * 1000 + g, 0)
                masks = np.stack([(g == i) ^ (rng.random(n) < noise) for i in range(1, 5)])
                stats = scene_statistics(gt, masks, labels[1:], rng.random(4), benchmark, scene_id=f"s{k}")
                sem = SemanticEvaluator(benchmark)
                sem.add(f"s{k}", np.where(labels[g] > 0, labels[g], 1), np.where(rng.random(n) < 1 - noise,
                                                                              np.where(labels[g] > 0, labels[g], 1), 4))
                per_scene[f"s{k}"] = (stats, sem.confusion)
                pooled.add(f"s{k}", stats, sem.confusion)
            direct[(name, seed)] = pooled.score(["s0", "s1", "s2"])
            run = tmp_path / name / f"seed_{seed}"
            run.mkdir(parents=True)
            ab.save_scene_statistics(ab.scenes_path(run, name), per_scene)
            key = {"seed": 1}
            (run / "eval.json").write_text(json.dumps({"test_key": key, "steps": 5, "rows": [
                {"variant": name, "seed": seed, **direct[(name, seed)]}]}))
            jobs.append(ab.Job(variant=name, seed=seed, base_config="", overrides=[], run_dir=str(run),
                               train_data="", test_folders=[], test_key=key, steps=5))
    loaded = ab.load_scene_statistics(ab.scenes_path(tmp_path / "full" / "seed_0", "full"))
    assert loaded.score(["s0", "s1", "s2"]) == pytest.approx(direct[("full", 0)], nan_ok=True)
    [effect] = ab.paired_effects(jobs, [("full", "none")], resamples=200)
    assert effect["seeds"] == [0, 1] and effect["scenes"] == ["s0", "s1", "s2"]
    for metric in ("mAP", "AP50", "mIoU"):
        expected = np.mean([direct[("full", s)][metric] - direct[("none", s)][metric] for s in (0, 1)])
        assert effect["metrics"][metric]["effect"] == pytest.approx(expected, abs=1e-12)
        assert effect["metrics"][metric]["low"] <= effect["metrics"][metric]["high"]
    assert "full - none" in ab.paired_table([effect])

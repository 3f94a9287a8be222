"""benchmarks/recipe_study.py: every arm is a valid config, per-scene held-out records round-trip,
and the paired bootstrap equals a brute-force enumeration of resamples on a small case."""

from __future__ import annotations

import dataclasses
import itertools
import json

import numpy as np
import pytest
from _benchmark_scripts import load_benchmark

from odinseg.evaluation import SemanticEvaluator, scannet_benchmark
from odinseg.evaluation.instance import scene_statistics
from odinseg.evaluation.scene_scores import SceneScores
from odinseg.train.experiment import load_experiment

rs = load_benchmark("recipe_study")


@pytest.mark.parametrize("arm", sorted(rs.ARMS))
def test_every_arm_is_a_valid_config(tmp_path, arm):
    rs.convergence.VARIANTS.update(rs.ARMS)
    args = rs.parser().parse_args(["train", "--data", str(tmp_path), "--out", str(tmp_path / "out")])
    harness = rs.argparse.Namespace(config=args.config, data=args.data, extra_data=None, init=args.init,
                                    cpu_budget=args.cpu_budget, val_every=args.val_every,
                                    set=rs.shared_settings(args), out=args.out)
    command = rs.convergence.train_command(harness, arm)
    config = load_experiment(args.config, command[command.index("--resume") + 1:])
    assert config.train.max_seconds == 600 and config.train.budget_clock == "cpu"
    assert config.optim.lr_drops == () and config.data.val_max_scenes == 4
    changed = dict(o.split("=", 1) for o in rs.ARMS[arm][0])
    if "optim.lr" in changed:
        assert config.optim.lr == float(changed["optim.lr"])
    if "train.ema_decay" in changed:
        assert config.train.ema_decay == float(changed["train.ema_decay"])


def _scene_scores(rng, benchmark, sid, shift):
    """A toy scene: 3 chairs on 400 vertices, predictions of varying quality."""
    chair = 5
    gt = np.zeros(400, np.int64)
    for k in range(3):
        gt[k * 120:(k + 1) * 120] = chair * 1000 + k + 1
    masks = np.zeros((3, 400), bool)
    for k in range(3):
        start = k * 120 + int(rng.integers(0, 80)) + shift
        masks[k, start:start + 120] = True
    scores = rng.uniform(0.2, 1.0, 3)
    stats = scene_statistics(gt, masks, np.full(3, chair), scores, benchmark, scene_id=sid)
    semantic = SemanticEvaluator(benchmark)
    semantic.add(sid, gt // 1000, np.where(masks.any(0), chair, 1))
    return stats, semantic.confusion


def _demo_scores(seed, shift):
    benchmark = scannet_benchmark()
    rng = np.random.default_rng(seed)
    scores = SceneScores()
    for i in range(4):
        sid = f"scene{i:04d}_00"
        scores.instance_stats[sid], scores.confusion[sid] = _scene_scores(rng, benchmark, sid, shift)
    return scores


def test_paired_bootstrap_matches_enumeration():
    arm, base = _demo_scores(0, 0), _demo_scores(1, 10)
    scenes = sorted(arm.instance_stats)
    result = rs.paired_bootstrap(arm, base, scenes, resamples=4000, seed=3)
    full = {k: arm.headline(scenes)[k] - base.headline(scenes)[k] for k in ("AP50", "mIoU")}
    # every ordered resample of 4 scenes, equally likely: the exact bootstrap distribution
    diffs = {k: [] for k in full}
    for sample in itertools.product(scenes, repeat=len(scenes)):
        a, b = arm.headline(list(sample)), base.headline(list(sample))
        for k in diffs:
            diffs[k].append(a[k] - b[k])
    for key, value in full.items():
        assert result[key]["difference"] == pytest.approx(value, abs=1e-12)
        exact = np.percentile(diffs[key], [2.5, 97.5])
        # 4000 Monte-Carlo resamples against the exact quantiles: within a few percent of the range
        spread = max(diffs[key]) - min(diffs[key])
        np.testing.assert_allclose(result[key]["interval_95"], exact, atol=0.08 * spread + 1e-9)
    same = rs.paired_bootstrap(arm, arm, scenes, resamples=50)
    assert same["AP50"]["interval_95"] == [0.0, 0.0] and same["mIoU"]["difference"] == 0.0


def test_held_out_records_round_trip(tmp_path):
    scores = _demo_scores(2, 0)
    for sid, stats in scores.instance_stats.items():
        np.savez_compressed(tmp_path / f"{sid}.npz", confusion=scores.confusion[sid], **dataclasses.asdict(stats))
        (tmp_path / f"{sid}.json").write_text(json.dumps({"weights": "w", "categories": [], "frames": []}))
    loaded = rs.load_scores(tmp_path)
    scenes = sorted(scores.instance_stats)
    assert loaded.headline(scenes) == scores.headline(scenes)

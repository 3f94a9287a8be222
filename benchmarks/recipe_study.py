"""The recipe study: which training choices raise held-out scores at equal CPU time.

    python benchmarks/recipe_study.py train --data DATA --out OUT [--arms base ema ...] [--cpu-budget 600]
    python benchmarks/recipe_study.py score --heldout HELDOUT --out OUT [--arms ...] [--short-edge 120]
    python benchmarks/recipe_study.py report --out OUT [--json benchmarks/results/recipe_study.json]

Pre-registered in ``docs/recipe_study.md`` (hypotheses, arms, metric, criterion). Every arm
continues the same weights (``--init``, default the shipped checkpoint) with the stage-3 config
plus its own overrides (``ARMS``) for the same training CPU time (the training process's CPU
seconds, one thread, data loading in-process; ``benchmarks/convergence.py`` runs them).

``score`` segments every scene of the held-out split (a fresh seed no arm trains or validates
on) with each arm's final weights: 3D on ``--frames`` evenly spaced views, and ``--frames-2d`` of
them alone in 2D. Per scene it keeps the threshold-free instance counts, the semantic confusion
and the 2D results (``OUT/<arm>/heldout/``), so an interrupted scoring resumes and ``report``
rescores any resample of scenes. ``report`` compares each arm with ``base`` paired: the same
scenes, one percentile bootstrap over scenes that draws the same resample for both arms and
takes the difference of the pooled scores (AP pools instances over scenes, so differences are
of pooled scores, not means of per-scene scores).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import convergence  # noqa: E402  (the training harness this study drives)

DEFAULT_CONFIG = ROOT / "configs" / "odin_tiny_synthetic_stage3.yaml"
DEFAULT_JSON = ROOT / "benchmarks" / "results" / "recipe_study.json"
DEFAULT_FIGURE = ROOT / "docs" / "recipe_study.png"
BASE = "base"
START = "start"  # the weights every arm continues, scored as they are (a reference, not an arm)
# The pre-registered arms: name -> (overrides on the stage-3 config, hypothesis)
ARMS: dict[str, tuple[tuple[str, ...], str]] = {
    BASE: ((), "the stage-3 recipe: lr 1e-4, 2 x 8 views at 120x160, one AdamW"),
    "lr_3e-5": (("optim.lr=3e-5",), "a smaller learning rate suits 16 views per update"),
    "ema": (("train.ema_decay=0.995",), "an average of the weights scores higher than the last weights"),
    "views_240": (("data.image_size=[240,320]", "augment.crop_size=256", "loss.num_points=12544"),
                  "views at 240x320 (256 crops) give finer masks despite fewer steps"),
    "repeat_rare": (("data.repeat_threshold=0.3",), "rooms with rare classes drawn more often"),
    "accum_4": (("train.grad_accum=4",), "4 micro-batches per update (64 views) steady the updates"),
    "restart": ((), "a warm restart half-way (fresh AdamW and warm-up), as between stages; "
                    "base is the single schedule with the optimiser state carried"),
}
SCORES = ("AP50", "mIoU", "2d_AP50", "AP25", "AP")
# arms whose model sees other views than --short-edge at test time: the size they trained at
TEST_SHORT_EDGE = {"views_240": 240}


def shared_settings(args: argparse.Namespace) -> list[str]:
    """Validation kept cheap (4 rooms, 16 views, 4 frames in 2D): it draws the curves only."""
    return ["data.val_max_scenes=4", "data.val_max_frames=16", "data.val_2d_frames=4", *args.set]


def train(args: argparse.Namespace) -> int:
    """Train the arms two at a time through the convergence harness (resumable)."""
    for name, (overrides, about) in ARMS.items():
        convergence.VARIANTS[name] = (overrides, about)
    half = args.cpu_budget / 2
    # restart: two runs of half the budget, the second from the first's last weights
    convergence.VARIANTS["restart_b"] = ((), "second half of restart")
    jobs = [name for name in args.arms if name != "restart"]
    harness = argparse.Namespace(config=args.config, data=args.data, extra_data=None, init=args.init,
                                 cpu_budget=args.cpu_budget, val_every=args.val_every,
                                 set=shared_settings(args), out=args.out)
    from concurrent.futures import ThreadPoolExecutor

    def run(name: str) -> int:
        if name != "restart":
            return convergence.run_one(harness, name)
        first = argparse.Namespace(**{**vars(harness), "cpu_budget": half})
        code = convergence.run_one(first, "restart")
        last = latest(Path(args.out) / "restart")
        if code or last is None:
            return code or 1
        second = argparse.Namespace(**{**vars(harness), "cpu_budget": half, "init": last})
        return convergence.run_one(second, "restart_b")

    with ThreadPoolExecutor(max_workers=args.parallel) as pool:
        codes = list(pool.map(run, jobs + (["restart"] if "restart" in args.arms else [])))
    return int(any(codes))


def latest(run: Path) -> Path | None:
    from odinseg.train.checkpoint import latest_checkpoint

    return latest_checkpoint(run) if run.is_dir() else None


def final_weights(out: Path, arm: str) -> Path | None:
    if arm == START:
        return convergence.DEFAULT_INIT
    return latest(out / ("restart_b" if arm == "restart" else arm))


def heldout_scenes(folder: Path, split: str) -> list[Path]:
    from odinseg.data.splits import list_scenes

    return list_scenes(folder, split)


def score(args: argparse.Namespace) -> int:
    """Per-scene held-out statistics of every arm's final weights (resumable)."""
    import torch
    from tqdm import tqdm

    from odinseg.data.scannet import read_scannet_scene
    from odinseg.evaluation.scene_scores import SceneScores
    from odinseg.inference.api import load_model

    torch.set_num_threads(1)
    scenes = heldout_scenes(args.heldout, args.split)
    for arm in args.arms:
        weights = final_weights(args.out, arm)
        if weights is None:
            print(f"{arm}: no checkpoint yet, skipped", flush=True)
            continue
        folder = args.out / arm / "heldout"
        folder.mkdir(parents=True, exist_ok=True)
        segmenter = None
        for path in tqdm(scenes, desc=f"{arm} held-out", unit="scene"):
            if (folder / f"{path.name}.json").is_file():
                continue
            if segmenter is None:
                short_edge = TEST_SHORT_EDGE.get(arm, args.short_edge)
                segmenter = load_model(weights, short_edge=short_edge or None, superpoints=False)
            scene = read_scannet_scene(path)
            keep = np.unique(np.linspace(0, scene.num_views - 1, args.frames).round().astype(np.int64))
            scene = scene.select_views(torch.from_numpy(keep))
            scores = SceneScores()
            scores.add(segmenter.segment_scene(scene), scene)
            if args.frames_2d:
                scores.add_2d(segmenter, scene, args.frames_2d)
            np.savez_compressed(folder / f"{path.name}.npz", confusion=scores.confusion[scene.scene_id],
                                **dataclasses.asdict(scores.instance_stats[scene.scene_id]))
            categories, frames = scores.frames_2d.get(scene.scene_id, ([], []))
            (folder / f"{path.name}.json").write_text(json.dumps({"weights": str(weights), "categories": categories,
                                                                  "frames": frames}))
    return 0


def load_scores(folder: Path):
    """The SceneScores of an arm's held-out folder (scenes in name order)."""
    from odinseg.evaluation.instance import SceneStatistics
    from odinseg.evaluation.scene_scores import SceneScores

    scores = SceneScores()
    for record in sorted(folder.glob("*.json")):
        sid = record.stem
        with np.load(folder / f"{sid}.npz", allow_pickle=False) as arrays:
            fields = {f.name: arrays[f.name] for f in dataclasses.fields(SceneStatistics)}
            scores.instance_stats[sid] = SceneStatistics(**fields)
            scores.confusion[sid] = arrays["confusion"]
        data = json.loads(record.read_text())
        if data["frames"]:
            scores.frames_2d[sid] = (data["categories"], [tuple(f) for f in data["frames"]])
    return scores


def resamples_of(scenes: list[str], resamples: int, seed: int = 0) -> list[list[str]]:
    """``resamples`` draws of len(scenes) scenes with replacement, shared by every arm (paired)."""
    rng = np.random.default_rng(seed)
    return [[scenes[i] for i in rng.integers(0, len(scenes), len(scenes))] for _ in range(resamples)]


def score_draws(scores, samples: list[list[str]], desc: str = "") -> list[dict[str, float]]:
    """The headline scores of every resample (the 2D COCO evaluation is most of the time)."""
    from tqdm import tqdm

    return [scores.headline(sample) for sample in tqdm(samples, desc=desc, unit="resample", disable=not desc)]


def _percentiles(values: list[float]) -> list[float]:
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    return [float(x) for x in np.percentile(values, [2.5, 97.5])] if values.size else [math.nan, math.nan]


def paired_difference(full_arm: dict, full_base: dict, draws_arm: list[dict], draws_base: list[dict]) -> dict:
    """Per score: arm, base, arm - base on all scenes, and the 95% percentile interval of the
    difference over the paired resamples."""
    result = {}
    for key in full_arm:
        diffs = [a[key] - b[key] for a, b in zip(draws_arm, draws_base)]
        finite = np.asarray(diffs, dtype=np.float64)
        finite = finite[np.isfinite(finite)]
        result[key] = {"arm": full_arm[key], "base": full_base[key], "difference": full_arm[key] - full_base[key],
                       "interval_95": _percentiles(diffs), "spread_sd": float(finite.std()) if finite.size else None}
    return result


def paired_bootstrap(arm, base, scenes: list[str], resamples: int, seed: int = 0) -> dict:
    """``paired_difference`` of two arms over ``resamples`` shared resamples of ``scenes``."""
    samples = resamples_of(scenes, resamples, seed)
    return paired_difference(arm.headline(scenes), base.headline(scenes), score_draws(arm, samples),
                             score_draws(base, samples))


def arm_curve(out: Path, arm: str) -> list[dict]:
    """The arm's validation curve; restart's second run continues its first's clock and counts."""
    points = convergence.curve(out / arm)
    if arm == "restart" and points:
        last = points[-1]
        points = points + [{**p, "step": p["step"] + last["step"], "cpu_s": p["cpu_s"] + last["cpu_s"],
                            "wall_s": p["wall_s"] + last["wall_s"],
                            "samples_3d": p["samples_3d"] + last["samples_3d"],
                            "images_2d": p["images_2d"] + last["images_2d"]}
                           for p in convergence.curve(out / "restart_b") if p["step"] > 0]
    return points


def report(args: argparse.Namespace) -> int:
    arms = {arm: load_scores(args.out / arm / "heldout") for arm in args.arms
            if (args.out / arm / "heldout").is_dir()}
    if not arms:
        print(f"{args.out}: no arm is scored yet (run score first)", file=sys.stderr)
        return 1
    # without the base arm (e.g. only `start`, the shipped weights): scores, no comparison
    scenes = sorted(arms[BASE if BASE in arms else next(iter(arms))].instance_stats)
    results: dict = {"_meta": {"heldout_scenes": len(scenes), "resamples": args.resamples,
                               "method": "paired percentile bootstrap over scenes (same resample for both arms)",
                               "command": " ".join(sys.argv[1:])}}
    lines = ["| arm | steps | " + " | ".join(SCORES) + " | AP50 - base [95%] | mIoU - base [95%] | 2D AP50 - base [95%] |",
             "|---|---|" + "---|" * (len(SCORES) + 3)]
    samples = resamples_of(scenes, args.resamples)
    draws, headlines = {}, {}
    for arm, scores in list(arms.items()):
        missing = sorted(set(scenes) - set(scores.instance_stats))
        if missing:
            print(f"{arm}: {len(missing)} held-out scenes not scored yet (e.g. {missing[0]}), skipped", file=sys.stderr)
            del arms[arm]
            continue
        headlines[arm], draws[arm] = scores.headline(scenes), score_draws(scores, samples, desc=arm)
    for arm in arms:
        headline = headlines[arm]
        points = arm_curve(args.out, arm)
        overrides, hypothesis = ARMS.get(arm, ((), "the starting weights, not trained further"))
        entry = {"overrides": list(overrides), "hypothesis": hypothesis, "scores": headline,
                 "intervals_95": {k: _percentiles([d[k] for d in draws[arm]]) for k in headline},
                 "validation_curve": points}
        if arm != BASE and BASE in headlines:
            entry["vs_base"] = paired_difference(headline, headlines[BASE], draws[arm], draws[BASE])
        results[arm] = entry
        steps = points[-1]["step"] if points else (0 if arm == START else "?")
        diffs = []
        for key in ("AP50", "mIoU", "2d_AP50"):
            if "vs_base" not in entry:
                diffs.append("–")
            else:
                d = entry["vs_base"][key]
                diffs.append(f"{100 * d['difference']:+.1f} [{100 * d['interval_95'][0]:+.1f}, "
                             f"{100 * d['interval_95'][1]:+.1f}]")
        lines.append(f"| {arm} | {steps} | " + " | ".join(f"{100 * headline[k]:.1f}" for k in SCORES) + " | "
                     + " | ".join(diffs) + " |")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=1) + "\n")
    print("\n".join(lines))
    print(f"scores x100 on {len(scenes)} held-out scenes; wrote {args.json}")
    if args.figure:
        figure(results, args.figure)
        print(f"wrote {args.figure}")
    return 0


def figure(results: dict, path: Path) -> Path:
    """Validation curves against training CPU time and samples, and the held-out differences."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for arm, entry in results.items():
        if arm.startswith("_"):
            continue
        points = [p for p in entry["validation_curve"] if isinstance(p.get("val/AP50"), (int, float))]
        axes[0].plot([p["cpu_s"] / 60 for p in points], [p["val/AP50"] for p in points], marker="o", ms=3, label=arm)
        axes[1].plot([p["samples_3d"] for p in points], [p["val/mIoU"] for p in points], marker="o", ms=3, label=arm)
    axes[0].set(title="validation 3D AP50", xlabel="training CPU minutes (one thread)")
    axes[1].set(title="validation 3D mIoU", xlabel="3D scene samples")
    arms = [a for a in results if not a.startswith("_") and "vs_base" in results[a]]
    for k, key in enumerate(("AP50", "mIoU", "2d_AP50")):
        diffs = [results[a]["vs_base"][key] for a in arms]
        centre = [100 * d["difference"] for d in diffs]
        low = [100 * (d["difference"] - d["interval_95"][0]) for d in diffs]
        high = [100 * (d["interval_95"][1] - d["difference"]) for d in diffs]
        axes[2].errorbar(np.arange(len(arms)) + 0.2 * (k - 1), centre, yerr=[low, high], fmt="o", capsize=3,
                         label=key)
    axes[2].axhline(0, color="grey", lw=0.8)
    axes[2].set_xticks(range(len(arms)), arms, rotation=30)
    axes[2].set(title=f"held-out: arm - base (x100, 95% paired bootstrap, "
                      f"{results['_meta']['heldout_scenes']} scenes)")
    for axis in axes:
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    for name in ("train", "score", "report"):
        s = sub.add_parser(name)
        s.add_argument("--out", type=Path, required=True, help="folder of the arms' runs")
        choices = list(ARMS) if name == "train" else [START, *ARMS]
        s.add_argument("--arms", nargs="+", default=choices, choices=choices)
        if name == "train":
            s.add_argument("--data", type=Path, required=True, help="odinseg synth folder (train and val splits)")
            s.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
            s.add_argument("--init", type=Path, default=convergence.DEFAULT_INIT)
            s.add_argument("--cpu-budget", type=float, default=600.0, help="training CPU seconds per arm")
            s.add_argument("--val-every", type=int, default=100)
            s.add_argument("--parallel", type=int, default=2)
            s.add_argument("--set", nargs="*", default=[], help="key=value overrides for every arm")
        if name == "score":
            s.add_argument("--heldout", type=Path, required=True, help="odinseg synth folder of a fresh seed")
            s.add_argument("--split", default="train", help="its split to score (default train: all of a "
                                                           "--val-fraction 0 folder)")
            s.add_argument("--frames", type=int, default=24, help="views per scene (evenly spaced)")
            s.add_argument("--frames-2d", type=int, default=6, help="of those, frames scored alone in 2D")
            s.add_argument("--short-edge", type=int, default=120, help="the model's view size (0: as stored)")
        if name == "report":
            s.add_argument("--resamples", type=int, default=200)
            s.add_argument("--json", type=Path, default=DEFAULT_JSON)
            s.add_argument("--figure", type=Path, default=DEFAULT_FIGURE)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    return {"train": train, "score": score, "report": report}[args.command](args)


if __name__ == "__main__":
    raise SystemExit(main())

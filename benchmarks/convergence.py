"""Convergence at equal compute: which recipe choices raise held-out scores fastest on the CPU.

    python benchmarks/convergence.py --data DATA --out OUT [--variants base lr_3e-4 ...]
        [--config configs/odin_tiny_synthetic_2d3d.yaml] [--init odinseg/resources/odin_tiny_synthetic]
        [--cpu-budget 1200] [--val-every 150] [--parallel 2] [--set key=value ...]
    python benchmarks/convergence.py --out OUT --report   # JSON, figure and table from the runs

Every variant continues the same starting weights (``--init``; default: the shipped joint 2D+3D
checkpoint) with the base config (default: the shipped stage-2 recipe, P(3D) = 0.3) plus its
own overrides (``VARIANTS``) for the same budget of training CPU time (``train.max_seconds``
with ``train.budget_clock=cpu``: the training process's CPU seconds, validation excluded, data
loading in-process so that it is counted), with a constant learning rate after the warm-up.
From-scratch runs of the budgets this machine affords score at the floor (see the ablations), so
the study measures what decides the next stage of the shipped model: how to spend the next CPU
hour. Each run validates every ``--val-every`` steps on the validation scenes of DATA (rooms no
run trains on): 3D AP50 / mIoU on every mesh vertex (ScanNet protocol) and 2D mask AP50 on their
colour frames; the run ``init`` (0 steps) scores the common starting point.

Runs live in ``OUT/<variant>/`` (the training loop's run folder); an interrupted study resumes
(each run from its newest checkpoint, its CPU clock included). ``--parallel 2`` runs two jobs
side by side, one torch thread each. Output: ``--json`` (default
``benchmarks/results/convergence.json``): per variant its overrides and validation curve
(step, training CPU / wall seconds, 3D samples and 2D images seen, the scores), plus
``_meta`` (command, budget, data, hardware and load); ``--figure`` (default
``docs/convergence.png``): AP50 / mIoU / 2D AP50 against training CPU time and samples.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

DEFAULT_CONFIG = ROOT / "configs" / "odin_tiny_synthetic_2d3d.yaml"
DEFAULT_INIT = ROOT / "odinseg" / "resources" / "odin_tiny_synthetic"
DEFAULT_JSON = ROOT / "benchmarks" / "results" / "convergence.json"
DEFAULT_FIGURE = ROOT / "docs" / "convergence.png"

# name -> (overrides on top of the base config, what it tests)
VARIANTS: dict[str, tuple[tuple[str, ...], str]] = {
    "base": ((), "the recipe as shipped (lr 1e-4, P(3D) 0.3, 2 x 8 views, 128 crops)"),
    "lr_3e-5": (("optim.lr=3e-5",), "learning rate x0.3"),
    "lr_3e-4": (("optim.lr=3e-4",), "learning rate x3"),
    "lr_1e-3": (("optim.lr=1e-3",), "learning rate x10"),
    "prob3d_0.6": (("data.prob_3d=0.6",), "twice the share of 3D steps"),
    "views_4": (("data.num_frames=4", "data.batch_size=4", "data.batch_size_2d=16"),
                "3D batches of 4 samples x 4 views (as many images, more scenes)"),
    "crop_96": (("augment.crop_size=96", "loss.num_points=1764"), "96x96 crops (cheaper steps)"),
    "points_half": (("loss.num_points=1568",), "half the sampled mask points"),
    "no_object_0.2": (("loss.no_object_weight=0.2",), "no-object weight x2"),
    # data.root comes from --extra-data: more training rooms, the same validation rooms
    "more_scenes": ((), "training on the rooms of --extra-data"),
}
SCORES = ("val/AP50", "val/mIoU", "val2d/AP50", "val/AP25", "val/mAP")
INIT_RUN = "init"


def shared_overrides(args: argparse.Namespace) -> list[str]:
    """What every run shares: the starting weights, the CPU budget, validation, no lr drops."""
    return [f"train.init_weights={Path(args.init).resolve()}", f"train.max_seconds={args.cpu_budget}",
            "train.budget_clock=cpu", "train.max_steps=1000000", f"train.val_every={args.val_every}",
            "train.checkpoint_every=50", "train.keep_checkpoints=1", "train.tensorboard=false",
            "train.num_threads=1", "data.num_workers=0", "optim.lr_drops=[]", *args.set]


def train_command(args: argparse.Namespace, name: str) -> list[str]:
    run = Path(args.out) / name
    extra = ["train.max_steps=0", "train.max_seconds=0"] if name == INIT_RUN else list(VARIANTS[name][0])
    data = args.extra_data if name == "more_scenes" else args.data
    return [sys.executable, "-m", "odinseg", "train", "--config", str(args.config), "--data", str(data),
            "--out", str(run), "--resume", *shared_overrides(args), *extra]


def run_one(args: argparse.Namespace, name: str) -> int:
    run = Path(args.out) / name
    run.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    started = time.perf_counter()
    with open(run / "train.log", "a", encoding="utf-8") as log:
        code = subprocess.call(train_command(args, name), stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
    print(f"{name}: exit {code} after {time.perf_counter() - started:.0f} s", flush=True)
    return code


def curve(run: Path) -> list[dict]:
    """The run's validation records, in step order (later records of a step win: resumes)."""
    path = run / "metrics.jsonl"
    if not path.is_file():
        return []
    by_step: dict[int, dict] = {}
    last_samples = {"3d": 0, "2d": 0}
    for line in path.read_text().splitlines():
        record = json.loads(line)
        if "samples" in record:
            last_samples = record["samples"]
        if any(key in record for key in SCORES):
            by_step[record["step"]] = {
                "step": record["step"], "cpu_s": record.get("train_cpu_seconds", 0.0),
                "wall_s": record.get("train_seconds", 0.0), "samples_3d": last_samples.get("3d", 0),
                "images_2d": last_samples.get("2d", 0), **{key: record.get(key) for key in SCORES}}
    return [by_step[step] for step in sorted(by_step)]


def hardware() -> dict:
    return {"machine": platform.machine(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version()}


def describe_data(folder: Path | None) -> dict | None:
    """Seed and split sizes of an ``odinseg synth`` folder (what the runs trained and validated on)."""
    if folder is None or not (folder / "splits").is_dir():
        return None
    synth = json.loads((folder / "synth.json").read_text()) if (folder / "synth.json").is_file() else {}
    splits = {path.stem: len(path.read_text().split()) for path in sorted((folder / "splits").glob("*.txt"))}
    return {"seed": synth.get("seed"), "height": synth.get("config", {}).get("height"),
            "width": synth.get("config", {}).get("width"), "frames": synth.get("config", {}).get("num_frames"),
            "scenes_per_split": splits}


def collect(args: argparse.Namespace, names: list[str]) -> dict:
    out = Path(args.out)
    start = curve(out / INIT_RUN)
    meta = {"command": " ".join(sys.argv[1:]), "config": str(Path(args.config).resolve().relative_to(ROOT)),
            "data": describe_data(args.data), "extra_data": describe_data(args.extra_data),
            "cpu_budget_s": args.cpu_budget, "val_every": args.val_every,
            "shared_overrides": [o.replace(f"{ROOT}/", "") for o in shared_overrides(args)],
            "hardware": hardware()}
    results: dict = {"_meta": meta}
    for name in names:
        points = curve(out / name)
        if points:
            results[name] = {"overrides": list(VARIANTS[name][0]), "about": VARIANTS[name][1],
                             "curve": start + points}
    return results


def table(results: dict) -> str:
    lines = ["| variant | steps | CPU min | 3D samples | 2D images | 3D AP50 | 3D mIoU | 2D AP50 |",
             "|---|---|---|---|---|---|---|---|"]
    budget = results.get("_meta", {}).get("cpu_budget_s", 0)
    curves = {name: entry["curve"] for name, entry in results.items() if not name.startswith("_")}
    rows = []
    if curves and next(iter(curves.values()))[0]["step"] == 0:  # every curve starts at --init
        rows.append(("start (--init)", next(iter(curves.values()))[0]))
    for name, points in curves.items():
        rows.append((name + (" (stopped)" if points[-1]["cpu_s"] < 0.95 * budget else ""), points[-1]))
    for name, last in rows:
        cells = [f"{100 * last[key]:.1f}" if isinstance(last.get(key), (int, float)) else "–"
                 for key in ("val/AP50", "val/mIoU", "val2d/AP50")]
        lines.append(f"| {name} | {last['step']} | {last['cpu_s'] / 60:.1f} | {last['samples_3d']} | "
                     f"{last['images_2d']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(results: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("val/AP50", "3D AP50", "samples_3d", "3D scene samples"),
              ("val/mIoU", "3D mIoU", "samples_3d", "3D scene samples"),
              ("val2d/AP50", "2D mask AP50", "images_2d", "2D images"))
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5))
    for name, entry in results.items():
        if name.startswith("_"):
            continue
        for column, (key, title, sample_key, sample_label) in enumerate(panels):
            points = [p for p in entry["curve"] if isinstance(p.get(key), (int, float))]
            axes[0][column].plot([p["cpu_s"] / 60 for p in points], [p[key] for p in points], marker="o",
                                 markersize=3, label=name)
            axes[1][column].plot([p[sample_key] for p in points], [p[key] for p in points], marker="o",
                                 markersize=3, label=name)
            axes[0][column].set_title(title)
            axes[0][column].set_xlabel("training CPU time (min, one thread)")
            axes[1][column].set_xlabel(sample_label)
    for row in axes:
        for axis in row:
            axis.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    meta = results.get("_meta", {})
    fig.suptitle(f"Held-out validation scenes, every run continuing the same weights for "
                 f"{meta.get('cpu_budget_s', 0) / 60:.0f} CPU-minutes", fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, help="odinseg synth folder with train and val splits")
    p.add_argument("--out", type=Path, required=True, help="folder of the runs")
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    p.add_argument("--extra-data", type=Path, help="variant more_scenes: more training rooms, same val split")
    p.add_argument("--init", type=Path, default=DEFAULT_INIT, help="starting weights (checkpoint folder)")
    p.add_argument("--variants", nargs="+", default=["base", "lr_3e-4", "lr_1e-3", "prob3d_0.6"],
                   choices=sorted(VARIANTS))
    p.add_argument("--cpu-budget", type=float, default=1200.0, help="training CPU seconds per variant")
    p.add_argument("--val-every", type=int, default=150)
    p.add_argument("--parallel", type=int, default=2)
    p.add_argument("--set", nargs="*", default=[], help="key=value overrides shared by every run")
    p.add_argument("--report", action="store_true", help="only collect the runs, write JSON and figure")
    p.add_argument("--json", type=Path, default=DEFAULT_JSON)
    p.add_argument("--figure", type=Path, default=DEFAULT_FIGURE)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    if args.cpu_budget <= 0 or args.val_every <= 0 or args.parallel <= 0:
        parser().error("--cpu-budget, --val-every and --parallel: expected positive numbers")
    if not args.report:
        if args.data is None or not (args.data / "splits" / "val.txt").is_file():
            parser().error(f"--data {args.data}: expected an odinseg synth folder with splits/val.txt")
        if not Path(args.init).exists():
            parser().error(f"--init {args.init}: no such checkpoint")
        if "more_scenes" in args.variants:
            if args.extra_data is None or not (args.extra_data / "splits" / "val.txt").is_file() or \
                    (args.extra_data / "splits" / "val.txt").read_text() != (args.data / "splits" / "val.txt").read_text():
                parser().error("more_scenes: expected --extra-data DIR, an odinseg synth folder with the same "
                               "splits/val.txt as --data")
        with ThreadPoolExecutor(max_workers=args.parallel) as pool:
            codes = list(pool.map(lambda name: run_one(args, name), [INIT_RUN, *args.variants]))
        if any(codes):
            print(f"some runs failed (exit codes {codes}); see OUT/<variant>/train.log", file=sys.stderr)
    results = collect(args, args.variants)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=1) + "\n")
    print(table(results))
    print(f"wrote {args.json} and {figure(results, args.figure)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

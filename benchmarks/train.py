"""Training benchmark: steps/s and peak memory of one ODIN training step (fwd + loss + bwd + AdamW).

    python benchmarks/train.py [--configs tiny r50] [--steps 3] [--device auto] [--json OUT]

Configurations (DESIGN.md sections 1 and 6):
  tiny: odin_tiny, batch 2 x 8 views of 120x160 frames cropped to 128x128 (the CPU preset);
  r50:  odin_r50, batch 1 x 25 views of 240x320 frames cropped to 256x256 (the paper's
        ScanNet step; goal: fits in 16 GB of GPU memory, the official code needs 30+).
Inputs are real training samples (augmentations, target restriction, segments) of a
synthetic room written by ``odinseg synth`` into a temporary folder; data loading is not
timed. Each configuration runs in its own process so that its peak memory is its own (CUDA:
``max_memory_allocated``; CPU: the process's peak RSS).

Baseline in the same run: the same network and optimiser on the same images in 2D mode
(ImageBatch: no depth, no 3D layers), so ``ratio`` is the cost of the 3D half.

Recipe benchmark (``--recipe``, the default when ``--configs`` is not given)::

    python benchmarks/train.py [--recipe configs/odin_tiny_synthetic.yaml ...] [--data DATA] \
        [--baseline 7572e75 | --baseline-root CHECKOUT] [--rounds 5] [--throughput-steps 10] [--json OUT]

For each recipe (default: both shipped stages, ``configs/odin_tiny_synthetic.yaml`` and
``configs/odin_tiny_synthetic_2d3d.yaml``): one training step (3D: 2 samples x 8 views; 2D, for
the joint recipe: 16 frames; 1 torch thread, deterministic algorithms as the training loop sets
them) against (a) its backbone's forward + backward on the same images and (b) the code of git
revision ``--baseline`` (checked out with ``git worktree`` into a temporary folder, or the
checkout ``--baseline-root``, imported in its own worker process); the joint recipe also gets
its expected step, P(3D) x 3D step + (1 - P(3D)) x 2D step. The workers stay alive and take
their steps interleaved (new, old, backbone, new, old, ...) so that load on a shared machine
hits both alike; medians of wall-clock and of process CPU time (immune to time slices lost to
other processes when single-threaded) are reported, with the load average. Then the samples
per second of the real training loop (``odinseg train``: data loader, optimiser and all) on
both cores: the baseline (1 process, 1 thread, as shipped), this code with 1 and 2 threads,
and two gloo DDP processes of 1 thread and half the batch (the same global batch).
DATA defaults to a few synthetic scenes written by ``odinseg synth`` into a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# the shipped model's two stages: 3D only, then joint 2D + 3D
RECIPES = ("odin_tiny_synthetic.yaml", "odin_tiny_synthetic_2d3d.yaml")

CONFIGS = {
    "tiny": {"preset": "odin_tiny", "height": 120, "width": 160, "crop": 128, "views": 8, "batch": 2},
    "r50": {"preset": "odin_r50", "height": 240, "width": 320, "crop": 256, "views": 25, "batch": 1},
}


def _peak_memory_gb(device) -> float:
    import torch

    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**30
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB (Linux)


def measure(name: str, data: str, steps: int, device_name: str) -> dict:
    """Time ``steps`` training steps of configuration ``name`` in this process."""
    import torch

    from odinseg.data.splits import list_scenes
    from odinseg.model.batch import ImageBatch
    from odinseg.train.criterion import SetCriterion
    from odinseg.train.data import SceneDataset, class_list, collate, instance_targets_2d
    from odinseg.train.distributed import SampleKey
    from odinseg.train.experiment import load_experiment
    from odinseg.train.loop import build_odin
    from odinseg.train.optim import build_optimizer

    spec = CONFIGS[name]
    device = torch.device("cuda" if device_name == "auto" and torch.cuda.is_available() else
                          "cpu" if device_name == "auto" else device_name)
    config = load_experiment(None, [f"preset={spec['preset']}", f"data.root={data}",
                                    f"data.num_frames={spec['views']}", f"augment.crop_size={spec['crop']}",
                                    "data.camera_drop_prob=0"])
    classes = class_list("scannet20")
    dataset = SceneDataset(list_scenes(data, "train"), classes, config.data, config.augment)
    samples = [[dataset[SampleKey(0, 100 * s + b, 0)] for b in range(spec["batch"])] for s in range(steps + 1)]
    batches = [collate(group) for group in samples]
    # baseline input: the same views as single images in 2D mode, with their per-frame masks
    images = [(ImageBatch(batch.inputs.rgb),
               [instance_targets_2d(sample.scene.instance[v], sample.scene.semantic[v], classes)
                for sample in group for v in range(sample.scene.num_views)])
              for batch, group in zip(batches, samples)]
    model, _ = build_odin(config, classes)
    model.to(device).train()
    optimizer = build_optimizer(model, config.optim)
    criterion = SetCriterion(config.loss, len(classes))
    autocast = (torch.autocast(device_type="cuda", dtype=torch.bfloat16) if device.type == "cuda"
                else torch.autocast(device_type="cpu", enabled=False))

    def step(inputs, targets, seeds) -> float:
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        started = time.perf_counter()
        with autocast:
            output = model(inputs)
            loss = criterion(output, targets, seeds).loss
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.01)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter() - started

    times_3d, times_2d = [], []
    for k, batch in enumerate(batches):
        batch = batch.to(device)
        seconds = step(batch.inputs, batch.targets, batch.seeds)
        if k > 0:  # the first step warms up
            times_3d.append(seconds)
    peak_3d = _peak_memory_gb(device)
    for k, (inputs, targets) in enumerate(images):
        seconds = step(inputs.to(device), [t.to(device) for t in targets], list(range(len(targets))))
        if k > 0:
            times_2d.append(seconds)
    median_3d = sorted(times_3d)[len(times_3d) // 2]
    median_2d = sorted(times_2d)[len(times_2d) // 2]
    return {
        "config": name, **spec, "device": str(device), "steps": steps,
        "step_seconds_3d": median_3d, "steps_per_s_3d": 1.0 / median_3d,
        "step_seconds_2d_baseline": median_2d, "ratio_3d_over_2d": median_3d / median_2d,
        "peak_memory_gb": peak_3d, "target_points": int(batches[0].inputs.points.shape[0]),
        "torch_threads": torch.get_num_threads(),
    }


# ---------------------------------------------------------------------------- recipe benchmark


def step_worker(code_root: str, config_path: str, data: str, batches: int) -> None:
    """Serve timed steps of the recipe with the ``odinseg`` found in ``code_root``.

    Reads commands from stdin, one per line: ``step MODE K`` (a training step on the MODE
    batch K mod ``batches``, MODE 3d or 2d) or ``backbone MODE K`` (the backbone's forward +
    backward on that batch's images); answers one JSON line each. The first line it prints
    describes the first 3D step (loss and gradient norm from the seeded initial weights, for the
    old-vs-new comparison) and the batches. 2D batches exist when the recipe trains 2D steps
    (``data.prob_3d`` < 1): ``data.batch_size_2d`` frames of the training scenes.
    """
    sys.path.insert(0, code_root)
    import contextlib
    import random

    import numpy as np
    import torch

    import odinseg
    from odinseg.data.splits import list_scenes
    from odinseg.train.criterion import SetCriterion
    from odinseg.train.data import ImageDataset, SceneDataset, class_list, collate
    from odinseg.train.distributed import SampleKey
    from odinseg.train.experiment import load_experiment
    from odinseg.train.loop import build_odin
    from odinseg.train.optim import build_optimizer

    if not odinseg.__file__.startswith(str(Path(code_root).resolve())):
        raise RuntimeError(f"imported {odinseg.__file__}, expected the package in {code_root}")
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True, warn_only=True)  # as the training loop does on CPU
    config = load_experiment(config_path, [f"data.root={data}", "data.camera_drop_prob=0"])
    classes = class_list(config.data.classes)
    folders = list_scenes(data, config.data.train_split)
    datasets = {"3d": (SceneDataset(folders, classes, config.data, config.augment), config.data.batch_size)}
    if config.data.prob_3d < 1:
        datasets["2d"] = (ImageDataset(folders, classes, config.data, config.augment), config.data.batch_size_2d)
    train_batches = {mode: [collate([dataset[SampleKey((k * size + b) % len(dataset), 1000 * k + b, 0)]
                                     for b in range(size)]) for k in range(batches)]
                     for mode, (dataset, size) in datasets.items()}
    torch.manual_seed(0)
    model, _ = build_odin(config, classes)
    model.train()
    optimizer = build_optimizer(model, config.optim)
    criterion = SetCriterion(config.loss, len(classes))
    fast_knn = getattr(__import__("odinseg.geometry", fromlist=["x"]), "fast_knn", None)
    knn_mode = (lambda: fast_knn(getattr(config.train, "fast_knn", True))) if fast_knn else contextlib.nullcontext

    def seed(k: int) -> None:
        random.seed(k)
        np.random.seed(k)
        torch.manual_seed(k)

    def train_step(mode: str, k: int) -> dict:
        batch = train_batches[mode][k % batches]
        seed(k)
        wall, cpu = time.perf_counter(), time.process_time()
        with knn_mode():
            output = model(batch.inputs)
            loss = criterion(output, batch.targets, batch.seeds).loss
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.optim.grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        return {"wall": time.perf_counter() - wall, "cpu": time.process_time() - cpu,
                "loss": float(loss.detach()), "grad_norm": float(grad_norm)}

    def backbone_step(mode: str, k: int) -> dict:
        x, _, _ = model._normalise(train_batches[mode][k % batches].inputs.rgb)
        wall, cpu = time.perf_counter(), time.process_time()
        features = model.backbone(x)
        sum(f.square().mean() for f in features.values()).backward()
        model.zero_grad(set_to_none=True)
        return {"wall": time.perf_counter() - wall, "cpu": time.process_time() - cpu}

    first = train_step("3d", 0)
    print(json.dumps({"first_step": first, "prob_3d": config.data.prob_3d,
                      "images": {mode: list(b[0].inputs.rgb.shape) for mode, b in train_batches.items()},
                      "target_points": int(train_batches["3d"][0].inputs.points.shape[0])}), flush=True)
    for line in sys.stdin:
        command, mode, k = line.split()
        result = train_step(mode, int(k)) if command == "step" else backbone_step(mode, int(k))
        print(json.dumps(result), flush=True)


class _Worker:
    """A step_worker subprocess for one code root."""

    def __init__(self, code_root: Path, config: str, data: str, batches: int) -> None:
        self.process = subprocess.Popen(
            [sys.executable, __file__, "--step-worker", str(code_root), config, data, str(batches)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=code_root,
            env={**os.environ, "OMP_NUM_THREADS": "1"})
        self.info = self._read()

    def _read(self) -> dict:
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"step worker exited with code {self.process.wait()}")
        return json.loads(line)

    def ask(self, command: str, mode: str, k: int) -> dict:
        self.process.stdin.write(f"{command} {mode} {k}\n")
        self.process.stdin.flush()
        return self._read()

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait()


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def _throughput(code_root: Path, config: str, data: str, steps: int, *, threads: int,
                processes: int, out: Path) -> dict:
    """Median samples/s of ``odinseg train`` over steps 3..steps, per modality (per-step log
    records; a 3D sample is one scene of 8 views, a 2D sample one frame)."""
    overrides = [f"train.max_steps={steps}", "train.validate=false", "train.checkpoint_every=0",
                 "train.log_every=1", "train.tensorboard=false", f"train.num_threads={threads}",
                 "data.camera_drop_prob=0"]
    if processes > 1:
        for key, batch in _recipe_batch_sizes(config).items():
            if batch % processes:
                raise ValueError(f"{key} {batch} does not split over {processes} processes")
            overrides.append(f"{key}={batch // processes}")
        launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone",
                    f"--nproc_per_node={processes}", "-m", "odinseg"]
    else:
        launcher = [sys.executable, "-m", "odinseg"]
    shutil.rmtree(out, ignore_errors=True)
    started = time.perf_counter()
    run = subprocess.run([*launcher, "train", "--config", config, "--data", data, "--out", str(out),
                          *overrides], cwd=code_root, capture_output=True, text=True,
                         env={**os.environ, "OMP_NUM_THREADS": str(threads)})
    if run.returncode != 0:
        tail = (run.stderr.strip().splitlines() or ["(no output)"])[-1]
        return {"error": tail}
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]
    rates = {mode: _median([r["samples_per_s"] for r in records
                            if "samples_per_s" in r and r["step"] > 2 and r.get("mode", "3d") == mode])
             for mode in ("3d", "2d")}
    return {"samples_per_s": rates, "wall_s": time.perf_counter() - started}


def _recipe_batch_sizes(config: str) -> dict[str, int]:
    sys.path.insert(0, str(REPO))
    from odinseg.train.experiment import load_experiment

    data = load_experiment(config).data
    sizes = {"data.batch_size": data.batch_size}
    if data.prob_3d < 1:
        sizes["data.batch_size_2d"] = data.batch_size_2d
    return sizes


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} / {five:.2f} / {fifteen:.2f} on {os.cpu_count()} CPUs"


def _one_thread(config: str, baseline: Path, data: str, args) -> dict:
    """Interleaved one-thread steps of this code and the baseline, and the backbone's forward +
    backward on the same images, per modality of the recipe; printed and returned."""
    workers = {"new": _Worker(REPO, config, data, args.batches), "old": _Worker(baseline, config, data, args.batches)}
    first = {name: w.info["first_step"] for name, w in workers.items()}
    info = workers["new"].info
    modes = list(info["images"])
    p3d = info["prob_3d"] if "2d" in modes else 1.0
    for mode, shape in info["images"].items():
        print(f"  {mode} step input: {shape[0]} images {shape[2]}x{shape[3]}"
              + (f", {info['target_points']} target points" if mode == "3d" else ""))
    print(f"  first 3D step from the same seed: loss new {first['new']['loss']:.6f} old "
          f"{first['old']['loss']:.6f}, grad norm new {first['new']['grad_norm']:.6f} old "
          f"{first['old']['grad_norm']:.6f}")
    times = {(name, mode): [] for mode in modes for name in ("new", "old", "backbone")}
    for k in range(1, args.rounds + 1):
        for mode in modes:
            times["new", mode].append(workers["new"].ask("step", mode, k))
            times["old", mode].append(workers["old"].ask("step", mode, k))
            times["backbone", mode].append(workers["new"].ask("backbone", mode, k))
    for worker in workers.values():
        worker.close()
    medians = {f"{name}_{mode}": {clock: _median([t[clock] for t in values]) for clock in ("wall", "cpu")}
               for (name, mode), values in times.items()}
    if "2d" in modes:  # the recipe's expected step: P(3D) of a 3D step, the rest 2D steps
        for name in ("new", "old", "backbone"):
            medians[f"{name}_expected"] = {clock: p3d * medians[f"{name}_3d"][clock]
                                           + (1 - p3d) * medians[f"{name}_2d"][clock] for clock in ("wall", "cpu")}
    print(f"  one thread, median of {args.rounds} interleaved rounds (wall s / process CPU s):")
    for key in [f"{name}_{mode}" for mode in (*modes, "expected") for name in ("new", "old", "backbone")
                if f"{name}_{mode}" in medians]:
        name, mode = key.split("_")
        label = {"new": "step, this code", "old": f"step, {args.baseline}",
                 "backbone": "backbone fwd+bwd, same images"}[name]
        label = f"{mode if mode != 'expected' else f'P(3D)={p3d} mix'} {label}"
        print(f"    {label:44s} {medians[key]['wall']:7.3f} / {medians[key]['cpu']:7.3f}")
    for mode in (*modes, "expected"):
        if f"new_{mode}" not in medians:
            continue
        for clock in ("wall", "cpu"):
            new, old, backbone = (medians[f"{name}_{mode}"][clock] for name in ("new", "old", "backbone"))
            print(f"    {mode} ({clock}): step / backbone {new / backbone:.2f}x (baseline "
                  f"{old / backbone:.2f}x); speed-up over baseline {old / new:.2f}x")
    return {"first_step": first, "prob_3d": p3d, "step_medians_s": medians, "rounds": args.rounds}


def _two_cores(config: str, baseline: Path, data: str, args, tmp: Path) -> dict:
    """samples/s of ``odinseg train`` on both cores: the baseline as shipped (1 process, 1
    thread), this code with 1 and 2 threads, and two gloo DDP processes of 1 thread each."""
    runs = [("baseline, 1 process x 1 thread", baseline, 1, 1), ("this code, 1 process x 1 thread", REPO, 1, 1),
            ("this code, 1 process x 2 threads", REPO, 2, 1),
            ("this code, 2 gloo DDP processes x 1 thread", REPO, 1, 2)]
    rates: dict[str, list[dict]] = {label: [] for label, *_ in runs}
    for _ in range(args.throughput_rounds):
        for label, root, threads, processes in runs:
            result = _throughput(root, config, data, args.throughput_steps, threads=threads,
                                 processes=processes, out=tmp / "run")
            if "error" in result:
                print(f"    {label}: failed: {result['error']}")
                continue
            rates[label].append(result["samples_per_s"])
            shown = ", ".join(f"{mode} {rate:.3f}" for mode, rate in result["samples_per_s"].items()
                              if rate == rate)
            print(f"    run: {label}: samples/s {shown} ({result['wall_s']:.0f} s wall; {_load()})", flush=True)
    medians = {label: {mode: _median([r[mode] for r in values if r[mode] == r[mode]]) for mode in ("3d", "2d")}
               for label, values in rates.items()}
    base = medians[runs[0][0]]
    print(f"  samples/s of `odinseg train` (median over steps 3..{args.throughput_steps}, median of "
          f"{args.throughput_rounds} rounds; 3D sample = one scene of 8 views, 2D sample = one frame):")
    for label, rate in medians.items():
        shown = "; ".join(f"{mode} {rate[mode]:6.3f} ({rate[mode] / base[mode]:.2f}x baseline)"
                          for mode in ("3d", "2d") if rate[mode] == rate[mode])
        print(f"    {label:44s} {shown}")
    return {"samples_per_s": medians, "samples_per_s_runs": rates}


def run_recipe(args) -> dict:
    """The recipe benchmark (module docstring); prints a report and returns it as a dict."""
    tmp = Path(tempfile.mkdtemp(prefix="odinseg_bench_"))
    baseline = Path(args.baseline_root).resolve() if args.baseline_root else tmp / "baseline"
    try:
        data = args.data
        if data is None:
            data = str(tmp / "data")
            subprocess.run([sys.executable, "-m", "odinseg", "synth", "--out", data, "--scenes", "4", "--seed", "5",
                            "--height", "120", "--width", "160", "--no-progress"], check=True,
                           capture_output=True, cwd=REPO)
        data = str(Path(data).resolve())
        if not args.baseline_root:
            subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(baseline), args.baseline],
                           check=True, capture_output=True)
        report: dict = {"baseline": args.baseline, "load_before": _load(), "platform": platform.platform(),
                        "recipes": {}}
        print(f"data {data}; baseline {args.baseline} ({baseline}); {report['load_before']}", flush=True)
        for recipe in args.recipe:
            config = str(Path(recipe).resolve())
            print(f"recipe {recipe}:", flush=True)
            result = _one_thread(config, baseline, data, args)
            if args.throughput_steps > 0:
                result.update(_two_cores(config, baseline, data, args, tmp))
            report["recipes"][recipe] = result
        report["load_after"] = _load()
        print(report["load_after"])
        return report
    finally:
        if not args.baseline_root:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(baseline)],
                           capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", nargs="+", default=None, choices=sorted(CONFIGS),
                        help="the 3D-vs-2D-mode / peak-memory benchmark of these configurations")
    parser.add_argument("--steps", type=int, default=3, help="timed steps after one warm-up step")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--recipe", nargs="+", default=[str(REPO / "configs" / name) for name in RECIPES],
                        help="training configs of the recipe benchmark (default: the shipped recipes)")
    parser.add_argument("--data", default=None, help="recipe benchmark data (default: synthetic scenes)")
    parser.add_argument("--baseline", default="7572e75", help="git revision to compare against")
    parser.add_argument("--baseline-root", default=None,
                        help="an existing checkout of --baseline (default: a temporary git worktree)")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved timed steps per code version")
    parser.add_argument("--batches", type=int, default=3, help="distinct batches the steps cycle over")
    parser.add_argument("--throughput-steps", type=int, default=10,
                        help="steps per `odinseg train` run of the two-core comparison (0: skip it)")
    parser.add_argument("--throughput-rounds", type=int, default=1)
    parser.add_argument("--json", default=None, help="write the results here")
    parser.add_argument("--worker", nargs=2, metavar=("CONFIG", "DATA"), help=argparse.SUPPRESS)
    parser.add_argument("--step-worker", nargs=4, metavar=("ROOT", "CONFIG", "DATA", "BATCHES"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(measure(args.worker[0], args.worker[1], args.steps, args.device)))
        return
    if args.step_worker:
        root, config, data, batches = args.step_worker
        step_worker(root, config, data, int(batches))
        return
    if args.configs is None:
        report = run_recipe(args)
        if args.json:
            Path(args.json).write_text(json.dumps(report, indent=1))
        return

    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.configs:
            spec = CONFIGS[name]
            data = Path(tmp) / name
            subprocess.run([sys.executable, "-m", "odinseg", "synth", "--out", str(data), "--scenes", "1",
                            "--seed", "0", "--frames", str(spec["views"] + 5), "--height", str(spec["height"]),
                            "--width", str(spec["width"]), "--room-size", "4", "5", "--val-fraction", "0",
                            "--no-progress"], check=True, capture_output=True)
            worker = subprocess.run([sys.executable, __file__, "--worker", name, str(data), "--steps",
                                     str(args.steps), "--device", args.device],
                                    capture_output=True, text=True)
            if worker.returncode != 0:
                results.append({"config": name, "error": worker.stderr.strip().splitlines()[-1]})
                print(f"{name}: failed: {results[-1]['error']}")
                continue
            result = json.loads(worker.stdout.strip().splitlines()[-1])
            results.append(result)
            print(f"{name} ({result['device']}, batch {spec['batch']} x {spec['views']} views "
                  f"{spec['crop']}x{spec['crop']}): {result['step_seconds_3d']:.2f} s/step "
                  f"({result['steps_per_s_3d']:.3f} steps/s), 2D-mode baseline "
                  f"{result['step_seconds_2d_baseline']:.2f} s/step, ratio {result['ratio_3d_over_2d']:.2f}x, "
                  f"peak memory {result['peak_memory_gb']:.2f} GB")
    if args.json:
        Path(args.json).write_text(json.dumps({"platform": platform.platform(), "results": results}, indent=1))


if __name__ == "__main__":
    main()

"""Evaluation benchmark: ScanNet instance AP over 300 scenes x 100 predictions x 150k vertices.

    python benchmarks/evaluation.py [--scenes 300] [--points 150000] [--preds 100] [--json OUT]

The scenes are generated in memory, one at a time (all of them at once would be 4.5 GB of
masks), with a fixed seed: the vertices are cut at random into 50 contiguous runs (10% void,
10% wall/floor, the rest instances of the 18 ScanNet classes); 50 predictions per scene are
GT runs with their ends moved by up to 10% of the run length (so IoUs span 0.25..1), 50 are
random ranges of 100-5000 vertices; labels mostly the run's class, scores uniform. Only
``InstanceEvaluator.add`` (all per-scene work) and ``result()`` are timed, not the generation.

Baseline in the same run: the ``"reference"`` backend, which counts intersections as the
official script does (one vertex pass per prediction and GT instance), on the first
``--reference-scenes`` scenes, extrapolated linearly to all scenes (its cost is the same for
every scene of this size); its statistics are checked equal to the fast ones. Also timed:
semantic IoU over the same number of scenes, and reading submission mask files (150k lines)
with odinseg's reader against the script's reader (``splitlines`` -> ``np.array``).
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from odinseg.evaluation.benchmarks import scannet_benchmark
from odinseg.evaluation.instance import InstanceEvaluator, scene_statistics
from odinseg.evaluation.scannet_format import read_int_file, write_int_file
from odinseg.evaluation.semantic import SemanticEvaluator


def synthetic_scene(rng: np.random.Generator, num_points: int, num_preds: int, instance_ids):
    """``gt [M]``, ``masks bool [K, M]``, ``label_ids [K]``, ``scores [K]`` as described above."""
    cuts = np.sort(rng.choice(np.arange(1, num_points), 49, replace=False))
    starts, ends = np.r_[0, cuts], np.r_[cuts, num_points]
    kinds = rng.random(50)
    classes = np.where(kinds < 0.1, 0, np.where(kinds < 0.2, rng.integers(1, 3, 50),
                                                np.array(instance_ids)[rng.integers(0, len(instance_ids), 50)]))
    gt = np.repeat(np.where(classes > 0, classes * 1000 + np.arange(1, 51), 0), ends - starts)  # [M]
    masks = np.zeros((num_preds, num_points), dtype=bool)
    labels = np.array(instance_ids)[rng.integers(0, len(instance_ids), num_preds)]
    for k in range(num_preds):
        if k % 2 == 0:
            run = int(rng.integers(50))
            slack = max(1, (ends[run] - starts[run]) // 10)
            a = max(0, starts[run] + int(rng.integers(-slack, slack + 1)))
            b = min(num_points, ends[run] + int(rng.integers(-slack, slack + 1)))
            if classes[run] > 2 and rng.random() < 0.8:
                labels[k] = classes[run]
        else:
            a = int(rng.integers(num_points - 100))
            b = min(num_points, a + int(rng.integers(100, 5000)))
        masks[k, a:b] = True
    return gt, masks, labels, rng.random(num_preds)


def bench_instances(args) -> dict:
    benchmark = scannet_benchmark()
    instance_ids = benchmark.classes.instance_ids
    rng = np.random.default_rng(0)
    evaluator = InstanceEvaluator(benchmark)
    generate_s = add_s = add_cpu_s = 0.0
    reference_s, checked = 0.0, 0
    for s in range(args.scenes):
        start = time.perf_counter()
        gt, masks, labels, scores = synthetic_scene(rng, args.points, args.preds, instance_ids)
        generate_s += time.perf_counter() - start
        start, cpu = time.perf_counter(), time.process_time()
        evaluator.add(f"scene{s:04d}", gt, masks, labels, scores)
        add_s += time.perf_counter() - start
        add_cpu_s += time.process_time() - cpu
        if s < args.reference_scenes:
            fast = scene_statistics(gt, masks, labels, scores, benchmark)
            start = time.perf_counter()
            slow = scene_statistics(gt, masks, labels, scores, benchmark, backend="reference")
            reference_s += time.perf_counter() - start
            assert all(np.array_equal(getattr(fast, f), getattr(slow, f)) for f in fast.__dataclass_fields__)
            checked += 1
    start, cpu = time.perf_counter(), time.process_time()
    result = evaluator.result()
    result_s = time.perf_counter() - start
    total_s, total_cpu_s = add_s + result_s, add_cpu_s + time.process_time() - cpu
    reference_total_s = reference_s / max(checked, 1) * args.scenes + result_s
    return {"scenes": args.scenes, "points": args.points, "preds": args.preds,
            "generate_s": generate_s, "add_s": add_s, "result_s": result_s, "total_s": total_s,
            "total_cpu_s": total_cpu_s,
            "reference_scenes": checked, "reference_extrapolated_s": reference_total_s,
            "speedup_vs_reference": reference_total_s / total_s,
            "all_ap": result["all_ap"], "all_ap_50%": result["all_ap_50%"], "all_ap_25%": result["all_ap_25%"]}


def bench_semantic(args) -> dict:
    benchmark = scannet_benchmark()
    rng = np.random.default_rng(1)
    evaluator = SemanticEvaluator(benchmark)
    total = 0.0
    for s in range(args.scenes):
        gt = rng.integers(0, 41, args.points)
        pred = np.where(rng.random(args.points) < 0.7, gt, rng.integers(0, 41, args.points))
        start = time.perf_counter()
        evaluator.add(f"scene{s:04d}", gt, pred)
        total += time.perf_counter() - start
    return {"scenes": args.scenes, "points": args.points, "total_s": total, "miou": evaluator.result()["miou"]}


def bench_mask_files(args) -> dict:
    rng = np.random.default_rng(2)
    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        for k in range(args.mask_files):
            paths.append(write_int_file(Path(tmp) / f"mask_{k}.txt", rng.random(args.points) < 0.05))
        start = time.perf_counter()
        ours = [read_int_file(p, num_lines=args.points) for p in paths]
        ours_s = time.perf_counter() - start
        start = time.perf_counter()
        script = [np.array(p.read_text().splitlines(), dtype=np.int64) for p in paths]
        script_s = time.perf_counter() - start
    assert all(np.array_equal(a, b) for a, b in zip(ours, script))
    return {"files": args.mask_files, "lines_per_file": args.points, "ours_ms_per_file": ours_s / len(paths) * 1e3,
            "script_reader_ms_per_file": script_s / len(paths) * 1e3, "speedup": script_s / ours_s}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=300)
    parser.add_argument("--points", type=int, default=150_000)
    parser.add_argument("--preds", type=int, default=100)
    parser.add_argument("--reference-scenes", type=int, default=3)
    parser.add_argument("--mask-files", type=int, default=100)
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args(argv)

    instance = bench_instances(args)
    print(f"instance AP, {instance['scenes']} scenes x {instance['preds']} predictions x "
          f"{instance['points']} vertices (generation {instance['generate_s']:.1f} s, not counted)")
    print(f"  odinseg (fast)       {instance['total_s']:8.2f} s   ({instance['total_cpu_s']:.2f} s CPU; per scene "
          f"{instance['add_s'] / instance['scenes'] * 1e3:.1f} ms, final AP {instance['result_s']:.2f} s)")
    print(f"  reference counting   {instance['reference_extrapolated_s']:8.2f} s   (measured on "
          f"{instance['reference_scenes']} scenes, extrapolated; identical statistics)")
    print(f"  speedup              {instance['speedup_vs_reference']:8.1f} x")
    print(f"  AP {instance['all_ap']:.4f}  AP50 {instance['all_ap_50%']:.4f}  AP25 {instance['all_ap_25%']:.4f}")
    semantic = bench_semantic(args)
    print(f"semantic IoU, {semantic['scenes']} scenes x {semantic['points']} vertices: {semantic['total_s']:.2f} s")
    files = bench_mask_files(args)
    print(f"mask files ({files['lines_per_file']} lines): {files['ours_ms_per_file']:.2f} ms/file vs the script's "
          f"reader {files['script_reader_ms_per_file']:.2f} ms/file ({files['speedup']:.1f} x)")
    if args.json:
        results = {"machine": platform.processor() or platform.machine(), "instance": instance,
                   "semantic": semantic, "mask_files": files}
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

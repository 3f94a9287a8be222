"""Model benchmark: ODIN forward time and peak memory on CPU, 3D mode vs 2D-only mode.

    python benchmarks/model.py [--presets odin_tiny,odin_r50] [--views 5,25,90]
                               [--r50-views 5,25] [--height 240 --width 320] [--json OUT]
    python benchmarks/model.py --backbone-ratio [--preset odin_r50] [--ratio-views 25]
                               [--against DIR] [--bf16] [--rounds 2] [--json OUT]

For each preset (random weights, eval mode, no_grad, ``--threads`` torch threads) and each
view count V: one posed RGB-D sequence of V views at H x W of a 6 x 5 x 3 m box room
(cameras on a loop, depth by ray casting; ``benchmarks/geometry.py``'s room), no mesh
(targets = the 2 cm sensor voxels). Timed: the full 3D forward, and the same model in 2D
mode on the same V images (``mode="2d"``, every 3D layer skipped). Goals: 3D / 2D <= 1.6 at
25 views; time linear in V (t(V) / t(25) against V / 25). Each view count runs in two fresh
processes (3D first, 2D first) after an untimed 2-view warm-up; in each, after the first
forward 3D and 2D alternate (``--rounds``) so both modes see the same load, and the minimum
time is reported. Peak memory (the first forward of a process) = peak RSS minus RSS before
it (VmHWM, reset through /proc/self/clear_refs; Linux only, else null). Parameter counts
per component are listed for odin_tiny, odin_r50 and odin_swin_b. On shared cores use
``--threads 1``: a second thread waiting for a busy core makes small ops many times slower.

``--backbone-ratio``: the model against its own backbone, in one fresh process per code
checkout (this one, then ``--against DIR``, e.g. a worktree of the commit before a change:
``git worktree add /tmp/base HEAD~1``), one thread: the backbone alone (``model.backbone``
on the normalised images), the 3D forward and the 2D forward of the same V views (default 25
at 240x320, random weights), ``--rounds`` interleaved rounds after a 2-view warm-up, minimum
process CPU time of each (steadier than wall time on shared cores; wall time is reported
too). Prints forward / backbone for each checkout and ours against DIR's. ``--bf16`` adds our
3D forward under ``torch.autocast("cpu", dtype=torch.bfloat16)`` (the pixel decoder stays
fp32), with how far its final logits are from fp32's: a measurement, not a default.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import multiprocessing
import os
import platform
import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent


def _geometry_bench():
    """benchmarks/geometry.py (its room generator and RSS measurement are reused)."""
    spec = importlib.util.spec_from_file_location("odinseg_bench_geometry", _HERE / "geometry.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _config(preset: str):
    from odinseg.model.presets import build_preset

    return build_preset(preset)


def _batch(views: int, height: int, width: int, seed: int = 0):
    import torch

    from odinseg.model.batch import SceneBatch

    depth, intrinsics, poses = _geometry_bench()._room_views(views, height, width)
    gen = torch.Generator().manual_seed(seed)
    rgb = torch.randint(0, 256, (views, 3, height, width), dtype=torch.uint8, generator=gen)
    return SceneBatch(rgb, depth, intrinsics, poses, torch.tensor([0, views]))


def _forward_job(job: dict) -> dict:
    """Timed forwards in a fresh process (job: preset, views, first, height, width, threads,
    rounds). The ``first`` mode's first forward gives its peak memory; then ``rounds`` times
    3D and 2D alternate, so both modes see the same load on the shared cores."""
    import torch

    torch.set_num_threads(job["threads"])
    from odinseg.model.odin import ODIN

    torch.manual_seed(0)
    model = ODIN(_config(job["preset"])).eval()
    measured = _geometry_bench()._measured
    other = "2d" if job["first"] == "3d" else "3d"
    times: dict[str, list[float]] = {"3d": [], "2d": []}
    with torch.no_grad():
        warm = _batch(2, job["height"], job["width"], seed=1)
        model(warm, mode="3d"), model(warm, mode="2d")
        batch = _batch(job["views"], job["height"], job["width"])
        out, seconds, extra = measured(lambda: model(batch, mode=job["first"]))
        times[job["first"]].append(seconds)
        for _ in range(job["rounds"]):
            for mode in (other, job["first"]):
                times[mode].append(measured(lambda mode=mode: model(batch, mode=mode))[1])
    tokens = out.mask_logits[0].shape[-1] if out.is_3d else None
    return {**job, "times": times, "peak_extra_mib": extra, "target_tokens": tokens}


def _run(job: dict) -> dict:
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(_forward_job, (job,))


def _ratio_job(preset: str, views: int, height: int, width: int, rounds: int, bf16: bool = False) -> dict:
    """Backbone alone, 3D and 2D forward of one model on the same views, interleaved; the
    minimum process CPU and wall seconds of each over ``rounds``. ``bf16``: also the 3D
    forward under CPU autocast to bfloat16, and how far its final outputs are from fp32's."""
    import time

    import torch

    torch.set_num_threads(1)
    from odinseg.model.odin import ODIN

    torch.manual_seed(0)
    model = ODIN(_config(preset)).eval()
    runs = {"backbone": lambda b: model.backbone(model._normalise(b.rgb)[0]),
            "3d": lambda b: model(b, mode="3d"), "2d": lambda b: model(b, mode="2d")}
    if bf16:
        def bf16_forward(b):
            with torch.autocast("cpu", dtype=torch.bfloat16):
                return model(b, mode="3d")

        runs["3d bf16"] = bf16_forward
    cpu: dict[str, list[float]] = {name: [] for name in runs}
    wall: dict[str, list[float]] = {name: [] for name in runs}
    with torch.no_grad():
        warm = _batch(2, height, width, seed=1)
        for run in runs.values():
            run(warm)
        batch = _batch(views, height, width)
        for _ in range(rounds):
            for name, run in runs.items():
                start_cpu, start_wall = time.process_time(), time.perf_counter()
                run(batch)
                cpu[name].append(time.process_time() - start_cpu)
                wall[name].append(time.perf_counter() - start_wall)
        deviation = None
        if bf16:
            exact, low = runs["3d"](batch), runs["3d bf16"](batch)
            masks, masks_bf16 = exact.mask_logits[0][-1], low.mask_logits[0][-1].float()
            deviation = {
                "class_logits_max_abs": float((low.class_logits[-1].float() - exact.class_logits[-1]).abs().max()),
                "class_logits_max": float(exact.class_logits[-1].abs().max()),
                "mask_logits_max_abs": float((masks_bf16 - masks).abs().max()),
                "mask_logits_max": float(masks.abs().max()),
                "mask_sign_flips": float(((masks_bf16 > 0) != (masks > 0)).float().mean()),
            }
    return {"cpu_s": {k: min(v) for k, v in cpu.items()}, "wall_s": {k: min(v) for k, v in wall.items()},
            "all_cpu_s": cpu, "torch": torch.__version__, "bf16_deviation": deviation}


def _ratio_child(code_root: Path, preset: str, views: int, height: int, width: int, rounds: int,
                 bf16: bool = False) -> dict:
    """``_ratio_job`` in a fresh process that imports odinseg from ``code_root``."""
    import subprocess

    code = ("import importlib.util, json, sys; "
            f"sys.path.insert(0, {str(code_root)!r}); "
            f"spec = importlib.util.spec_from_file_location('odinseg_bench_model', {str(Path(__file__).resolve())!r}); "
            "bench = importlib.util.module_from_spec(spec); spec.loader.exec_module(bench); "
            f"print(json.dumps(bench._ratio_job({preset!r}, {views}, {height}, {width}, {rounds}, {bf16})))")
    env = {**os.environ, "PYTHONPATH": str(code_root), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    if done.returncode:
        raise SystemExit(f"benchmark child ({code_root}) failed: {done.stderr.strip().splitlines()[-1]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def backbone_ratio(args: argparse.Namespace) -> dict:
    """Forward against backbone for this checkout and, with ``--against``, another one."""
    roots = {"ours": _HERE.parent}
    if args.against:
        roots[f"against {args.against}"] = Path(args.against).resolve()
    load_start = os.getloadavg()
    rows = {name: _ratio_child(root, args.preset, args.ratio_views, args.height, args.width, args.rounds,
                               args.bf16 and name == "ours")
            for name, root in roots.items()}
    load_end = os.getloadavg()
    print(f"{args.preset}, {args.ratio_views} views at {args.height}x{args.width}, 1 thread, minimum process CPU "
          f"seconds of {args.rounds} rounds (wall in brackets); load average {load_start[0]:.1f} -> {load_end[0]:.1f}")
    print(f"{'code':32s} {'backbone':>14s} {'3D forward':>14s} {'3D/backbone':>12s} {'2D forward':>14s} "
          f"{'2D/backbone':>12s}")
    for name, row in rows.items():
        cpu, wall = row["cpu_s"], row["wall_s"]
        row["ratio_3d"], row["ratio_2d"] = cpu["3d"] / cpu["backbone"], cpu["2d"] / cpu["backbone"]
        print(f"{name:32s} {cpu['backbone']:6.2f} ({wall['backbone']:5.1f}) {cpu['3d']:6.2f} ({wall['3d']:5.1f}) "
              f"{row['ratio_3d']:11.2f}x {cpu['2d']:6.2f} ({wall['2d']:5.1f}) {row['ratio_2d']:11.2f}x")
    print("goal: 3D forward <= 3x its backbone")
    deviation = rows["ours"]["bf16_deviation"]
    if deviation:
        cpu = rows["ours"]["cpu_s"]
        print(f"ours, 3D forward under CPU autocast bf16 (not a default; it changes results): "
              f"{cpu['3d bf16']:.2f} s, {cpu['3d bf16'] / cpu['backbone']:.2f}x the fp32 backbone; final class "
              f"logits off by up to {deviation['class_logits_max_abs']:.3f} (largest {deviation['class_logits_max']:.2f}), "
              f"mask logits by {deviation['mask_logits_max_abs']:.3f} (largest {deviation['mask_logits_max']:.2f}), "
              f"{100 * deviation['mask_sign_flips']:.2f}% of mask signs flipped")
    if args.against:
        ours, base = rows["ours"]["cpu_s"], rows[f"against {args.against}"]["cpu_s"]
        print(f"ours against {args.against}: backbone x{base['backbone'] / ours['backbone']:.2f}, "
              f"3D forward x{base['3d'] / ours['3d']:.2f}, 2D forward x{base['2d'] / ours['2d']:.2f} faster; "
              f"our 3D forward / their backbone {ours['3d'] / base['backbone']:.2f}x")
    return {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "threads": 1,
                        "load_average": load_start, "load_average_end": load_end},
            "preset": args.preset, "views": args.ratio_views, "input": {"height": args.height, "width": args.width},
            "rounds": args.rounds, "runs": rows}


def parameter_counts(preset: str) -> dict[str, int]:
    import torch

    from odinseg.model.odin import ODIN

    with torch.device("meta"):  # shapes only: no memory, no initialisation cost
        model = ODIN(_config(preset))
    counts = {name: sum(p.numel() for p in child.parameters()) for name, child in model.named_children()}
    counts["total"] = sum(p.numel() for p in model.parameters())
    return counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", default="odin_tiny,odin_r50")
    parser.add_argument("--views", default="5,25,90", help="view counts for odin_tiny (and others)")
    parser.add_argument("--r50-views", default="5,25", help="view counts for odin_r50 / odin_swin_b "
                        "(90 views of R50 take minutes on 2 shared cores)")
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=1, help="extra 3D/2D forward pairs per process; "
                        "the minimum time over both processes is reported (the cores are shared)")
    parser.add_argument("--json", default=None, help="write the results here")
    parser.add_argument("--backbone-ratio", action="store_true",
                        help="only time the forward against the backbone alone (see the module docstring)")
    parser.add_argument("--preset", default="odin_r50", help="the --backbone-ratio model")
    parser.add_argument("--ratio-views", type=int, default=25, help="views of the --backbone-ratio run")
    parser.add_argument("--against", default=None, metavar="DIR",
                        help="--backbone-ratio: also time the odinseg package of DIR (a checkout of an earlier commit)")
    parser.add_argument("--bf16", action="store_true",
                        help="--backbone-ratio: also time our 3D forward under CPU autocast to bfloat16")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(_HERE.parent))
    if args.backbone_ratio:
        results = backbone_ratio(args)
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
            print(f"wrote {args.json}")
        return 0

    results: dict = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "threads": args.threads,
                    "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None},
        "input": {"height": args.height, "width": args.width},
        "parameters": {p: parameter_counts(p) for p in ("odin_tiny", "odin_r50", "odin_swin_b")},
        "runs": [], "summary": {},
    }
    print("parameters per component (millions)")
    for preset, counts in results["parameters"].items():
        print(f"  {preset:12s} " + "  ".join(f"{k} {v / 1e6:.2f}" for k, v in counts.items()))

    print(f"\nforward, {args.height}x{args.width}, {args.threads} threads (seconds, peak extra MiB)")
    for preset in args.presets.split(","):
        view_counts = [int(v) for v in (args.views if preset == "odin_tiny" else args.r50_views).split(",")]
        rows = {}
        for views in view_counts:
            runs = {first: _run({"preset": preset, "views": views, "first": first, "height": args.height,
                                 "width": args.width, "threads": args.threads, "rounds": args.rounds})
                    for first in ("3d", "2d")}
            for mode in ("3d", "2d"):
                all_times = runs["3d"]["times"][mode] + runs["2d"]["times"][mode]
                row = {"preset": preset, "views": views, "mode": mode, "seconds": min(all_times),
                       "all_seconds": all_times, "peak_extra_mib": runs[mode]["peak_extra_mib"],
                       "target_tokens": runs["3d"]["target_tokens"] if mode == "3d" else None}
                rows[(views, mode)] = row
                results["runs"].append(row)
                mib = row["peak_extra_mib"]
                print(f"  {preset:10s} V={views:3d} {mode}: {row['seconds']:8.2f} s  "
                      f"{'-' if mib is None else f'{mib:8.0f}'} MiB"
                      + (f"  ({row['target_tokens']} target tokens)" if mode == "3d" else ""), flush=True)
        summary = {}
        base_views = 25 if 25 in view_counts else view_counts[len(view_counts) // 2]
        for views in view_counts:
            t3, t2 = rows[(views, "3d")]["seconds"], rows[(views, "2d")]["seconds"]
            summary[f"ratio_3d_over_2d_at_{views}"] = t3 / t2
            summary[f"time_3d_{views}_over_{base_views}"] = t3 / rows[(base_views, "3d")]["seconds"]
            summary[f"views_{views}_over_{base_views}"] = views / base_views
        results["summary"][preset] = summary
        print(f"  {preset}: 3D/2D " + ", ".join(f"V={v}: {summary[f'ratio_3d_over_2d_at_{v}']:.2f}x"
                                                 for v in view_counts)
              + " (goal <= 1.6 at 25); 3D time vs views: "
              + ", ".join(f"V={v}: {summary[f'time_3d_{v}_over_{base_views}']:.2f} "
                          f"(linear {summary[f'views_{v}_over_{base_views}']:.2f})" for v in view_counts))
    results["machine"]["load_average_end"] = os.getloadavg() if hasattr(os, "getloadavg") else None
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Inference benchmark: memory and time against the number of frames, streaming map vs one pass.

    python benchmarks/inference.py [--scan new-area|loop] [--frames 60 240 480] [--model shipped|random]
                                   [--baseline 60] [--interleaved] [--size 240 320] [--against DIR]
                                   [--json OUT]

Frames: an analytic box room, depth by exact ray casting, random colours.

- ``--scan new-area`` (default): an 8 x 6 x 2.6 m room seen by a camera that walks one
  480-frame loop round its centre looking out at the walls and floor, so every stretch of
  frames maps area no earlier frame saw (the 60 / 240 / 480-frame maps hold about 1/8, 1/2
  and all of the room).
- ``--scan loop``: a 5 x 4 m room, a 120-frame loop walked round and round with a small
  height bob: the map stops growing after the first loop while the frames keep coming.

Model: ``--model shipped`` (default; the shipped checkpoint with its inference.yaml) or a
randomly initialised ``odin_tiny`` (weights change neither memory nor time).

- ours: one process feeds the frames one at a time to ``StreamingSegmenter`` and prints, at
  each ``--frames`` checkpoint, peak resident memory (VmHWM, which covers torch's
  allocations; tracemalloc would only see Python objects), current RSS, the stream's own
  tensors (``state_bytes``), map points and instances, keyframes, passes, cumulative wall and
  CPU time (the process's; steadier than wall time on shared cores), keyframes per second
  of each, and the per-frame latency of ``add_frame`` (median, 95th percentile, max; a
  frame that triggers a model pass pays for it).
- ``--against DIR``: the same stream run again with the odinseg package of DIR (e.g. a
  worktree of the commit before a change: ``git worktree add /tmp/base HEAD~1``), in its own
  process, for a before/after table from one run on one machine.
- one pass: ``Segmenter.segment_scene`` with every view in one model pass
  (``views_per_pass = V``, what the official code does and what runs out of memory on long
  scans), each V in a fresh process (the scene held in memory, as that path needs).
- interleaved (``--interleaved``): the multi-pass default (30 views per pass) at the largest
  baseline V.

Cost: a few minutes per stream on two cores (measured figures and load:
docs/outputs.md#long-scans-and-streaming).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

SCANS = {  # room size (m), frames per loop, loop radii (m), eye height (m), height bob (m)
    "loop": ((5.0, 4.0, 2.6), 120, (1.2, 0.9), 1.5, 0.05),
    "new-area": ((8.0, 6.0, 2.6), 480, (2.4, 1.6), 1.5, 0.0),
}


def _status_kb(key: str) -> int:
    return next(int(line.split()[1]) for line in Path("/proc/self/status").read_text().splitlines()
                if line.startswith(key + ":"))


def room_frames(num_frames: int, height: int, width: int, scan: str = "loop"):
    """Yields (rgb [3,H,W] uint8, depth [H,W] float32, K [3,3], cam_to_world [4,4]) numpy."""
    import numpy as np

    from odinseg.data.synthetic import scannet_intrinsics

    size, frames_per_loop, (rx, ry), eye_height, bob = SCANS[scan]
    room = np.array([[0.0, 0.0, 0.0], size])
    centre = room[1, :2] / 2
    K = scannet_intrinsics(height, width)
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((height, width))], -1)
    rng = np.random.default_rng(0)
    for i in range(num_frames):
        angle = 2 * math.pi * i / frames_per_loop
        eye = np.array([centre[0] + rx * math.cos(angle), centre[1] + ry * math.sin(angle),
                        eye_height + bob * math.sin(7 * angle + i // frames_per_loop)])
        forward = np.array([math.cos(angle + 1.9), math.sin(angle + 1.9), -0.35])
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        pose = np.eye(4)
        pose[:3, :3] = np.stack([right, np.cross(forward, right), forward], 1)
        pose[:3, 3] = eye
        d = rays @ pose[:3, :3].T
        with np.errstate(divide="ignore"):
            t = np.where(np.abs(d) > 1e-12, (np.where(d > 0, room[1], room[0]) - eye) / d, np.inf)
        depth = (t.min(-1) + rng.normal(0, 0.002, (height, width))).astype(np.float32)
        rgb = rng.integers(0, 256, (3, height, width), dtype=np.uint8)
        yield rgb, depth, K.astype(np.float32), pose.astype(np.float32)


def _segmenter(views_per_pass: int = 30, model: str = "random"):
    import torch

    torch.manual_seed(0)
    torch.set_num_threads(int(os.environ.get("ODINSEG_BENCH_THREADS", "2")))
    if model == "shipped":
        from odinseg.inference.api import load_model

        return load_model(views_per_pass=views_per_pass)
    from odinseg.data.classes import scannet20
    from odinseg.inference.api import Segmenter, SegmenterConfig
    from odinseg.model.odin import ODIN
    from odinseg.model.presets import odin_tiny

    return Segmenter(ODIN(odin_tiny()), scannet20(),
                     config=SegmenterConfig(views_per_pass=views_per_pass, short_edge=None))


def measure_stream(checkpoints: list[int], height: int, width: int, scan: str = "loop",
                   model: str = "random") -> list[dict]:
    """In a child process: stream max(checkpoints) frames, one row per checkpoint."""
    import numpy as np

    from odinseg.inference.streaming import StreamingSegmenter

    stream = StreamingSegmenter(_segmenter(model=model))
    rows = []
    seconds = cpu_seconds = 0.0  # in the stream only, not in rendering the frames
    latencies = []
    wanted = sorted(set(checkpoints))
    for i, frame in enumerate(room_frames(wanted[-1], height, width, scan)):
        start, cpu_start = time.perf_counter(), time.process_time()
        stream.add_frame(*frame, frame_id=i)
        if i + 1 in wanted:
            result = stream.instances()
        latencies.append(time.perf_counter() - start)
        seconds += latencies[-1]
        cpu_seconds += time.process_time() - cpu_start
        if i + 1 in wanted:
            ms = np.array(latencies) * 1000
            rows.append({"frames": i + 1, "seconds": seconds, "cpu_seconds": cpu_seconds,
                         "peak_mb": _status_kb("VmHWM") / 1024, "rss_mb": _status_kb("VmRSS") / 1024,
                         "state_mb": stream.state_bytes() / 2**20, "keyframes": stream.num_keyframes,
                         "passes": stream.num_updates, "map_points": result.num_points,
                         "instances": result.num_instances, "keyframes_per_s": stream.num_keyframes / seconds,
                         "latency_ms": {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)),
                                        "max": float(ms.max())}})
    return rows


def measure_batch(num_views: int, views_per_pass: int, height: int, width: int, scan: str = "loop",
                  model: str = "random") -> dict:
    """In a child process: the whole scene through segment_scene."""
    import numpy as np
    import torch

    from odinseg.data.scene import Scene

    frames = list(room_frames(num_views, height, width, scan))
    scene = Scene(*(torch.from_numpy(np.stack([f[j] for f in frames])) for j in range(4)), scene_id="room")
    segmenter = _segmenter(views_per_pass, model)
    start = time.perf_counter()
    result = segmenter.segment_scene(scene)
    return {"frames": num_views, "views_per_pass": views_per_pass, "seconds": time.perf_counter() - start,
            "peak_mb": _status_kb("VmHWM") / 1024, "map_points": result.num_points}


def _child(call: str, code_root: Path | None = None):
    """Run ``inference.<call>`` in a fresh process, importing odinseg from ``code_root`` (default:
    this checkout)."""
    root = Path(code_root or Path(__file__).parents[1]).resolve()
    code = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            f"sys.path.insert(0, {str(root)!r}); import inference; "
            f"print(json.dumps(inference.{call}))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(root)})
    if done.returncode:
        raise SystemExit(f"benchmark child failed: {done.stderr.strip().splitlines()[-1]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _print_stream(title: str, rows: list[dict], one_pass: dict) -> None:
    print(title)
    print(f"{'frames':>6} | {'peak MB':>7} {'rss MB':>7} {'state MB':>8} {'map pts':>8} {'inst':>5} "
          f"{'kf':>4} {'passes':>6} {'s':>6} {'kf/s':>5} {'cpu s':>6} {'kf/cpu s':>8} {'ms/frame p50 p95 max':>21} | "
          f"{'one-pass peak MB':>16} {'s':>6}")
    for row in rows:
        base = one_pass.get(row["frames"])
        base_text = f"{base['peak_mb']:>16.0f} {base['seconds']:>6.1f}" if base else f"{'-':>16} {'-':>6}"
        latency = row.get("latency_ms")
        latency_text = (f"{latency['median']:>7.0f} {latency['p95']:>6.0f} {latency['max']:>6.0f}" if latency
                        else f"{'-':>21}")
        print(f"{row['frames']:>6} | {row['peak_mb']:>7.0f} {row['rss_mb']:>7.0f} {row['state_mb']:>8.1f} "
              f"{row['map_points']:>8} {row['instances']:>5} {row['keyframes']:>4} {row['passes']:>6} "
              f"{row['seconds']:>6.1f} {row['keyframes'] / row['seconds']:>5.2f} {row['cpu_seconds']:>6.1f} "
              f"{row['keyframes'] / row['cpu_seconds']:>8.2f} {latency_text} | {base_text}")
    first, last = rows[0], rows[-1]
    print(f"  peak memory x{last['peak_mb'] / first['peak_mb']:.2f}, state x{last['state_mb'] / first['state_mb']:.2f}, "
          f"map points x{last['map_points'] / first['map_points']:.2f}, time per keyframe "
          f"x{(last['seconds'] / last['keyframes']) / (first['seconds'] / first['keyframes']):.2f} "
          f"(CPU x{(last['cpu_seconds'] / last['keyframes']) / (first['cpu_seconds'] / first['keyframes']):.2f}) "
          f"from {first['frames']} to {last['frames']} frames")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scan", choices=sorted(SCANS), default="new-area")
    parser.add_argument("--frames", type=int, nargs="+", default=[60, 240, 480])
    parser.add_argument("--model", choices=("shipped", "random"), default="shipped")
    parser.add_argument("--baseline", type=int, nargs="*", default=[],
                        help="frame counts for the one-pass baseline (it grows with the frames)")
    parser.add_argument("--interleaved", action="store_true",
                        help="also run the 30-views-per-pass default at the largest baseline count")
    parser.add_argument("--size", type=int, nargs=2, default=[240, 320], metavar=("H", "W"))
    parser.add_argument("--against", default=None, metavar="DIR",
                        help="also stream with the odinseg package of DIR (a checkout of an earlier commit)")
    parser.add_argument("--threads", type=int, default=2,
                        help="torch threads (default 2; on cores other jobs keep busy, 1 avoids the stalls "
                             "of a second thread waiting for a busy core)")
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args()
    os.environ["ODINSEG_BENCH_THREADS"] = str(args.threads)
    height, width = args.size
    options = f"{height}, {width}, {args.scan!r}, {args.model!r}"
    ours = _child(f"measure_stream({sorted(set(args.frames))}, {options})")
    against = _child(f"measure_stream({sorted(set(args.frames))}, {options})", args.against) if args.against else None
    one_pass = {n: _child(f"measure_batch({n}, {n}, {options})") for n in args.baseline}
    interleaved = _child(f"measure_batch({max(args.baseline)}, 30, {options})") \
        if args.baseline and args.interleaved else None
    print(f"{height}x{width} frames, scan {args.scan}, model {args.model}, {platform.machine()}, "
          f"{os.cpu_count()} cores, torch threads {args.threads}, load average {os.getloadavg()[0]:.1f}")
    _print_stream("ours:", ours, one_pass)
    if against:
        _print_stream(f"against {args.against}:", against, {})
    for n, base in one_pass.items():
        if n not in {r["frames"] for r in ours}:
            print(f"one pass, {n} frames: {base['peak_mb']:.0f} MB peak, {base['seconds']:.1f} s")
    if interleaved:
        print(f"interleaved passes of 30 views, {interleaved['frames']} frames: "
              f"{interleaved['peak_mb']:.0f} MB peak, {interleaved['seconds']:.1f} s")
    if len(one_pass) > 1:
        low, high = min(one_pass), max(one_pass)
        print(f"one pass: peak memory x{one_pass[high]['peak_mb'] / one_pass[low]['peak_mb']:.2f} "
              f"from {low} to {high} frames")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": platform.platform(), "size": args.size, "scan": args.scan,
                                               "model": args.model, "ours": ours, "against": against,
                                               "one_pass": list(one_pass.values()),
                                               "interleaved": interleaved}, indent=1) + "\n")


if __name__ == "__main__":
    main()

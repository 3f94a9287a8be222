"""Inference benchmark: memory and time against the number of frames, streaming map vs one pass.

    python benchmarks/inference.py [--frames 60 120 240 480 1000 1200] [--baseline 60 120]
                                   [--interleaved] [--size 60 80] [--json OUT]

Frames: an analytic box room (5 x 4 x 2.6 m, depth by exact ray casting) seen by a camera
walking a loop of 120 frames round and round with a small height bob, so later loops see the
room from new (but covered) poses: the 2 cm sensor cloud stops growing after the first loop
while the frames keep coming. Model: a randomly initialised ``odin_tiny`` (weights change
neither memory nor time).

- ours: one process feeds the frames one at a time to ``StreamingSegmenter`` (keyframes by
  pose distance and view overlap, windowed passes merged into one map with persistent ids)
  and prints, at each ``--frames`` checkpoint, peak resident memory (VmHWM, which covers
  torch's allocations; tracemalloc would only see Python objects), current RSS, the stream's
  own tensors (``state_bytes``), keyframes and cumulative time.
- one pass: ``Segmenter.segment_scene`` with every view in one model pass
  (``views_per_pass = V``, what the official code does and what runs out of memory on long
  scans), each V in a fresh process (the scene held in memory, as that path needs).
- interleaved (``--interleaved``): the multi-pass default (30 views per pass) at the largest
  baseline V.

Cost: about 15 model passes of 8 views for ours plus the baselines' views; a few minutes on
two free cores (measured figures and load: docs/outputs.md#long-scans-and-streaming).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import subprocess
import sys
import time
from pathlib import Path

FRAMES_PER_LOOP = 120


def _status_kb(key: str) -> int:
    return next(int(line.split()[1]) for line in Path("/proc/self/status").read_text().splitlines()
                if line.startswith(key + ":"))


def room_frames(num_frames: int, height: int, width: int):
    """Yields (rgb [3,H,W] uint8, depth [H,W] float32, K [3,3], cam_to_world [4,4]) numpy."""
    import numpy as np

    from odinseg.data.synthetic import scannet_intrinsics

    room = np.array([[0.0, 0.0, 0.0], [5.0, 4.0, 2.6]])
    K = scannet_intrinsics(height, width)
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((height, width))], -1)
    rng = np.random.default_rng(0)
    for i in range(num_frames):
        angle = 2 * math.pi * i / FRAMES_PER_LOOP
        eye = np.array([2.5 + 1.2 * math.cos(angle), 2.0 + 0.9 * math.sin(angle),
                        1.5 + 0.05 * math.sin(7 * angle + i // FRAMES_PER_LOOP)])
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


def _segmenter(views_per_pass: int = 30):
    import torch

    from odinseg.data.classes import scannet20
    from odinseg.inference.api import Segmenter, SegmenterConfig
    from odinseg.model.odin import ODIN
    from odinseg.model.presets import odin_tiny

    torch.manual_seed(0)
    torch.set_num_threads(2)
    return Segmenter(ODIN(odin_tiny()), scannet20(),
                     config=SegmenterConfig(views_per_pass=views_per_pass, short_edge=None))


def measure_stream(checkpoints: list[int], height: int, width: int) -> list[dict]:
    """In a child process: stream max(checkpoints) frames, one row per checkpoint."""
    from odinseg.inference.streaming import StreamingSegmenter

    stream = StreamingSegmenter(_segmenter())
    rows = []
    seconds = 0.0  # in the stream only, not in rendering the frames
    wanted = sorted(set(checkpoints))
    for i, frame in enumerate(room_frames(wanted[-1], height, width)):
        start = time.perf_counter()
        stream.add_frame(*frame, frame_id=i)
        if i + 1 in wanted:
            result = stream.instances()
        seconds += time.perf_counter() - start
        if i + 1 in wanted:
            rows.append({"frames": i + 1, "seconds": seconds,
                         "peak_mb": _status_kb("VmHWM") / 1024, "rss_mb": _status_kb("VmRSS") / 1024,
                         "state_mb": stream.state_bytes() / 2**20, "keyframes": stream.num_keyframes,
                         "passes": stream.num_updates, "map_points": result.num_points,
                         "instances": result.num_instances})
    return rows


def measure_batch(num_views: int, views_per_pass: int, height: int, width: int) -> dict:
    """In a child process: the whole scene through segment_scene."""
    import numpy as np
    import torch

    from odinseg.data.scene import Scene

    frames = list(room_frames(num_views, height, width))
    scene = Scene(*(torch.from_numpy(np.stack([f[j] for f in frames])) for j in range(4)), scene_id="room")
    segmenter = _segmenter(views_per_pass)
    start = time.perf_counter()
    result = segmenter.segment_scene(scene)
    return {"frames": num_views, "views_per_pass": views_per_pass, "seconds": time.perf_counter() - start,
            "peak_mb": _status_kb("VmHWM") / 1024, "map_points": result.num_points}


def _child(call: str):
    code = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            f"sys.path.insert(0, {str(Path(__file__).parents[1])!r}); import inference; "
            f"print(json.dumps(inference.{call}))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"benchmark child failed: {done.stderr.strip().splitlines()[-1]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[60, 120, 240, 480, 1000, 1200])
    parser.add_argument("--baseline", type=int, nargs="*", default=[60, 120],
                        help="frame counts for the one-pass baseline (it grows with the frames)")
    parser.add_argument("--interleaved", action="store_true",
                        help="also run the 30-views-per-pass default at the largest baseline count")
    parser.add_argument("--size", type=int, nargs=2, default=[60, 80], metavar=("H", "W"))
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args()
    height, width = args.size
    ours = _child(f"measure_stream({sorted(set(args.frames))}, {height}, {width})")
    one_pass = {n: _child(f"measure_batch({n}, {n}, {height}, {width})") for n in args.baseline}
    interleaved = _child(f"measure_batch({max(args.baseline)}, 30, {height}, {width})") if args.baseline and args.interleaved else None
    print(f"{height}x{width} frames, odin_tiny (random weights), {platform.machine()}")
    print(f"{'frames':>6} | {'ours peak MB':>12} {'rss MB':>7} {'state MB':>8} {'keyframes':>9} {'passes':>6} "
          f"{'s':>6} {'frames/s':>8} | {'one-pass peak MB':>16} {'s':>6}")
    for row in ours:
        base = one_pass.get(row["frames"])
        base_text = f"{base['peak_mb']:>16.0f} {base['seconds']:>6.1f}" if base else f"{'-':>16} {'-':>6}"
        print(f"{row['frames']:>6} | {row['peak_mb']:>12.0f} {row['rss_mb']:>7.0f} {row['state_mb']:>8.1f} "
              f"{row['keyframes']:>9} {row['passes']:>6} {row['seconds']:>6.1f} "
              f"{row['frames'] / row['seconds']:>8.1f} | {base_text}")
    for n, base in one_pass.items():
        if n not in {r["frames"] for r in ours}:
            print(f"{n:>6} | {'':>62} | {base['peak_mb']:>16.0f} {base['seconds']:>6.1f}")
    if interleaved:
        print(f"interleaved passes of 30 views, {interleaved['frames']} frames: "
              f"{interleaved['peak_mb']:.0f} MB peak, {interleaved['seconds']:.1f} s")
    covered = next((r for r in ours if r["frames"] >= 2 * FRAMES_PER_LOOP), ours[0])
    print(f"ours: peak memory x{ours[-1]['peak_mb'] / covered['peak_mb']:.2f} and state "
          f"x{ours[-1]['state_mb'] / covered['state_mb']:.2f} from {covered['frames']} (room covered) "
          f"to {ours[-1]['frames']} frames")
    if len(one_pass) > 1:
        low, high = min(one_pass), max(one_pass)
        print(f"one pass: peak memory x{one_pass[high]['peak_mb'] / one_pass[low]['peak_mb']:.2f} "
              f"from {low} to {high} frames")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": platform.platform(), "size": args.size,
                                               "ours": ours, "one_pass": list(one_pass.values()),
                                               "interleaved": interleaved}, indent=1) + "\n")


if __name__ == "__main__":
    main()

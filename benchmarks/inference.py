"""Inference benchmark: peak memory and time of ``Segmenter.segment_scene`` as views grow.

    python benchmarks/inference.py [--views 8 16 32 64] [--per-pass 8] [--size 120 160] [--json OUT]

Scenes: V views of an analytic box room (5 x 4 x 2.6 m, depth by exact ray casting) at
``--size`` (default 120x160), cameras on a loop, so the 2 cm sensor cloud stops growing once the room is covered
while the views keep growing. Model: a randomly initialised ``odin_tiny`` (weights do not
change memory or time). Each measurement runs in a fresh process and reports its peak
resident memory (VmHWM) and the wall time of ``segment_scene``.

Baseline in the same run: one pass over all views (``views_per_pass = V``, what the official
code does and what runs out of memory on long scans) against interleaved passes of
``--per-pass`` views (the default path). Printed: peak memory per V for both and the ratio
baseline / ours; ours should stay flat as V grows.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import subprocess
import sys
from pathlib import Path


def room_scene(num_views: int, height: int = 120, width: int = 160):
    import numpy as np
    import torch

    from odinseg.data.scene import Scene
    from odinseg.data.synthetic import scannet_intrinsics

    room = np.array([[0.0, 0.0, 0.0], [5.0, 4.0, 2.6]])
    K = scannet_intrinsics(height, width)
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((height, width))], -1)
    rng = np.random.default_rng(0)
    depths, poses = [], []
    for i in range(num_views):
        angle = 2 * math.pi * i / 16  # a 16-view loop, walked round repeatedly
        eye = np.array([2.5 + 1.2 * math.cos(angle), 2.0 + 0.9 * math.sin(angle), 1.5])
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
        depths.append(t.min(-1) + rng.normal(0, 0.002, (height, width)))
        poses.append(pose)
    rgb = rng.integers(0, 256, (num_views, 3, height, width), dtype=np.uint8)
    return Scene(rgb=torch.from_numpy(rgb), depth=torch.tensor(np.stack(depths), dtype=torch.float32),
                 intrinsics=torch.tensor(np.repeat(K[None], num_views, 0), dtype=torch.float32),
                 cam_to_world=torch.tensor(np.stack(poses), dtype=torch.float32), scene_id="room")


def measure(num_views: int, per_pass: int, height: int = 120, width: int = 160) -> dict:
    """Run in a child process: segment one scene, report time and peak memory."""
    import time

    import torch

    from odinseg.data.classes import scannet20
    from odinseg.inference.api import Segmenter, SegmenterConfig
    from odinseg.model.odin import ODIN
    from odinseg.model.presets import odin_tiny

    torch.manual_seed(0)
    torch.set_num_threads(2)
    scene = room_scene(num_views, height, width)
    segmenter = Segmenter(ODIN(odin_tiny()), scannet20(),
                          config=SegmenterConfig(views_per_pass=per_pass, short_edge=None))
    start = time.perf_counter()
    result = segmenter.segment_scene(scene)
    seconds = time.perf_counter() - start
    peak_kb = next(int(line.split()[1]) for line in Path("/proc/self/status").read_text().splitlines()
                   if line.startswith("VmHWM:"))
    return {"views": num_views, "views_per_pass": per_pass, "seconds": seconds,
            "peak_mb": peak_kb / 1024, "target_points": result.num_points}


def run_child(num_views: int, per_pass: int, size: tuple[int, int]) -> dict:
    code = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import inference; "
            f"print(json.dumps(inference.measure({num_views}, {per_pass}, {size[0]}, {size[1]})))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, nargs="+", default=[8, 16, 32, 64])
    parser.add_argument("--per-pass", type=int, default=8)
    parser.add_argument("--size", type=int, nargs=2, default=[120, 160], metavar=("H", "W"))
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args()
    rows = []
    print(f"{'views':>6} {'ours MB':>9} {'one-pass MB':>12} {'ratio':>6} {'ours s':>8} {'one-pass s':>11} {'points':>8}")
    for views in args.views:
        ours = run_child(views, args.per_pass, tuple(args.size))
        baseline = run_child(views, views, tuple(args.size))
        ratio = baseline["peak_mb"] / ours["peak_mb"]
        rows.append({"views": views, "ours": ours, "one_pass": baseline, "memory_ratio": ratio})
        print(f"{views:>6} {ours['peak_mb']:>9.0f} {baseline['peak_mb']:>12.0f} {ratio:>6.2f} "
              f"{ours['seconds']:>8.1f} {baseline['seconds']:>11.1f} {ours['target_points']:>8}")
    growth = rows[-1]["ours"]["peak_mb"] / rows[0]["ours"]["peak_mb"]
    print(f"ours: peak memory x{growth:.2f} from {args.views[0]} to {args.views[-1]} views "
          f"(one pass: x{rows[-1]['one_pass']['peak_mb'] / rows[0]['one_pass']['peak_mb']:.2f})")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": platform.platform(), "per_pass": args.per_pass,
                                               "size": args.size,
                                               "rows": rows, "ours_growth": growth}, indent=1) + "\n")


if __name__ == "__main__":
    main()

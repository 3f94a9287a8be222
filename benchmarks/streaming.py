"""Streaming benchmark: persistent ids, the final map's AP and frames/s on synthetic sequences.

    python benchmarks/streaming.py --data DIR [--scenes N] [--max-frames F] [--no-offline] [--json OUT]
    python benchmarks/streaming.py --synth 2 --frames 120 [--seed 7]   # writes a dataset first
    python benchmarks/streaming.py --data DIR --option merge_iou=null   # a StreamingConfig field changed

DIR is a dataset written by ``odinseg synth`` (ScanNet layout with ground-truth instance ids).
Each scene's frames go one at a time through ``StreamingSegmenter`` with the shipped model
(default ``StreamingConfig``; ``--option KEY=VALUE``, VALUE as JSON, changes a field). After every model pass the map is scored against the GT of its
points (the nearest mesh vertex within 5 cm, :mod:`odinseg.evaluation.streaming`): id
switches, fragmentation (ids per GT object), matched fraction. The final map is scored with
the ScanNet instance evaluator (AP, AP50, AP25 on the map points). Offline reference: the
same frames in one ``segment_scene`` call on the 2 cm sensor cloud (interleaved passes).
Frames/s counts every frame offered (keyframes and the frames they make redundant); the
anchor is ESAM's ~10 frames/s on an RTX 3090 (ICLR 2025), a different model and machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import tempfile
import time
from pathlib import Path


def _scene_gt(folder: Path, scene):
    """GT values of the scene's mesh vertices (label * 1000 + instance, 0 none)."""
    import numpy as np

    from odinseg.evaluation.scene_scores import ground_truth

    gt_file = folder.parent / "gt_instance" / f"{folder.name}.txt"
    if gt_file.is_file():
        return np.loadtxt(gt_file, dtype=np.int64)
    return ground_truth(scene)[0]


def run_scene(folder: Path, segmenter, *, stream: bool = True, offline: bool = True,
              max_frames: int | None = None, config=None) -> dict:
    from odinseg.data import read_scannet_scene
    from odinseg.evaluation import scannet_benchmark

    scene = read_scannet_scene(folder, max_frames=max_frames)
    vertices = scene.points.numpy()
    vertex_gt = _scene_gt(folder, scene)
    benchmark = scannet_benchmark()
    row = {"scene": scene.scene_id, "frames": scene.num_views}
    if stream:
        row.update(_stream_scene(scene, segmenter, vertices, vertex_gt, benchmark, config))
    if offline:
        row.update(_offline_scene(scene, segmenter, vertices, vertex_gt, benchmark))
    return row


def _ap(benchmark, scene_id, result, vertices, vertex_gt, prefix=""):
    from odinseg.evaluation import InstanceEvaluator
    from odinseg.evaluation.streaming import points_ground_truth

    evaluator = InstanceEvaluator(benchmark)
    evaluator.add(scene_id, points_ground_truth(result.points.numpy(), vertices, vertex_gt),
                  result.masks.numpy(), result.label_ids.numpy(), result.scores.numpy())
    ap = evaluator.result()
    return {f"{prefix}ap": ap["all_ap"], f"{prefix}ap50": ap["all_ap_50%"], f"{prefix}ap25": ap["all_ap_25%"]}


def _stream_scene(scene, segmenter, vertices, vertex_gt, benchmark, config=None) -> dict:
    from odinseg.evaluation.streaming import IdentityMetrics, points_ground_truth
    from odinseg.inference.streaming import StreamingSegmenter

    stream = StreamingSegmenter(segmenter, config, scene_id=scene.scene_id)
    metrics = IdentityMetrics(benchmark)
    frame_ids = scene.frame_ids or list(range(scene.num_views))
    seconds = 0.0
    updates = 0
    for v in range(scene.num_views):
        start = time.perf_counter()
        stream.add_frame(scene.rgb[v], scene.depth[v], scene.intrinsics[v], scene.cam_to_world[v],
                         frame_id=frame_ids[v])
        updated = stream.num_updates > updates
        if updated:
            result = stream.instances()
        seconds += time.perf_counter() - start
        if updated:  # scoring is not timed
            updates = stream.num_updates
            metrics.add(points_ground_truth(result.points.numpy(), vertices, vertex_gt),
                        result.masks.numpy(), result.instance_ids.numpy())
    start = time.perf_counter()
    final = stream.instances()
    seconds += time.perf_counter() - start
    return {"keyframes": stream.num_keyframes, "passes": stream.num_updates, "seconds": seconds,
            "frames_per_s": scene.num_views / seconds, **metrics.result(),
            "map_instances": final.num_instances, "map_points": final.num_points,
            **_ap(benchmark, scene.scene_id, final, vertices, vertex_gt)}


def _offline_scene(scene, segmenter, vertices, vertex_gt, benchmark) -> dict:
    sensor = dataclasses.replace(scene, points=None, colors=None, normals=None, segments=None,
                                 semantic_points=None, instance_points=None)
    start = time.perf_counter()
    batch = segmenter.segment_scene(sensor)
    return {"offline_seconds": time.perf_counter() - start,
            **_ap(benchmark, scene.scene_id, batch, vertices, vertex_gt, prefix="offline_")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None, help="a dataset folder written by `odinseg synth`")
    parser.add_argument("--synth", type=int, default=0, metavar="N", help="write N synthetic scenes first")
    parser.add_argument("--frames", type=int, default=120, help="frames per synthetic scene (with --synth)")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--scenes", type=int, default=None, help="use at most this many scenes")
    parser.add_argument("--no-offline", action="store_true", help="skip the offline segment_scene reference")
    parser.add_argument("--no-stream", action="store_true", help="only the offline reference")
    parser.add_argument("--max-frames", type=int, default=None, help="the first N frames of each scene")
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="a StreamingConfig field for the stream, VALUE as JSON (repeatable)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    from odinseg.inference.streaming import StreamingConfig

    fields = {}
    for text in args.option:
        key, _, value = text.partition("=")
        fields[key] = json.loads(value)
    config = StreamingConfig(**fields)
    import torch

    import odinseg

    torch.set_num_threads(2)
    if args.data is None:
        if not args.synth:
            parser.error("pass --data DIR or --synth N")
        from odinseg.cli import synth as synth_cli

        data = Path(tempfile.mkdtemp(prefix="odinseg_stream_"))
        synth_parser = argparse.ArgumentParser()
        synth_cli.add_arguments(synth_parser)
        synth_cli.run(synth_parser.parse_args(
            ["--out", str(data), "--scenes", str(args.synth), "--seed", str(args.seed),
             "--frames", str(args.frames), "--height", "120", "--width", "160"]))
    else:
        data = Path(args.data)
    folders = sorted(p.parent for p in data.glob("scene*/pose"))[:args.scenes]
    segmenter = odinseg.load_model()
    rows = []
    for folder in folders:
        rows.append(run_scene(folder, segmenter, stream=not args.no_stream, offline=not args.no_offline,
                              max_frames=args.max_frames, config=config))
        print(json.dumps(rows[-1]), flush=True)
    print(f"shipped model, {platform.machine()}, torch threads {torch.get_num_threads()}")
    print(f"{'scene':<14} {'frames':>6} {'kf':>4} {'passes':>6} {'frames/s':>8} {'id sw':>5} {'frag':>5} "
          f"{'matched':>7} {'AP':>6} {'AP50':>6} {'AP25':>6} | {'offline AP':>10} {'AP50':>6} {'AP25':>6} {'s':>6}")
    for r in rows:
        offline = (f"{r['offline_ap']:>10.3f} {r['offline_ap50']:>6.3f} {r['offline_ap25']:>6.3f} "
                   f"{r['offline_seconds']:>6.0f}") if "offline_ap" in r else ""
        streamed = (f"{r['keyframes']:>4} {r['passes']:>6} {r['frames_per_s']:>8.2f} {r['id_switches']:>5} "
                    f"{r['fragmentation']:>5.2f} {r['matched_fraction']:>7.2f} {r['ap']:>6.3f} {r['ap50']:>6.3f} "
                    f"{r['ap25']:>6.3f}") if "ap" in r else f"{'':>62}"
        print(f"{r['scene']:<14} {r['frames']:>6} {streamed} | {offline}")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": platform.platform(), "options": fields, "rows": rows},
                                              indent=1) + "\n")


if __name__ == "__main__":
    main()

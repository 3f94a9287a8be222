"""Synthetic benchmark generator: speed and calibration.

    python benchmarks/synth.py [--scenes 10] [--seed 0] [--json OUT]

Speed (wall clock and process CPU time, this machine):
- one default scene (60 frames, 240x320) end to end, by stage, against the 10 s goal;
- rendering (ray casting + shading + sensor) in frames per second at 240x320 and 480x640;
- the fast ray caster against the every-ray-every-primitive reference on the same views;
- superpoints in points per second: the contracted FH against the sequential reference on
  the same cloud (identical output is asserted), and the kNN graph.
Calibration (DESIGN.md section 6) over ``--scenes`` default scenes: instances never fully
inside a frame, views per instance, adjacent same-class pairs, superpoints crossing
instances before the split along instance boundaries, leave-one-scene-out colour-only and
shape-only class guessing.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np


def _timed(fn):
    wall, cpu = time.perf_counter(), time.process_time()
    result = fn()
    return result, time.perf_counter() - wall, time.process_time() - cpu


def scene_stages(seed: int) -> dict:
    """One default scene, stage by stage (the same steps as ``generate``)."""
    from odinseg.data.synthetic import SynthConfig, generate
    from odinseg.data.synthetic.generator import scannet_intrinsics
    from odinseg.data.synthetic.layout import generate_layout
    from odinseg.data.synthetic.pointcloud import build_point_cloud
    from odinseg.data.synthetic.render import render_view
    from odinseg.data.synthetic.sensor import SensorConfig, sensor_color, sensor_depth
    from odinseg.data.synthetic.trajectory import handheld_trajectory
    from odinseg.geometry.superpoints import segment_points

    config = SynthConfig()
    rng = np.random.default_rng(seed)
    layout, *t_layout = _timed(lambda: generate_layout(rng, config.layout))
    poses, *t_path = _timed(lambda: handheld_trajectory(layout, config.num_frames, rng))
    K = scannet_intrinsics(config.height, config.width)
    sensor = SensorConfig()

    def render_all():
        for pose in poses:
            view = render_view(layout, K, pose, config.height, config.width)
            sensor_color(view.radiance, 1.0, np.ones(3), sensor.color_noise, rng)
            sensor_depth(view.depth, view.incidence, rng, sensor)

    _, *t_render = _timed(render_all)
    cloud, *t_cloud = _timed(lambda: build_point_cloud(layout, config.point_spacing, rng))
    _, *t_segments = _timed(lambda: segment_points(cloud["points"], cloud["normals"], cloud["colors"]))
    generated, *t_total = _timed(lambda: generate(0, seed, config))
    return {
        "room": layout.room_type, "primitives": len(layout.primitives),
        "points": int(cloud["points"].shape[0]),
        "stages_wall_s": {"layout": t_layout[0], "trajectory": t_path[0], "render_60_frames": t_render[0],
                          "point_cloud": t_cloud[0], "superpoints": t_segments[0]},
        "generate_wall_s": t_total[0], "generate_cpu_s": t_total[1],
        "goal_s": 10.0, "ratio_to_goal": t_total[0] / 10.0,
    }


def render_rates(seed: int, frames: int = 10) -> dict:
    from odinseg.data.synthetic.generator import scannet_intrinsics
    from odinseg.data.synthetic.layout import generate_layout
    from odinseg.data.synthetic.render import (
        cast_rays_reference,
        cast_view,
        pixel_rays,
        render_view,
    )
    from odinseg.data.synthetic.sensor import SensorConfig, sensor_color, sensor_depth
    from odinseg.data.synthetic.trajectory import handheld_trajectory

    rng = np.random.default_rng(seed)
    layout = generate_layout(rng)
    poses = handheld_trajectory(layout, frames, rng)
    sensor = SensorConfig()
    out = {}
    for height, width in ((240, 320), (480, 640)):
        K = scannet_intrinsics(height, width)

        def frames_loop(K=K, height=height, width=width):
            for pose in poses:
                view = render_view(layout, K, pose, height, width)
                sensor_color(view.radiance, 1.0, np.ones(3), sensor.color_noise, rng)
                sensor_depth(view.depth, view.incidence, rng, sensor)

        _, wall, cpu = _timed(frames_loop)
        out[f"{height}x{width}"] = {"frames_per_s": frames / wall, "cpu_s_per_frame": cpu / frames}
    K = scannet_intrinsics(240, 320)
    _, fast, _ = _timed(lambda: [cast_view(layout, K, p, 240, 320) for p in poses[:2]])
    _, ref, _ = _timed(lambda: [cast_rays_reference(layout, *pixel_rays(K, p, 240, 320)) for p in poses[:2]])
    out["caster_240x320"] = {"fast_s_per_view": fast / 2, "reference_s_per_view": ref / 2,
                             "speedup": ref / fast, "primitives": len(layout.primitives)}
    return out


def superpoint_rates(seed: int) -> dict:
    from odinseg.data.synthetic.layout import generate_layout
    from odinseg.data.synthetic.pointcloud import build_point_cloud
    from odinseg.geometry.superpoints import edge_weights, felzenszwalb_graph, knn_edges

    rng = np.random.default_rng(seed)
    cloud = build_point_cloud(generate_layout(rng), 0.02, rng)
    points = cloud["points"].astype(np.float64)
    (a, b), knn_s, _ = _timed(lambda: knn_edges(points, 6))
    w = edge_weights(points, cloud["normals"].astype(np.float64), cloud["colors"] / 255.0, a, b, 1.0)
    fast, fast_s, _ = _timed(lambda: felzenszwalb_graph(len(points), a, b, w, method="contracted"))
    ref, ref_s, _ = _timed(lambda: felzenszwalb_graph(len(points), a, b, w, method="reference"))
    assert np.array_equal(fast, ref)
    n = len(points)
    return {"points": n, "edges": int(len(a)), "knn_points_per_s": n / knn_s,
            "fh_contracted_points_per_s": n / fast_s, "fh_reference_points_per_s": n / ref_s,
            "fh_speedup": ref_s / fast_s, "segment_points_total_points_per_s": n / (knn_s + fast_s)}


def calibration(num_scenes: int, seed: int) -> dict:
    from odinseg.data.synthetic import generate
    from odinseg.data.synthetic.stats import class_guessing_accuracy, scene_statistics

    per_scene, scenes, raw_segments = [], [], []
    for index in range(num_scenes):
        generated = generate(index, seed)
        raw_segments.append(generated.raw_segments)
        stats = scene_statistics(generated.scene, generated.raw_segments)
        stats["room"] = generated.layout.room_type
        per_scene.append(stats)
        scenes.append(generated.scene)
        print(f"  {stats['scene_id']} {stats['room']:10s} instances {stats['num_object_instances']:2d} "
              f"never-fully-in-frame {stats['never_fully_in_frame']:.2f} median views "
              f"{stats['median_views_per_instance']:.0f} adjacent pairs {stats['adjacent_same_class_pairs']} "
              f"raw crossing points {stats['raw_segments']['crossing_points']:.4f}", flush=True)
    guess = class_guessing_accuracy(scenes)
    baselines = instance_baselines(scenes, raw_segments, seed)
    never = [s["never_fully_in_frame"] for s in per_scene]
    return {
        "scenes": per_scene,
        "never_fully_in_frame_mean": float(np.mean(never)),
        "never_fully_in_frame_pooled": float(
            sum(s["never_fully_in_frame"] * s["num_object_instances"] for s in per_scene)
            / max(1, sum(s["num_object_instances"] for s in per_scene))),
        "median_views_per_instance_median": float(np.median([s["median_views_per_instance"] for s in per_scene])),
        "adjacent_same_class_pairs_mean": float(np.mean([s["adjacent_same_class_pairs"] for s in per_scene])),
        "raw_crossing_segments_mean": float(np.mean([s["raw_segments"]["crossing_segments"] for s in per_scene])),
        "raw_crossing_points_mean": float(np.mean([s["raw_segments"]["crossing_points"] for s in per_scene])),
        "class_guessing": guess,
        "instance_ap": baselines,
    }


def instance_baselines(scenes, raw_segments, seed: int) -> dict:
    """ScanNet-20 instance AP of the segment oracle (raw FH segments, each to its majority
    instance) and of the plane-removal + clustering + size-classification baseline
    (leave-one-scene-out size prototypes)."""
    from odinseg.data.classes import benchmark_gt_values
    from odinseg.data.synthetic.stats import (
        instance_features,
        oracle_segment_predictions,
        size_baseline_predictions,
    )
    from odinseg.evaluation import evaluate_instances, scannet_benchmark

    benchmark = scannet_benchmark()
    gts, oracle, baseline = {}, {}, {}
    features = [instance_features(s) for s in scenes]
    rng = np.random.default_rng(seed)
    for held, (scene, raw) in enumerate(zip(scenes, raw_segments)):
        semantic, instance = scene.semantic_points.numpy(), scene.instance_points.numpy()
        gts[scene.scene_id] = benchmark_gt_values(semantic, instance)
        oracle[scene.scene_id] = oracle_segment_predictions(raw, instance, semantic)
        shapes = np.concatenate([f[1] for i, f in enumerate(features) if i != held])
        labels = np.concatenate([f[2] for i, f in enumerate(features) if i != held])
        baseline[scene.scene_id] = size_baseline_predictions(
            scene.points.numpy().astype(np.float64), scene.normals.numpy().astype(np.float64),
            shapes, labels, rng)
    keys = ("all_ap", "all_ap_50%", "all_ap_25%")
    result = {}
    for name, preds in (("oracle_segments", oracle), ("planes_clusters_size", baseline)):
        scores = evaluate_instances(preds, gts, benchmark)
        result[name] = {k: scores[k] for k in keys}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=10, help="scenes for the calibration numbers")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default="synth_benchmark.json", help="output JSON path")
    args = parser.parse_args()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    result = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_average_1min": load}}
    print("one default scene (60 frames, 240x320):", flush=True)
    result["scene"] = scene_stages(args.seed)
    print(json.dumps(result["scene"], indent=1), flush=True)
    result["render"] = render_rates(args.seed)
    print("rendering:", json.dumps(result["render"], indent=1), flush=True)
    result["superpoints"] = superpoint_rates(args.seed)
    print("superpoints:", json.dumps(result["superpoints"], indent=1), flush=True)
    print(f"calibration over {args.scenes} scenes:", flush=True)
    result["calibration"] = calibration(args.scenes, args.seed)
    summary = {k: v for k, v in result["calibration"].items() if k != "scenes"}
    print(json.dumps(summary, indent=1))
    with open(args.json, "w", encoding="utf-8") as file:
        json.dump(result, file, indent=1)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

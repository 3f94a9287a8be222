"""The ceiling the held-out protocol puts on any model: what the views of a scene leave unseen.

    PYTHONPATH=$PWD python benchmarks/coverage_ceiling.py --data ROOT [--split train] [--scenes 24]
        [--views 16 24 0] [--size 120 160] [--json out.json]

The 3D scores are taken on every mesh vertex, but a model sees only what its views observe.
This measures, per view count (evenly spaced views, as validation and ``recipe_study.py score``
pick them; 0 = every frame), an oracle: every observed point (the views' depth at ``--size``,
every 2nd pixel of every 2nd row) gets the ground-truth instance of its nearest mesh vertex (a perfect model), and
every vertex takes the instance of its nearest observed point (the nearest-neighbour transfer to
targets). Printed: the share of vertices within 5 cm of an observation, and per ground-truth
instance the oracle's IoU (mean; share >= 0.5 and >= 0.25, the recall ceilings of AP50 and AP25).
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def scene_ceiling(folder, view_counts: list[int], size: tuple[int, int]) -> dict[int, dict]:
    """{views: {"seen": share of vertices within 5 cm of an observation, "ious": [per instance]}}."""
    import torch
    from scipy.spatial import cKDTree

    from odinseg.data.scannet import read_scannet_scene
    from odinseg.geometry.projection import unproject

    full = read_scannet_scene(folder, image_size=size)
    points, instances = full.points.numpy(), full.instance_points.numpy()
    vertex_tree = cKDTree(points)
    out = {}
    for count in view_counts:
        scene = full
        if 0 < count < full.num_views:
            keep = np.linspace(0, full.num_views - 1, count).round().astype(np.int64)
            scene = full.select_views(torch.from_numpy(keep))
        xyz, valid = unproject(scene.depth, scene.intrinsics, scene.cam_to_world, stride=2)
        observed = xyz[valid].numpy()
        observed_instance = instances[vertex_tree.query(observed, k=1)[1]]
        distance, nearest = cKDTree(observed).query(points, k=1)
        oracle = observed_instance[nearest]
        ious = []
        for instance in np.unique(instances[instances >= 0]):
            truth, predicted = instances == instance, oracle == instance
            ious.append(float((truth & predicted).sum() / (truth | predicted).sum()))
        out[count] = {"seen": float((distance < 0.05).mean()), "ious": ious}
    return out


def main(argv=None) -> dict:
    from tqdm import tqdm

    from odinseg.data.splits import list_scenes

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="an odinseg synth (or ScanNet-layout) root")
    parser.add_argument("--split", default="train")
    parser.add_argument("--scenes", type=int, default=24, help="the first N scenes of the split")
    parser.add_argument("--views", type=int, nargs="+", default=[16, 24, 0], help="view counts (0: all)")
    parser.add_argument("--size", type=int, nargs=2, default=(120, 160), metavar=("H", "W"))
    parser.add_argument("--json", default="")
    args = parser.parse_args(argv)

    folders = list_scenes(args.data, args.split)[:args.scenes]
    seen = {count: [] for count in args.views}
    ious = {count: [] for count in args.views}
    for folder in tqdm(folders, desc="scenes"):
        for count, entry in scene_ceiling(folder, args.views, tuple(args.size)).items():
            seen[count].append(entry["seen"])
            ious[count].extend(entry["ious"])
    rows = []
    for count in args.views:
        iou = np.asarray(ious[count])
        rows.append({"views": count or "all", "vertices_seen": float(np.mean(seen[count])), "instances": int(iou.size),
                     "oracle_iou_mean": float(iou.mean()), "share_iou_50": float((iou >= 0.5).mean()),
                     "share_iou_25": float((iou >= 0.25).mean())})
        row = rows[-1]
        print(f"views {row['views']}: {len(folders)} scenes, vertices seen {row['vertices_seen']:.3f}; "
              f"{row['instances']} instances: oracle IoU {row['oracle_iou_mean']:.3f}, "
              f">= 0.5 {row['share_iou_50']:.3f}, >= 0.25 {row['share_iou_25']:.3f}")
    result = {"data": args.data, "split": args.split, "size": list(args.size), "rows": rows}
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(result, handle, indent=1)
    return result


if __name__ == "__main__":
    main()

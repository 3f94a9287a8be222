"""``odinseg demo``: an unseen synthetic scene -> the shipped model -> scores and pictures.

Generates a scene of the built-in synthetic benchmark with a seed no training set uses,
segments it, prints ScanNet instance AP / AP50 / AP25 and mIoU against its ground truth, and
writes every output of ``odinseg segment`` plus ``metrics.json`` and the ground truth in
ScanNet benchmark format (so ``odinseg eval`` reproduces the printed scores).
"""

from __future__ import annotations

import argparse

from odinseg.inference.cli import add_model_arguments

HELP = "segment an unseen synthetic scene with the shipped model; print scores, write pictures"

# Demo scenes come from this dataset seed; training and validation sets must use others.
DEMO_SEED = 1_000_003
DEMO_MARKER = "metrics.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="odinseg_demo", metavar="OUT",
                        help="output folder (default ./odinseg_demo; a previous demo there is replaced)")
    parser.add_argument("--scene", type=int, default=0, metavar="I", help="which demo scene (default 0)")
    parser.add_argument("--frames", type=int, default=24, metavar="F", help="views to render (default 24)")
    parser.add_argument("--height", type=int, default=120, help="view height in pixels (default 120)")
    parser.add_argument("--width", type=int, default=160, help="view width in pixels (default 160)")
    add_model_arguments(parser)


def ground_truth(scene):
    """(instance GT [M] = nyu40id * 1000 + instance (0 = none), semantic GT [M]) as numpy."""
    import numpy as np

    semantic = scene.semantic_points.numpy()
    instance = scene.instance_points.numpy()
    return np.where(instance > 0, semantic * 1000 + instance, 0), semantic


def score_result(result, scene) -> dict:
    """ScanNet instance AP and semantic IoU of ``result`` against the scene's vertex labels."""
    from odinseg.evaluation import evaluate_instances, evaluate_semantic, scannet_benchmark

    instance_gt, semantic_gt = ground_truth(scene)
    benchmark = scannet_benchmark()
    preds = [(mask, int(label), float(score))
             for mask, label, score in zip(result.masks.numpy(), result.label_ids.tolist(),
                                           result.scores.tolist())]
    instance = evaluate_instances({scene.scene_id: preds}, {scene.scene_id: instance_gt}, benchmark)
    semantic = evaluate_semantic({scene.scene_id: result.semantic.numpy()}, {scene.scene_id: semantic_gt},
                                 benchmark)
    return {"instance": instance, "semantic": semantic}


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from odinseg.data.scannet import write_benchmark_gt
    from odinseg.data.synthetic import SynthConfig, generate
    from odinseg.evaluation import write_results_json
    from odinseg.inference.api import resolve_checkpoint
    from odinseg.inference.cli import load_segmenter, staged_output, summarize_scene
    from odinseg.inference.outputs import write_scene_outputs

    resolve_checkpoint(args.checkpoint)
    out = Path(args.out)
    overwrite = args.overwrite or (out / DEMO_MARKER).is_file()
    config = SynthConfig(num_frames=args.frames, height=args.height, width=args.width)
    with staged_output(out, overwrite=overwrite) as staging:
        with tqdm(total=args.frames, desc="rendering demo scene", unit="view", disable=None) as bar:
            scene = generate(args.scene, DEMO_SEED, config, progress=bar.update).scene
        segmenter = load_segmenter(args)
        result = segmenter.segment_scene(scene, progress=True)
        metrics = score_result(result, scene)
        write_scene_outputs(result, scene.rgb, staging, min_score=args.min_score, max_overlays=args.max_overlays)
        write_benchmark_gt(scene, staging / "ground_truth" / "instance" / f"{scene.scene_id}.txt",
                           staging / "ground_truth" / "semantic" / f"{scene.scene_id}.txt")
        write_results_json(staging / DEMO_MARKER, {**metrics, "scene_id": scene.scene_id, "seed": DEMO_SEED,
                                                  "frames": args.frames, "size": [args.height, args.width]})
    instance, semantic = metrics["instance"], metrics["semantic"]
    print("\n".join(summarize_scene(result, args.min_score)))
    print(f"AP {instance['all_ap']:.3f}  AP50 {instance['all_ap_50%']:.3f}  AP25 {instance['all_ap_25%']:.3f}  "
          f"mIoU {semantic['miou']:.3f}   (ScanNet protocol, {scene.scene_id} of demo seed {DEMO_SEED})")
    print(f"wrote {out}/ (PLY clouds, predictions.json, overlays/, scannet/, ground_truth/, metrics.json)")
    print(f"viewer: {(out / 'viewer.html').resolve()}")
    return 0

"""``odinseg demo``: an unseen synthetic scene -> the shipped model -> scores and pictures.

Generates a scene of the built-in synthetic benchmark with a seed no training set uses,
segments it, prints ScanNet instance AP / AP50 / AP25 and mIoU against its ground truth, and
writes every output of ``odinseg segment`` plus ``metrics.json`` and the ground truth in
ScanNet benchmark format (so ``odinseg eval`` reproduces the printed scores). The same
weights then segment some of the scenes' frames one by one in 2D, scored with COCO mask AP
(pycocotools, the ``coco`` extra). With several scenes, each score gets a 95% bootstrap
interval over scenes.
"""

from __future__ import annotations

import argparse

from odinseg.cli.segment import add_model_arguments

HELP = "segment an unseen synthetic scene with the shipped model; print scores, write pictures"

# Demo scenes come from this dataset seed; training and validation sets must use others.
DEMO_SEED = 1_000_003
DEMO_MARKER = "metrics.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="odinseg_demo", metavar="OUT",
                        help="output folder (default ./odinseg_demo; a previous demo there is replaced)")
    parser.add_argument("--scene", type=int, default=0, metavar="I", help="first demo scene (default 0)")
    parser.add_argument("--scenes", type=int, default=1, metavar="N",
                        help="evaluate N held-out scenes (I .. I+N-1) and print per-class tables; "
                             "pictures are drawn for the first (default 1)")
    parser.add_argument("--frames", type=int, default=24, metavar="F", help="views per scene (default 24)")
    parser.add_argument("--frames-2d", type=int, default=6, metavar="K",
                        help="frames per scene also segmented alone in 2D and scored with COCO mask AP "
                             "(evenly spaced; 0 = no 2D score; default 6)")
    parser.add_argument("--height", type=int, default=120, help="view height in pixels (default 120)")
    parser.add_argument("--width", type=int, default=160, help="view width in pixels (default 160)")
    add_model_arguments(parser)


def coco_available() -> bool:
    try:
        import pycocotools  # noqa: F401
    except ImportError:
        return False
    return True


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from odinseg.checkpoint import resolve_checkpoint
    from odinseg.cli.segment import load_segmenter, staged_output, summarize_scene
    from odinseg.data.scannet import write_benchmark_gt
    from odinseg.data.synthetic import SynthConfig, generate
    from odinseg.errors import InputError
    from odinseg.evaluation import write_results_json
    from odinseg.evaluation.report import format_instance_table, format_semantic_table
    from odinseg.evaluation.scene_scores import SceneScores
    from odinseg.inference.outputs import write_scene_outputs, write_submission

    resolve_checkpoint(args.checkpoint)
    if args.scenes < 1 or args.scene < 0:
        raise InputError("--scene / --scenes: expected a scene index >= 0 and a count >= 1")
    if args.frames_2d < 0:
        raise InputError(f"--frames-2d: expected a frame count >= 0, got {args.frames_2d}")
    frames_2d = args.frames_2d if coco_available() else 0
    if args.frames_2d and not frames_2d:
        print("2D scores skipped: COCO mask AP needs pycocotools (pip install 'odinseg[coco]')")
    out = Path(args.out)
    overwrite = args.overwrite or (out / DEMO_MARKER).is_file()
    config = SynthConfig(num_frames=args.frames, height=args.height, width=args.width)
    scores, scene_ids = SceneScores(), []
    with staged_output(out, overwrite=overwrite) as staging:
        segmenter = load_segmenter(args)
        for n, index in enumerate(range(args.scene, args.scene + args.scenes)):
            with tqdm(total=args.frames, desc=f"rendering demo scene {index}", unit="view", disable=None) as bar:
                scene = generate(index, DEMO_SEED, config, progress=bar.update).scene
            if n == 0:
                print(segmenter.describe_model_size(scene.height, scene.width))
            result = segmenter.segment_scene(scene, progress=True)
            if n == 0:
                write_scene_outputs(result, scene.rgb, staging, min_score=args.min_score,
                                    max_overlays=args.max_overlays)
                print("\n".join(summarize_scene(result, args.min_score)))
            else:
                write_submission(result, staging / "scannet")
            write_benchmark_gt(scene, staging / "ground_truth" / "instance" / f"{scene.scene_id}.txt",
                               staging / "ground_truth" / "semantic" / f"{scene.scene_id}.txt")
            scores.add(result, scene)
            if frames_2d:
                scores.add_2d(segmenter, scene, frames_2d)
            scene_ids.append(scene.scene_id)
        metrics = scores.result()
        write_results_json(staging / DEMO_MARKER, {
            **metrics, "scene_ids": scene_ids, "seed": DEMO_SEED,
            "frames": args.frames, "size": [args.height, args.width],
            "checkpoint": str(args.checkpoint or "shipped")})
    instance, semantic = metrics["instance"], metrics["semantic"]
    if args.scenes > 1:
        print(format_instance_table(instance))
        print(format_semantic_table(semantic))
    what = scene_ids[0] if args.scenes == 1 else f"{args.scenes} scenes"
    interval = metrics.get("intervals_95", {})

    def show(name: str, value: float) -> str:
        bounds = interval.get(name)
        text = f"{name} {value:.3f}"
        if bounds and None not in bounds:
            text += f" [{bounds[0]:.3f}, {bounds[1]:.3f}]"
        return text

    print(f"3D: {show('AP', instance['all_ap'])}  {show('AP50', instance['all_ap_50%'])}  "
          f"{show('AP25', instance['all_ap_25%'])}  {show('mIoU', semantic['miou'])}   "
          f"(ScanNet protocol, {what} of demo seed {DEMO_SEED})")
    if "2d" in metrics:
        two = metrics["2d"]
        bounds = interval.get("2d_AP50")
        tail = f" [{bounds[0]:.3f}, {bounds[1]:.3f}]" if bounds and None not in bounds else ""
        print(f"2D: mask AP {two['AP']:.3f}  AP50 {two['AP50']:.3f}{tail}   (COCO mask AP, "
              f"{args.frames_2d} frames per scene, each segmented alone, same weights)")
    if interval:
        print("[low, high]: 95% bootstrap interval over the scenes")
    print(f"wrote {out}/ (PLY clouds, predictions.json, overlays/, scannet/, ground_truth/, metrics.json)")
    print(f"viewer: {(out / 'viewer.html').resolve()}")
    return 0

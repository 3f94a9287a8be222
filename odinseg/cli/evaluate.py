"""``odinseg evaluate``: a checkpoint on a prepared dataset -> benchmark files and scores.

For every scene of a split of a folder ``odinseg prepare`` wrote: read the scene, segment it
on its mesh vertices (one pass over all views by default, the paper's method), write the
ScanNet benchmark files into ``OUT/predictions/{instance,semantic}/`` and score them against
the prepared ground truth (``DATA/<gt>_instance``, ``<gt>_semantic``) with the benchmark's
classes. ``OUT/instance.json`` / ``semantic.json`` hold the results (``odinseg eval``'s JSON),
``OUT/timing.json`` the seconds and peak GPU memory per scene. Rerunning skips scenes whose
prediction files exist (resume a long evaluation).

2D: ``--coco instances.json --images DIR`` segments every image of a COCO instances file
instead (the model's class ids must be the file's category ids, e.g. a Mask2Former COCO
model converted with the COCO class list) and scores the results with pycocotools
(``OUT/coco_results.json``, ``OUT/coco.json``). There ``--short-edge`` is the official 2D test
resize (detectron2's ``ResizeShortestEdge``: up or down to that shorter edge, the longer one
at most ``--max-size``, bilinear); masks return to the image size by bilinear resampling.

``--benchmark matterport3d21`` scores a 160-class Matterport3D model on the 21 ScanNet-style
classes by mapping its predictions through the official ``MATTERPORT_ALL_CLASSES_TO_21``
(predictions of classes outside the 21 are dropped, semantic labels become "no prediction").
"""

from __future__ import annotations

import argparse

HELP = "run a checkpoint on a prepared dataset's split and score it (instance AP, semantic mIoU)"
# benchmark -> ground-truth folder prefix that odinseg prepare writes
GT_PREFIX = {"scannet": "gt", "scannet200": "gt200", "matterport3d": "gt", "matterport3d21": "gt21", "s3dis": "gt",
             "ai2thor": "gt"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, metavar="C",
                        help="checkpoint folder (e.g. written by odinseg convert-weights)")
    parser.add_argument("--data", default=None, metavar="DIR", help="a folder written by odinseg prepare (3D)")
    parser.add_argument("--coco", default=None, metavar="JSON",
                        help="2D instead: a COCO instances file (e.g. instances_val2017.json); needs --images")
    parser.add_argument("--images", default=None, metavar="DIR", help="with --coco: the folder of its images")
    parser.add_argument("--split", default="val",
                        help="scenes of DIR/splits/<split>.txt (default val; 'all' = every prepared scene)")
    parser.add_argument("--benchmark", default=None, choices=sorted(GT_PREFIX),
                        help="classes to score (default: the checkpoint's)")
    parser.add_argument("--out", required=True, metavar="OUT", help="folder for predictions and results")
    parser.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    parser.add_argument("--short-edge", type=int, default=None, metavar="PX",
                        help="test size: views downscaled to this shorter edge (0 = as prepared; default: the "
                             "checkpoint's setting, else 240)")
    parser.add_argument("--max-size", type=int, default=1333, metavar="PX",
                        help="with --coco: the longer edge's limit of the test resize (default 1333)")
    parser.add_argument("--views-per-pass", type=int, default=0, metavar="N",
                        help="most views per model pass (default 0 = all views at once, the paper's method)")
    parser.add_argument("--max-frames", type=int, default=None, metavar="N",
                        help="at most N frames per scene: 0, k, 2k, ... with k = frames // N (the "
                             "official MAX_FRAME_NUM subsampling)")
    parser.add_argument("--max-scenes", type=int, default=None, metavar="N",
                        help="only the first N scenes (with --coco: images)")


def _scenes(data, split: str) -> list[str]:
    from odinseg.errors import InputError

    if split == "all":  # the scene folders, not gt_instance/, splits/ and other folders beside them
        from odinseg.data.splits import list_scenes

        names = [folder.name for folder in list_scenes(data, "")]
    else:
        listing = data / "splits" / f"{split}.txt"
        if not listing.is_file():
            raise InputError(f"{listing}: split list not found (prepare writes splits/<split>.txt; or --split all)")
        names = listing.read_text().split()
    missing = [n for n in names if not (data / n).is_dir()]
    if missing:
        raise InputError(f"{data / missing[0]}: scene of split {split!r} not prepared ({len(missing)} missing)")
    if not names:
        raise InputError(f"{data}: no scenes in split {split!r}")
    return names


def official_frames(num_frames: int, max_frames: int):
    """The official test-time subsampling (``subsample_frames``, "consecutive"): frames
    ``0, k, 2k, ...`` with ``k = num_frames // max_frames``, ``max_frames`` of them."""
    import numpy as np

    step = max(num_frames // max_frames, 1)
    return (np.arange(min(max_frames, num_frames)) * step) % num_frames


def _map_to_21(result):
    """Matterport3D 160-class predictions on the 21 NYU40 classes (official mapping)."""
    import dataclasses

    import torch

    from odinseg.data.classes import matterport3d21, matterport3d_to_nyu40

    table = torch.zeros(max(matterport3d_to_nyu40()) + 1, dtype=torch.int64)
    for source, target in matterport3d_to_nyu40().items():
        table[source] = target
    labels = table[result.label_ids]
    keep = labels > 0
    return dataclasses.replace(result, masks=result.masks[keep], label_ids=labels[keep], scores=result.scores[keep],
                               semantic=table[result.semantic], classes=matterport3d21(),
                               instance_ids=None if result.instance_ids is None else result.instance_ids[keep])


def coco_test_size(height: int, width: int, short_edge: int, max_size: int) -> tuple[int, int]:
    """(H, W) of detectron2's ResizeShortestEdge(short_edge, max_size) for an image."""
    scale = short_edge / min(height, width)
    if max(height, width) * scale > max_size:
        scale = max_size / max(height, width)
    return int(height * scale + 0.5), int(width * scale + 0.5)


def _segment_at(segmenter, rgb, hw: tuple[int, int] | None):
    """segment_image at the test size ``hw`` (None: as it is), masks back at the image's size."""
    import numpy as np
    import torch
    from PIL import Image

    if hw is None or tuple(hw) == rgb.shape[:2]:
        return segmenter.segment_image(rgb)
    resized = np.asarray(Image.fromarray(rgb).resize((hw[1], hw[0]), resample=Image.BILINEAR))
    result = segmenter.segment_image(resized)
    masks = torch.nn.functional.interpolate(result.masks[:, None].float(), size=rgb.shape[:2], mode="bilinear",
                                            align_corners=False)[:, 0] > 0.5
    return result.__class__(masks=masks, label_ids=result.label_ids, scores=result.scores,
                            semantic=result.semantic, classes=result.classes)


def run_coco(args: argparse.Namespace, segmenter, out) -> int:
    """The 2D mode: every image of ``args.coco`` (first ``--max-scenes``), COCO mask AP."""
    import json
    from pathlib import Path

    from tqdm import tqdm

    from odinseg.data.formats import read_image
    from odinseg.errors import InputError
    from odinseg.evaluation.coco import evaluate_coco, masks_to_coco_results
    from odinseg.evaluation.report import format_coco_table, write_results_json

    path, images = Path(args.coco), Path(args.images)
    try:
        gt = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise InputError(f"{path}: cannot read the COCO instances file ({error})") from None
    if not isinstance(gt, dict) or not {"images", "annotations", "categories"} <= set(gt):
        raise InputError(f"{path}: expected a COCO instances dict with images, annotations and categories")
    categories = {int(c["id"]) for c in gt["categories"]}
    if not categories & set(segmenter.classes.ids):
        raise InputError(f"{args.checkpoint}: none of its class ids {list(segmenter.classes.ids)[:5]}... is a "
                         f"category id of {path}; convert the checkpoint with that dataset's class list")
    entries = sorted(gt["images"], key=lambda e: int(e["id"]))[: args.max_scenes]
    results = []
    for entry in tqdm(entries, desc="evaluating", unit="image", disable=None):
        file = images / str(entry["file_name"])
        if not file.is_file():
            raise InputError(f"{file}: image {entry['id']} of {path} not found")
        rgb = read_image(file)
        size = None if not args.short_edge else coco_test_size(*rgb.shape[:2], args.short_edge, args.max_size)
        result = _segment_at(segmenter, rgb, size)
        keep = [k for k, label in enumerate(result.label_ids.tolist()) if label in categories]
        results += masks_to_coco_results(int(entry["id"]), result.masks[keep].numpy(),
                                         result.label_ids[keep].numpy(), result.scores[keep].numpy())
    out.mkdir(parents=True, exist_ok=True)
    (out / "coco_results.json").write_text(json.dumps(results))
    if args.max_scenes is not None:  # score the images that ran, not the whole file
        kept = {int(e["id"]) for e in entries}
        gt = {**gt, "images": entries, "annotations": [a for a in gt["annotations"] if int(a["image_id"]) in kept]}
    scores = evaluate_coco(gt, out / "coco_results.json")
    print(format_coco_table(scores))
    write_results_json(out / "coco.json", scores)
    print(f"COCO mask AP {scores['AP']:.3f} on {len(entries)} images of {path}; results in {out}")
    return 0


def _context(args: argparse.Namespace):
    """This process's rank under torchrun (one process without it); the group uses gloo, as
    the ranks exchange only a CPU flag, with a barrier that waits up to a day for the slowest."""
    import os

    from odinseg.errors import InputError
    from odinseg.train.distributed import DistributedContext, init_distributed

    if int(os.environ.get("WORLD_SIZE", "1") or 1) <= 1:
        return DistributedContext()
    if args.coco is not None:
        raise InputError("evaluate --coco: runs in one process (start it without torchrun)")
    import torch

    kind = torch.device(args.device).type
    if kind not in ("cpu", "cuda"):
        raise InputError(f"--device {args.device}: under torchrun expected cpu or cuda (each rank takes cuda:LOCAL_RANK)")
    return init_distributed(kind, backend="gloo", timeout_s=24 * 3600)


def _rank_timing(context) -> str:
    return "timing.json" if not context.distributed else f"timing.rank{context.rank}.json"


def _run_scenes(args, segmenter, data, scenes, predictions, timing_path, remap: bool, rank: int) -> None:
    """Segment ``scenes`` (skipping those whose prediction files exist), writing their
    benchmark files and their timing entries (with this rank) to ``timing_path``."""
    import json
    import time

    import torch
    from tqdm import tqdm

    from odinseg.data.scannet import read_scannet_scene
    from odinseg.inference.outputs import write_submission

    timing = json.loads(timing_path.read_text()) if timing_path.is_file() else {}
    cuda = segmenter.device.type == "cuda"
    desc = "evaluating" if timing_path.name == "timing.json" else f"evaluating (rank {rank})"
    for scene_id in tqdm(scenes, desc=desc, unit="scene", disable=None):
        if all((predictions / kind / f"{scene_id}.txt").is_file() for kind in ("instance", "semantic")):
            continue
        scene = read_scannet_scene(data / scene_id, load_labels=False)
        if args.max_frames is not None and scene.num_views > args.max_frames:
            scene = scene.select_views(torch.from_numpy(official_frames(scene.num_views, args.max_frames)))
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        start = time.perf_counter()
        result = segmenter.segment_scene(scene)
        if cuda:
            torch.cuda.synchronize()
        seconds = time.perf_counter() - start
        result = _map_to_21(result) if remap else result
        write_submission(result, predictions)
        timing[scene_id] = {"views": scene.num_views, "points": result.num_points, "seconds": round(seconds, 3),
                            "peak_gpu_gib": round(torch.cuda.max_memory_allocated() / 2**30, 3) if cuda else None,
                            "rank": rank}
        timing_path.write_text(json.dumps(timing, indent=1) + "\n")


def _merge_timing(out, scenes: list[str], world_size: int) -> None:
    """Fold the per-rank ``timing.rank<r>.json`` into ``timing.json`` (rank 0, after the barrier;
    earlier entries of timing.json stay unless a rank reran the scene), removing them."""
    import json

    path = out / "timing.json"
    timing = json.loads(path.read_text()) if path.is_file() else {}
    parts = sorted(out.glob("timing.rank*.json"))
    if not parts:
        return
    for part in parts:
        timing.update(json.loads(part.read_text()))
    order = {scene: i for i, scene in enumerate(scenes)}
    timing = dict(sorted(timing.items(), key=lambda item: (order.get(item[0], len(order)), item[0])))
    path.write_text(json.dumps(timing, indent=1) + "\n")
    for part in parts:
        part.unlink()


def run(args: argparse.Namespace) -> int:
    from odinseg.train.distributed import shutdown_distributed

    try:
        return _run(args)
    finally:
        shutdown_distributed()


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import torch

    from odinseg.errors import InputError
    from odinseg.evaluation import InstanceEvaluator, SemanticEvaluator, get_benchmark
    from odinseg.evaluation.benchmarks import BENCHMARK_OF_CLASSES
    from odinseg.evaluation.report import (
        format_instance_table,
        format_semantic_table,
        write_results_json,
    )
    from odinseg.evaluation.scannet_format import read_instance_prediction_arrays, read_int_file
    from odinseg.inference.api import load_model
    from odinseg.train.distributed import all_reduce_sum

    if (args.data is None) == (args.coco is None) or (args.coco is None) != (args.images is None):
        raise InputError("evaluate: give --data DIR (3D, a prepared dataset) or --coco JSON --images DIR (2D)")
    out = Path(args.out)
    data = Path(args.data) if args.data is not None else None
    if data is not None and not data.is_dir():
        raise InputError(f"{data}: prepared dataset folder not found")
    for name, value in (("--max-frames", args.max_frames), ("--max-scenes", args.max_scenes)):
        if value is not None and value < 1:
            raise InputError(f"{name}: expected an integer >= 1, got {value}")
    if args.views_per_pass < 0:
        raise InputError(f"--views-per-pass: expected an integer >= 0, got {args.views_per_pass}")
    options = {"views_per_pass": args.views_per_pass, "superpoints": False}
    if args.short_edge is not None or args.coco is not None:  # COCO mode resizes by itself
        options["short_edge"] = None if not args.short_edge or args.coco is not None else args.short_edge
    if args.max_size < 1:
        raise InputError(f"--max-size: expected an integer >= 1, got {args.max_size}")
    context = _context(args)
    device = args.device
    if context.distributed and torch.device(device).type == "cuda":
        device = str(context.device)  # cuda:LOCAL_RANK
    segmenter = load_model(args.checkpoint, device=device, **options)
    if args.coco is not None:
        return run_coco(args, segmenter, out)
    classes = segmenter.classes
    name = args.benchmark or BENCHMARK_OF_CLASSES.get(classes.name)
    if name is None:
        raise InputError(f"{args.checkpoint}: class list {classes.name!r} has no benchmark; pass --benchmark")
    remap = name == "matterport3d21" and classes.name == "matterport3d"
    if not remap and BENCHMARK_OF_CLASSES.get(classes.name) != name:
        raise InputError(f"--benchmark {name}: the checkpoint predicts {classes.name!r} classes "
                         f"(expected --benchmark {BENCHMARK_OF_CLASSES.get(classes.name, '?')})")
    benchmark = get_benchmark(name)
    gt_dirs = {kind: data / f"{GT_PREFIX[name]}_{kind}" for kind in ("instance", "semantic")}
    scenes = _scenes(data, args.split)[: args.max_scenes]
    for scene in scenes:
        for kind, folder in gt_dirs.items():
            if not (folder / f"{scene}.txt").is_file():
                raise InputError(f"{folder / (scene + '.txt')}: {kind} ground truth of {scene} not found")
    predictions = out / "predictions"
    out.mkdir(parents=True, exist_ok=True)
    mine = scenes[context.rank::context.world_size]  # scene i runs on rank i % world
    failure = None
    try:
        _run_scenes(args, segmenter, data, mine, predictions, out / _rank_timing(context), remap, context.rank)
    except BaseException as error:  # noqa: BLE001 (the other ranks must not wait forever)
        if not context.distributed:
            raise
        failure = error
    if context.distributed:
        failed = torch.zeros(context.world_size, dtype=torch.int64)
        failed[context.rank] = int(failure is not None)
        all_reduce_sum(failed)  # the barrier: every rank has written its scenes (or failed)
        if failure is not None:
            raise failure
        if int(failed.sum()):
            ranks = failed.nonzero()[:, 0].tolist()
            raise InputError(f"evaluate: rank(s) {', '.join(map(str, ranks))} failed (see their errors); "
                             f"rerun to resume, finished scenes are kept")
        if not context.is_main:
            return 0
    _merge_timing(out, scenes, context.world_size)
    instance, semantic = InstanceEvaluator(benchmark), SemanticEvaluator(benchmark)
    for scene_id in scenes:
        gt = read_int_file(gt_dirs["instance"] / f"{scene_id}.txt")
        masks, label_ids, scores = read_instance_prediction_arrays(
            predictions / "instance", scene_id, len(gt), benchmark=benchmark, expected="one per vertex")
        instance.add(scene_id, gt, masks, label_ids, scores)
        gt_semantic = read_int_file(gt_dirs["semantic"] / f"{scene_id}.txt")
        semantic.add(scene_id, gt_semantic, read_int_file(predictions / "semantic" / f"{scene_id}.txt",
                                                          num_lines=len(gt_semantic)))
    results = {"instance": instance.result(), "semantic": semantic.result()}
    print(format_instance_table(results["instance"]))
    print(format_semantic_table(results["semantic"], *semantic.class_counts()))
    for kind, result in results.items():
        write_results_json(out / f"{kind}.json", result)
    print(f"{benchmark.name} on {len(scenes)} scenes of {data} ({args.split}): "
          f"mAP {results['instance']['all_ap']:.3f}, AP50 {results['instance']['all_ap_50%']:.3f}, "
          f"AP25 {results['instance']['all_ap_25%']:.3f}, mIoU {results['semantic']['miou']:.3f}; "
          f"results in {out}")
    return 0

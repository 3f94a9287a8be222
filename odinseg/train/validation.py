"""Validation during training: 3D instance AP / semantic mIoU on validation scenes, and 2D
COCO mask AP (pycocotools) on a 2D validation set.

Label sets: ``classes`` is the label set scored (the run's full class list, held-out classes
included). An open-vocabulary model is given its names (``class_names``); a closed one must
predict exactly ``classes``. With ``holdout`` names the 3D metrics also report the means over
the seen and over the held-out (zero-shot) classes.

With several processes each evaluates every G-th scene / image and rank 0 merges (the other
ranks return {}).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch

from odinseg.data.classes import ClassList, benchmark_gt_values
from odinseg.errors import InputError
from odinseg.train.augment import restrict_targets
from odinseg.train.distributed import DistributedContext


def _number(value: Any) -> float:
    return float("nan") if value is None else float(value)


def _gather(part: Any, context: DistributedContext) -> list[Any] | None:
    """Every rank's ``part`` on rank 0 (None elsewhere)."""
    if not context.distributed:
        return [part]
    import torch.distributed as dist

    parts = [None] * context.world_size if context.is_main else None
    dist.gather_object(part, parts, dst=0)
    return parts if context.is_main else None


def _class_means(per_class: dict[str, dict[str, float]], names: Sequence[str], key: str) -> float:
    values = [per_class[name][key] for name in names if name in per_class]
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(values)) if values else float("nan")


@torch.no_grad()
def validate(model: torch.nn.Module, folders: list[Path], classes: ClassList, config,
             device: torch.device, autocast: Callable[[], Any] = nullcontext,
             context: DistributedContext | None = None, *, class_names: Sequence[str] | None = None,
             holdout: Sequence[str] = (), per_scene: dict | None = None) -> dict[str, float]:
    """3D instance AP and semantic mIoU on validation scenes (no augmentation; every mesh
    vertex, or with ``data.val_target_radius`` those the views see). ``config``: the run's
    ExperimentConfig; ``class_names``: the prompt of an open-vocabulary model (None: a closed
    head predicting ``classes``); ``per_scene``: a dict filled with {scene_id: (instance
    SceneStatistics, [C, C+1] semantic confusion)} of this process's scenes, so that any
    resample of scenes can be rescored (odinseg.evaluation.bootstrap.PooledScores)."""
    from odinseg.data.scannet import read_scannet_scene
    from odinseg.evaluation import InstanceEvaluator, SemanticEvaluator
    from odinseg.evaluation.benchmarks import benchmark_for_classes
    from odinseg.evaluation.instance import scene_statistics
    from odinseg.model.batch import SceneBatch
    from odinseg.model.postprocess import decode_scene

    context = context or DistributedContext()
    benchmark = benchmark_for_classes(classes)
    label_ids = torch.tensor(classes.ids, dtype=torch.int64)
    instance_stats = []
    semantic = SemanticEvaluator(benchmark)
    was_training = model.training
    model.eval()
    for folder in folders[context.rank::context.world_size]:
        scene = read_scannet_scene(folder, frame_stride=config.data.frame_stride,
                                   image_size=config.data.image_size, inpaint_depth=config.data.inpaint_depth,
                                   label_column=config.data.label_column)
        if config.data.val_max_frames is not None and scene.num_views > config.data.val_max_frames:
            keep = np.linspace(0, scene.num_views - 1, config.data.val_max_frames).round().astype(np.int64)
            scene = scene.select_views(torch.from_numpy(keep))
        if scene.points is None or scene.instance_points is None or scene.semantic_points is None:
            raise InputError(f"validation scene {folder}: needs a labelled mesh (ply, segments, aggregation)")
        if config.data.val_target_radius > 0:  # partial scans: score what the views observe
            scene = restrict_targets(scene, config.data.val_target_radius, config.augment.target_stride)
        if not config.data.use_segments:
            scene = dataclasses.replace(scene, segments=None)
        with autocast():
            batch = SceneBatch.from_scenes([scene]).to(device)
            output = model(batch) if class_names is None else model(batch, class_names=list(class_names))
        decoded = decode_scene(output, ignore_classes=classes.stuff_classes)
        semantic_gt = scene.semantic_points.numpy()
        gt = benchmark_gt_values(semantic_gt, scene.instance_points.numpy())
        stats = scene_statistics(gt, decoded.masks.cpu().numpy(), label_ids[decoded.classes.cpu()].numpy(),
                                 decoded.scores.cpu().numpy(), benchmark, scene_id=scene.scene_id)
        instance_stats.append((scene.scene_id, stats))
        predicted = label_ids[decoded.semantic.argmax(0).cpu()].numpy()
        semantic.add(scene.scene_id, semantic_gt, predicted)
        if per_scene is not None:
            own = SemanticEvaluator(benchmark)
            own.add(scene.scene_id, semantic_gt, predicted)
            per_scene[scene.scene_id] = (stats, own.confusion)
    model.train(was_training)

    parts = _gather((instance_stats, semantic.confusion), context)
    if parts is None:
        return {}
    evaluator = InstanceEvaluator(benchmark)
    merged = sorted((item for part_stats, _ in parts for item in part_stats), key=lambda item: item[0])
    for scene_id, stats in merged:  # scene order fixed, whatever the number of processes
        evaluator.add_statistics(scene_id, stats)
    semantic.confusion = sum(confusion for _, confusion in parts)
    instance_result = evaluator.result()
    semantic_result = semantic.result()
    out = {"val/mAP": _number(instance_result["all_ap"]), "val/AP50": _number(instance_result["all_ap_50%"]),
           "val/AP25": _number(instance_result["all_ap_25%"]), "val/mIoU": _number(semantic_result["miou"])}
    if holdout:
        per_class = instance_result["classes"]
        seen = [name for name in per_class if name not in holdout]
        for prefix, names in (("seen", seen), ("unseen", list(holdout))):
            for key, suffix in (("ap", "AP"), ("ap50%", "AP50"), ("ap25%", "AP25")):
                out[f"val/{prefix}_{suffix}"] = _class_means(per_class, names, key)
    return out


# ----------------------------------------------------------------------------- 2D


def scene_frames_as_coco(folders: list[Path], classes: ClassList, config, frames_per_scene: int
                         ) -> tuple[dict, list[torch.Tensor]]:
    """A COCO instances dict (RLE masks, ids = NYU40 label ids of ``classes``' instance classes)
    of ``frames_per_scene`` evenly spaced frames of each validation scene, and their images."""
    from odinseg.data.coco import scenes_to_coco_annotations
    from odinseg.data.scannet import read_scannet_scene

    scenes = []
    for folder in folders:
        scene = read_scannet_scene(folder, frame_stride=config.data.frame_stride, image_size=config.data.image_size,
                                   load_mesh=False, label_column=config.data.label_column)
        if scene.num_views > frames_per_scene:
            keep = np.linspace(0, scene.num_views - 1, frames_per_scene).round().astype(np.int64)
            scene = scene.select_views(torch.from_numpy(keep))
        scenes.append(scene)
    return scenes_to_coco_annotations(scenes, classes)


def image_instances(model: torch.nn.Module, rgb: torch.Tensor, *, class_names: Sequence[str] | None,
                    ignore_classes: Sequence[int], topk: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Instances of one image at its own size. rgb: [3,H,W] uint8 -> (masks [K,H,W] bool,
    model classes [K], scores [K])."""
    from odinseg.model.batch import ImageBatch
    from odinseg.model.postprocess import decode_image

    batch = ImageBatch(rgb[None])
    out = model(batch) if class_names is None else model(batch, class_names=list(class_names))
    height, width = rgb.shape[1:]
    decoded = decode_image(out, (height, width), topk=topk, ignore_classes=ignore_classes, semantic=False)
    return decoded.masks.view(-1, height, width), decoded.classes, decoded.scores


@torch.no_grad()
def validate_2d(model: torch.nn.Module, gt: dict, images: Sequence[Callable[[], torch.Tensor]] | Sequence[torch.Tensor],
                category_ids: Sequence[int], device: torch.device, autocast: Callable[[], Any] = nullcontext,
                context: DistributedContext | None = None, *, class_names: Sequence[str] | None = None,
                ignore_classes: Sequence[int] = (), topk: int = 100) -> dict[str, float]:
    """COCO mask AP (``val2d/AP``, ``AP50``, ``AP75``) of the model's 2D predictions.

    gt: the COCO instances dict; images: per ``gt["images"]`` entry (same order) the image
    [3,H,W] uint8 or a function returning it; category_ids: the COCO category of each model
    class (``class_names`` order for an open-vocabulary model); predictions of classes that are
    not categories of ``gt`` are left out."""
    from odinseg.evaluation.coco import evaluate_coco, masks_to_coco_results

    context = context or DistributedContext()
    if len(images) != len(gt["images"]):
        raise InputError(f"2D validation: {len(images)} images for {len(gt['images'])} COCO image entries")
    was_training = model.training
    model.eval()
    results = []
    lookup = torch.tensor(list(category_ids), dtype=torch.int64)
    gt_categories = {cat["id"] for cat in gt["categories"]}
    scored = torch.tensor([c in gt_categories for c in category_ids])
    for index in range(context.rank, len(images), context.world_size):
        rgb = images[index]() if callable(images[index]) else images[index]
        with autocast():
            masks, classes, scores = image_instances(model, rgb.to(device), class_names=class_names,
                                                     ignore_classes=ignore_classes, topk=topk)
        keep = scored[classes.cpu()]
        results.extend(masks_to_coco_results(gt["images"][index]["id"], masks.cpu()[keep].numpy(),
                                             lookup[classes.cpu()[keep]].numpy(), scores.float().cpu()[keep].numpy()))
    model.train(was_training)
    parts = _gather(results, context)
    if parts is None:
        return {}
    stats = evaluate_coco(gt, [entry for part in parts for entry in part])
    return {"val2d/AP": stats["AP"], "val2d/AP50": stats["AP50"], "val2d/AP75": stats["AP75"]}

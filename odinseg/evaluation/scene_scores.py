"""Scores of a segmenter's results on labelled scenes (``odinseg demo``): ScanNet instance AP
and semantic mIoU in 3D, COCO mask AP of some frames segmented alone in 2D, and 95%
bootstrap intervals over the scenes.

Each scene is matched against its ground truth once; any resample of scenes is then scored
from those per-scene counts.
"""

from __future__ import annotations

import numpy as np

from odinseg.data.classes import benchmark_gt_values


def ground_truth(scene) -> tuple[np.ndarray, np.ndarray]:
    """(instance GT [M] = nyu40id * 1000 + instance (0 = none), semantic GT [M]) of a Scene."""
    semantic = scene.semantic_points.numpy()
    return benchmark_gt_values(semantic, scene.instance_points.numpy()), semantic


class SceneScores:
    """Per-scene instance statistics, semantic confusion and 2D frames: each scene is matched
    against its ground truth once, and any resample of scenes is scored from those counts."""

    def __init__(self) -> None:
        from odinseg.evaluation import scannet_benchmark

        self.benchmark = scannet_benchmark()
        self.instance_stats: dict = {}  # scene -> SceneStatistics
        self.confusion: dict = {}  # scene -> [C,C+1] semantic confusion
        self.frames_2d: dict = {}  # scene -> (categories, [(COCO image, its annotations, its results)])

    def add(self, result, scene) -> None:
        from odinseg.evaluation import SemanticEvaluator
        from odinseg.evaluation.instance import scene_statistics

        sid = scene.scene_id
        instance_gt, semantic_gt = ground_truth(scene)
        self.instance_stats[sid] = scene_statistics(instance_gt, result.masks.numpy(), result.label_ids.numpy(),
                                                    result.scores.numpy(), self.benchmark, scene_id=sid)
        semantic = SemanticEvaluator(self.benchmark)
        semantic.add(sid, semantic_gt, result.semantic.numpy())
        self.confusion[sid] = semantic.confusion

    def add_2d(self, segmenter, scene, num_frames: int) -> None:
        """Segment ``num_frames`` evenly spaced frames of ``scene`` one by one in 2D."""
        import torch

        from odinseg.data.coco import scenes_to_coco_annotations
        from odinseg.evaluation.coco import masks_to_coco_results

        keep = np.unique(np.linspace(0, scene.num_views - 1, num_frames).round().astype(np.int64))
        views = scene.select_views(torch.from_numpy(keep))
        gt, images = scenes_to_coco_annotations([views], segmenter.classes)
        categories = {c["id"] for c in gt["categories"]}
        frames = []
        for image, rgb in zip(gt["images"], images):
            found = segmenter.segment_image(rgb)
            scored = torch.tensor([int(i) in categories for i in found.label_ids.tolist()], dtype=torch.bool)
            results = masks_to_coco_results(0, found.masks[scored].numpy(), found.label_ids[scored].numpy(),
                                            found.scores[scored].numpy())
            annotations = [a for a in gt["annotations"] if a["image_id"] == image["id"]]
            frames.append((image, annotations, results))
        self.frames_2d[scene.scene_id] = (gt["categories"], frames)

    def scores_3d(self, sample) -> dict:
        """Instance and semantic results over the scenes of ``sample`` (repeats as copies)."""
        from odinseg.evaluation import InstanceEvaluator, SemanticEvaluator

        instances, semantic = InstanceEvaluator(self.benchmark), SemanticEvaluator(self.benchmark)
        for n, scene in enumerate(sample):
            instances.add_statistics(f"{scene}#{n}", self.instance_stats[scene])
            semantic.confusion += self.confusion[scene]
        return {"instance": instances.result(), "semantic": semantic.result()}

    def scores_2d(self, sample) -> dict:
        """COCO mask AP over the 2D frames of the scenes in ``sample`` (repeats as copies)."""
        from odinseg.evaluation.coco import evaluate_coco

        images, annotations, results, categories = [], [], [], []
        for scene in sample:
            categories, frames = self.frames_2d[scene]
            for image, frame_annotations, frame_results in frames:
                image_id = len(images) + 1
                images.append({**image, "id": image_id})
                annotations.extend({**a, "id": len(annotations) + k + 1, "image_id": image_id}
                                   for k, a in enumerate(frame_annotations))
                results.extend({**r, "image_id": image_id} for r in frame_results)
        return evaluate_coco({"images": images, "annotations": annotations, "categories": categories}, results)

    def headline(self, sample) -> dict[str, float]:
        """The printed scores of ``sample``: 3D AP / AP50 / AP25 / mIoU (and 2D AP50)."""
        scores = self.scores_3d(sample)
        instance, semantic = scores["instance"], scores["semantic"]
        values = {"AP": instance["all_ap"], "AP50": instance["all_ap_50%"], "AP25": instance["all_ap_25%"],
                  "mIoU": semantic["miou"]}
        if self.frames_2d:
            values["2d_AP50"] = self.scores_2d(sample)["AP50"]
        return {k: float("nan") if v is None else float(v) for k, v in values.items()}

    def result(self, resamples: int = 200) -> dict:
        """Scores of all scenes, and with several scenes their 95% bootstrap intervals."""
        import math

        from odinseg.evaluation.bootstrap import bootstrap_intervals

        scenes = list(self.instance_stats)
        metrics = self.scores_3d(scenes)
        if self.frames_2d:
            metrics["2d"] = {k: v for k, v in self.scores_2d(scenes).items() if k != "classes"}
        if len(scenes) > 1:
            intervals = bootstrap_intervals(scenes, self.headline, resamples=resamples)
            metrics["intervals_95"] = {name: [x if math.isfinite(x) else None for x in bounds]
                                       for name, bounds in intervals.items()}
        return metrics

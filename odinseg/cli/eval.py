"""``odinseg eval``: ScanNet benchmark-format files (any method's) or COCO results."""

from __future__ import annotations

import argparse

HELP = "evaluate ScanNet benchmark-format predictions (instance AP, semantic IoU) or COCO mask AP"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", required=True, choices=("instance", "semantic", "coco"),
                        help="instance: P/<scene>.txt + pred_mask/, GT class*1000+instance per vertex; "
                             "semantic: label id per vertex; coco: results JSON vs instances JSON")
    parser.add_argument("--benchmark", default="scannet",
                        help="scannet, scannet200, matterport3d, matterport3d21, s3dis, ai2thor or a .tsv "
                             "class list (columns id, name[, instance, split]); ignored for coco "
                             "(default: scannet)")
    parser.add_argument("--pred", required=True, help="prediction folder (coco: results JSON)")
    parser.add_argument("--gt", required=True, help="ground-truth folder (coco: instances JSON)")
    parser.add_argument("--json", default=None, help="write the results JSON here (NaN as null)")


def _read_gt(path):
    import numpy as np

    from odinseg.errors import InputError
    from odinseg.evaluation.scannet_format import read_int_file

    values = read_int_file(path)
    if values.size and values.min() < 0:
        line = int(np.flatnonzero(values < 0)[0]) + 1
        raise InputError(f"{path} line {line}: negative ground-truth value {values[line - 1]}")
    return values


def run(args: argparse.Namespace) -> int:
    import logging

    from tqdm import tqdm

    from odinseg.evaluation.benchmarks import get_benchmark
    from odinseg.evaluation.report import (
        format_coco_table,
        format_instance_table,
        format_semantic_table,
        write_results_json,
    )
    from odinseg.evaluation.scannet_format import (
        read_instance_prediction_arrays,
        read_int_file,
        scene_pairs,
    )

    log = logging.getLogger("odinseg.eval")
    if args.task == "coco":
        from odinseg.evaluation.coco import evaluate_coco

        result = evaluate_coco(args.gt, args.pred)
        print(format_coco_table(result))
    else:
        benchmark = get_benchmark(args.benchmark)
        pairs = scene_pairs(args.pred, args.gt)
        if args.task == "instance":
            from odinseg.evaluation.instance import InstanceEvaluator

            evaluator = InstanceEvaluator(benchmark)
            for scene_id, _, gt_path in tqdm(pairs, desc="scenes", unit="scene", disable=None):
                gt = _read_gt(gt_path)
                masks, label_ids, scores = read_instance_prediction_arrays(
                    args.pred, scene_id, len(gt), benchmark=benchmark,
                    expected=f"one per vertex, as in {gt_path}")
                evaluator.add(scene_id, gt, masks, label_ids, scores)
            result = evaluator.result()
            print(format_instance_table(result))
        else:
            from odinseg.evaluation.semantic import SemanticEvaluator

            evaluator = SemanticEvaluator(benchmark)
            for scene_id, pred_path, gt_path in tqdm(pairs, desc="scenes", unit="scene", disable=None):
                gt = _read_gt(gt_path)
                pred = read_int_file(pred_path, num_lines=len(gt), expected=f"one per vertex, as in {gt_path}")
                evaluator.add(scene_id, gt, pred)
            result = evaluator.result()
            print(format_semantic_table(result, *evaluator.class_counts()))
        log.info("evaluated %d scenes on %s", len(pairs), benchmark.name)
    if args.json:
        write_results_json(args.json, result)
    return 0

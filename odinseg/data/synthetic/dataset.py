"""Write a synthetic dataset in the ScanNet export layout (what ``odinseg synth`` does).

``DIR/`` gets: ``<scene_id>/`` per scene (``odinseg.data.scannet.write_scannet_scene``), the
label tsv ``scannetv2-labels.combined.tsv`` (id == nyu40id), ``splits/train.txt``,
``splits/val.txt`` (``round(N * val_fraction)`` scenes, at least one when N >= 2, just before
the test scenes) and, with ``test_fraction``, ``splits/test.txt`` (the last
``round(N * test_fraction)`` scenes), benchmark ground truth ``gt_instance/<scene>.txt`` and
``gt_semantic/<scene>.txt``, ``synth.json`` (seed and configuration) and ``class_counts.json``
(labelled instances per class and split). With ``stats``, ``synth_stats.json`` holds the
calibration numbers of every scene (``odinseg.data.synthetic.stats``). Every file depends on
(seed, configuration) only: reruns, any worker count, give byte-identical output.

Balanced datasets (``config.layout.balance``): scene i is a room of type
``balanced_room_type(i)`` holding every class that type can hold, so a split of n consecutive
scenes holds each class at least ``guaranteed_class_counts`` times; ``min_per_class`` refuses
splits too small for the minimum before anything is written.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from pathlib import Path

from odinseg.data.synthetic.generator import SynthConfig, generate, scene_name
from odinseg.data.synthetic.layout import ROOM_TYPES, balanced_room_type, required_classes
from odinseg.errors import InputError

logger = logging.getLogger(__name__)


def validation_scenes(num_scenes: int, val_fraction: float) -> int:
    """How many of the last scenes form the validation split."""
    if not 0.0 <= val_fraction < 1.0:
        raise InputError(f"val fraction: expected a value in [0, 1), got {val_fraction}")
    if num_scenes < 2 or val_fraction == 0:
        return 0
    return min(num_scenes - 1, max(1, round(num_scenes * val_fraction)))


def split_sizes(num_scenes: int, val_fraction: float, test_fraction: float = 0.0) -> dict[str, int]:
    """Scenes per split, in the order they are numbered: train, then val, then test."""
    if not 0.0 <= test_fraction < 1.0:
        raise InputError(f"test fraction: expected a value in [0, 1), got {test_fraction}")
    num_test = 0 if num_scenes < 2 or test_fraction == 0 else min(num_scenes - 1, max(1, round(
        num_scenes * test_fraction)))
    num_val = validation_scenes(num_scenes, val_fraction)
    if num_scenes - num_test - num_val < 1:
        raise InputError(f"val/test fractions: {val_fraction} + {test_fraction} leave no training "
                         f"scene of {num_scenes}")
    return {"train": num_scenes - num_test - num_val, "val": num_val, "test": num_test}


def guaranteed_class_counts(first: int, count: int) -> dict[str, int]:
    """Labelled instances per class that balanced scenes ``first .. first+count-1`` hold at
    least (one per room that must hold the class; walls and floor: one per room)."""
    rooms = {t: 0 for t in ROOM_TYPES}
    for index in range(first, first + count):
        rooms[balanced_room_type(index)] += 1
    counts: dict[str, int] = {}
    for room_type, n in rooms.items():
        for name in required_classes(room_type):
            counts[name] = counts.get(name, 0) + n
    return counts


def _class_counts(layout) -> dict[str, int]:
    counts: dict[str, int] = {}
    for obj in layout.objects:
        if obj.semantic:
            counts[obj.label] = counts.get(obj.label, 0) + 1
    return counts


def _write_one(task: tuple) -> tuple[dict[str, int], dict | None]:
    """Generate and write scene ``index`` (runs in worker processes too)."""
    from tqdm import tqdm

    from odinseg.data.scannet import write_benchmark_gt, write_scannet_scene
    from odinseg.data.synthetic.stats import scene_statistics

    out, index, seed, config, color_format, with_stats, frame_bar, threads = task
    out = Path(out)
    name = scene_name(index)
    bar = tqdm(total=config.num_frames, desc=name, unit="frame", leave=False, disable=not frame_bar)
    generated = generate(index, seed, config, progress=bar.update, threads=threads)
    bar.close()
    scene = generated.scene
    write_scannet_scene(scene, out / name, color_format=color_format)
    write_benchmark_gt(scene, out / "gt_instance" / f"{name}.txt", out / "gt_semantic" / f"{name}.txt")
    logger.info("wrote %s: %d views, %d points", name, scene.num_views, scene.num_points)
    stats = scene_statistics(scene, generated.raw_segments) if with_stats else None
    return _class_counts(generated.layout), stats


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def write_dataset(out: str | Path, num_scenes: int, seed: int, config: SynthConfig | None = None, *,
                  workers: int = 1, color_format: str = "png", val_fraction: float = 0.2,
                  test_fraction: float = 0.0, min_per_class: int = 0, stats: bool = False,
                  overwrite: bool = False, progress: bool = True) -> Path:
    """Generate ``num_scenes`` scenes into ``out`` (module docstring). Returns ``out``."""
    import multiprocessing

    from tqdm import tqdm

    from odinseg.data.classes import scannet20
    from odinseg.data.scannet import write_label_tsv

    config = config or SynthConfig()
    config.validate()
    if int(num_scenes) < 1:
        raise InputError(f"scenes: expected at least 1 scene, got {num_scenes}")
    if int(workers) < 1:
        raise InputError(f"workers: expected at least 1 worker process, got {workers}")
    if color_format not in ("png", "jpg"):
        raise InputError(f"color format: expected 'png' or 'jpg', got {color_format!r}")
    if not config.align_segments:
        raise InputError("align_segments: ScanNet aggregation files need segments inside one instance; "
                         "keep it on to write a dataset")
    sizes = split_sizes(int(num_scenes), float(val_fraction), float(test_fraction))
    firsts = {"train": 0, "val": sizes["train"], "test": sizes["train"] + sizes["val"]}
    if int(min_per_class) > 0:
        if not config.layout.balance:
            raise InputError("min per class: needs a balanced dataset (--balance)")
        for split, count in sizes.items():
            if count == 0:
                continue
            name, least = min(guaranteed_class_counts(firsts[split], count).items(),
                              key=lambda item: item[1])
            if least < int(min_per_class):
                raise InputError(
                    f"min per class: the {split} split's {count} scenes hold at least {least} "
                    f"{name!r}; {int(min_per_class)} per class needs {len(ROOM_TYPES)} scenes per "
                    f"instance in each split (one room of each type)")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a directory")
    names = [scene_name(i) for i in range(int(num_scenes))]
    for name in names:
        folder = out / name
        if folder.exists() and any(folder.iterdir()):
            if not overwrite:
                raise InputError(f"{folder}: already exists; pass --overwrite to replace it")
            shutil.rmtree(folder)
    out.mkdir(parents=True, exist_ok=True)
    write_label_tsv(out / "scannetv2-labels.combined.tsv", scannet20())
    (out / "splits").mkdir(exist_ok=True)
    for split, count in sizes.items():
        if split != "test" or count:
            chosen = names[firsts[split]:firsts[split] + count]
            (out / "splits" / f"{split}.txt").write_text("".join(f"{n}\n" for n in chosen))
    with open(out / "synth.json", "w", encoding="utf-8") as file:
        json.dump({"seed": int(seed), "num_scenes": int(num_scenes), "color_format": color_format,
                   "val_fraction": float(val_fraction), "test_fraction": float(test_fraction),
                   "min_per_class": int(min_per_class), "config": dataclasses.asdict(config)},
                  file, indent=1, sort_keys=True)
        file.write("\n")
    workers = min(int(workers), int(num_scenes))
    # one process: two render threads; several: one thread each (the processes fill the cores)
    tasks = [(str(out), i, int(seed), config, color_format, stats, progress and workers == 1,
              2 if workers == 1 else 1) for i in range(int(num_scenes))]
    bar = tqdm(total=len(tasks), desc="synthetic scenes", unit="scene", disable=not progress)
    results: list[tuple[dict[str, int], dict | None]] = []
    if workers == 1:
        for task in tasks:
            results.append(_write_one(task))
            bar.update(1)
    else:
        context = multiprocessing.get_context("spawn")
        with context.Pool(workers, initializer=_init_worker) as pool:
            for result in pool.imap(_write_one, tasks):
                results.append(result)
                bar.update(1)
            # let the workers exit on their own: the context manager's terminate() kills them
            # holding semaphores, which the resource tracker then reports as leaked
            pool.close()
            pool.join()
    bar.close()
    write_class_counts(out / "class_counts.json", [counts for counts, _ in results], sizes,
                       int(min_per_class))
    if stats:
        with open(out / "synth_stats.json", "w", encoding="utf-8") as file:
            json.dump({"scenes": [scene for _, scene in results]}, file, indent=1, sort_keys=True)
            file.write("\n")
    return out


def write_class_counts(path: Path, per_scene: list[dict[str, int]], sizes: dict[str, int],
                       min_per_class: int) -> dict:
    """``class_counts.json``: labelled instances per ScanNet-20 class in each split, and the
    classes below ``min_per_class`` (none when the minimum was met)."""
    from odinseg.data.classes import scannet20

    names = list(scannet20().names)
    splits, start = {}, 0
    for split, count in sizes.items():
        if count == 0:
            continue
        totals = {name: 0 for name in names}
        for counts in per_scene[start:start + count]:
            for name, n in counts.items():
                totals[name] = totals.get(name, 0) + n
        splits[split] = {"scenes": count, "instances": totals}
        start += count
    below = {split: [n for n, c in info["instances"].items() if c < min_per_class]
             for split, info in splits.items()} if min_per_class > 0 else {}
    record = {"min_per_class": min_per_class, "splits": splits,
              "below_minimum": {k: v for k, v in below.items() if v}}
    with open(path, "w", encoding="utf-8") as file:
        json.dump(record, file, indent=1)
        file.write("\n")
    return record

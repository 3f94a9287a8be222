"""What every ``odinseg prepare`` dataset shares: the scene runner (worker processes, a
progress bar, resume, failures named and skipped), atomic writes, and the files of the
ScanNet-style layout that training and evaluation read (docs/design.md#data-on-disk).

A scene is written into ``OUT/.partial/<scene>`` and renamed into place last, after its
ground-truth files (each written to a temporary name and renamed): a finished scene is
complete, an interrupted one leaves only ``.partial``, and a rerun skips finished scenes.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from odinseg.data.classes import LABEL_DIVISOR, benchmark_gt_values
from odinseg.errors import InputError

PARTIAL = ".partial"
LABEL_TSV = "scannetv2-labels.combined.tsv"


@dataclass(frozen=True)
class FrameOptions:
    """The frames a preparation writes: frame_skip: keep frames 0, k, 2k, ...; image_size: (H, W)
    of colour, depth and labels (None: the release's own size). Each dataset's options derive
    from this one with its own defaults."""

    frame_skip: int = 1
    image_size: tuple[int, int] | None = None

    def validate(self) -> None:
        """InputError unless ``frame_skip`` >= 1 and ``image_size`` is None or (H, W), both >= 8."""
        if int(self.frame_skip) < 1:
            raise InputError(f"--frame-skip: expected an integer >= 1, got {self.frame_skip}")
        if self.image_size is not None and (len(self.image_size) != 2 or min(self.image_size) < 8):
            raise InputError(f"--image-size: expected H W >= 8, got {self.image_size}")


def resize_nearest(image: np.ndarray, hw: Sequence[int]) -> np.ndarray:
    """OpenCV INTER_NEAREST resize to (H, W) (the official exports' resampler for depth and labels)."""
    if tuple(image.shape[:2]) == tuple(hw):
        return image
    return cv2.resize(image, (int(hw[1]), int(hw[0])), interpolation=cv2.INTER_NEAREST)


def scaled_intrinsics(K: np.ndarray, source_hw: Sequence[int], hw: Sequence[int]) -> np.ndarray:
    """K (3x3 or 4x4) of an image of size ``source_hw`` for the same camera at ``hw``: rows
    scaled by the size ratios, as the official ODIN readers scale theirs."""
    out = np.array(K, dtype=np.float64)
    out[0, :3] *= hw[1] / source_hw[1]
    out[1, :3] *= hw[0] / source_hw[0]
    return out


def save_matrix(path: Path, matrix: np.ndarray) -> None:
    """A 4x4 matrix (a 3x3 K is padded with the identity) as text, 9 significant digits."""
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape == (3, 3):
        padded = np.eye(4)
        padded[:3, :3] = matrix
        matrix = padded
    np.savetxt(path, matrix.reshape(4, 4), fmt="%.9g")


def write_ints_atomic(path: Path, values: np.ndarray) -> None:
    """One integer per line, written to a temporary name and renamed into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")
    partial.write_text("".join(f"{int(v)}\n" for v in np.asarray(values).tolist()))
    os.replace(partial, path)


def write_benchmark_files(out: Path, prefix: str, scene: str, semantic: np.ndarray, instance: np.ndarray) -> None:
    """``OUT/<prefix>_instance/<scene>.txt`` (label * 1000 + instance, 0 = none) and
    ``OUT/<prefix>_semantic/<scene>.txt`` (label), one line per vertex."""
    if instance.max(initial=0) >= LABEL_DIVISOR:
        raise InputError(f"{scene}: instance id {instance.max()} does not fit label*{LABEL_DIVISOR}+instance")
    write_ints_atomic(out / f"{prefix}_instance" / f"{scene}.txt", benchmark_gt_values(semantic, instance))
    write_ints_atomic(out / f"{prefix}_semantic" / f"{scene}.txt", semantic)


def write_label_table(path: Path, rows: Sequence[tuple[int, str, int]]) -> None:
    """A label tsv with ScanNet's columns: per row ``(id, raw_category, nyu40id)`` (the reader
    maps a raw label through it; ``id`` is the fine class, ``nyu40id`` the coarse one)."""
    from odinseg.data.scannet import TSV_COLUMNS

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as file:
        writer = csv.writer(file, delimiter="\t", lineterminator="\n")
        writer.writerow(TSV_COLUMNS)
        for label_id, name, nyu40 in rows:
            row = {"id": label_id, "raw_category": name, "category": name, "count": 0,
                   "nyu40id": nyu40 if nyu40 else "", "nyuClass": name}
            writer.writerow([row.get(column, "") for column in TSV_COLUMNS])


def write_points_and_annotations(folder: Path, scene: str, xyz: np.ndarray, rgb: np.ndarray | None,
                                 segments: np.ndarray, groups: Sequence[dict]) -> None:
    """The mesh-side files of a ScanNet-layout scene: ``<scene>_vh_clean_2.ply`` (vertices
    only), ``..segs.json`` (``segIndices`` per vertex) and ``<scene>.aggregation.json``
    (``groups``: objectId, label, segments)."""
    from odinseg.data.scannet import aggregation_path, mesh_path, segs_path, write_mesh

    write_mesh(mesh_path(folder, scene), np.asarray(xyz, dtype=np.float32),
               None if rgb is None else np.asarray(rgb, dtype=np.uint8), None)
    with open(segs_path(folder, scene), "w", encoding="utf-8") as file:
        json.dump({"sceneId": scene, "segIndices": np.asarray(segments).astype(int).tolist()}, file)
    with open(aggregation_path(folder, scene), "w", encoding="utf-8") as file:
        json.dump({"sceneId": scene, "appId": "odinseg", "segGroups": [
            {"id": n, "objectId": int(g["objectId"]), "label": str(g["label"]),
             "segments": [int(s) for s in g["segments"]]} for n, g in enumerate(groups)],
            "segmentsFile": segs_path(folder, scene).name}, file)


def point_groups(instance: np.ndarray, semantic: np.ndarray, names: Mapping[int, str]) -> list[dict]:
    """Aggregation groups with one segment per point: instance k (> 0) -> objectId k - 1,
    label = the class name of its points (their first point's: one class per instance)."""
    groups = []
    order = np.argsort(instance, kind="stable")
    values, starts = np.unique(instance[order], return_index=True)
    bounds = [*starts[1:], len(order)]
    for value, start, stop in zip(values.tolist(), starts.tolist(), bounds):
        if value <= 0:
            continue
        members = order[start:stop]
        groups.append({"objectId": value - 1, "label": names[int(semantic[members[0]])],
                       "segments": members.tolist()})
    return groups


def start_partial(out: Path, scene: str) -> Path:
    """An empty ``OUT/.partial/<scene>`` (an interrupted run's leftovers removed)."""
    partial = out / PARTIAL / scene
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    return partial


def finish_partial(out: Path, scene: str) -> None:
    """Rename ``OUT/.partial/<scene>`` into ``OUT/<scene>`` (replacing an unfinished one)."""
    target = out / scene
    if target.exists():
        shutil.rmtree(target)
    os.replace(out / PARTIAL / scene, target)


def copy_split_lists(out: Path, lists: Mapping[str, Sequence[str]]) -> None:
    """``OUT/splits/<split>.txt``, one scene per line."""
    if not lists:
        return
    (out / "splits").mkdir(parents=True, exist_ok=True)
    for split, scenes in lists.items():
        (out / "splits" / f"{split}.txt").write_text("".join(f"{s}\n" for s in scenes))


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def _run_job(job: tuple) -> tuple[str, str | None]:
    function, name, out, args = job
    try:
        function(*args)
        return name, None
    except (InputError, OSError, ValueError, KeyError, RuntimeError, zipfile.BadZipFile) as error:
        shutil.rmtree(out / PARTIAL / name, ignore_errors=True)
        return name, _first_line(error)


def run_scenes(function: Callable, jobs: Sequence[tuple[str, tuple]], out: Path, *, done: Callable[[str], bool],
               workers: int = 1, desc: str = "preparing", progress: bool = True) -> dict:
    """Run ``function(*args)`` for each ``(scene, args)`` of ``jobs`` whose ``done(scene)`` is
    False, in ``workers`` spawned processes (``function`` must be a module-level function).

    Returns ``{"prepared", "skipped", "failed": {scene: first line of its error}}``; raises
    InputError naming the failed scenes after all others are done.
    """
    from multiprocessing import get_context

    from tqdm import tqdm

    if int(workers) < 1:
        raise InputError(f"--workers: expected an integer >= 1, got {workers}")
    skipped = [name for name, _ in jobs if done(name)]
    todo = [(function, name, out, args) for name, args in jobs if name not in set(skipped)]
    prepared, failed = [], {}
    bar = tqdm(total=len(todo), desc=desc, unit="scene", disable=not progress or not todo)
    pool = None
    if int(workers) == 1 or len(todo) <= 1:
        results = map(_run_job, todo)
    else:
        pool = get_context("spawn").Pool(min(int(workers), len(todo)))
        results = pool.imap_unordered(_run_job, todo)
    try:
        for name, error in results:
            if error is None:
                prepared.append(name)
            else:
                failed[name] = error
                bar.write(f"{name}: failed: {error}")
            bar.update(1)
    finally:
        bar.close()
        if pool is not None:
            pool.close()
            pool.join()
    partial = out / PARTIAL
    if partial.is_dir() and not any(partial.iterdir()):
        partial.rmdir()
    summary = {"prepared": sorted(prepared), "skipped": skipped, "failed": dict(sorted(failed.items()))}
    if failed:
        first = next(iter(summary["failed"].items()))
        raise InputError(f"{len(failed)} of {len(jobs)} scenes failed ({', '.join(summary['failed'])}; the others "
                         f"are prepared); {first[0]}: {first[1]}")
    return summary

"""``odinseg prepare scannet RAW OUT``: the raw ScanNet release -> the layout training reads.

Input (``RAW/scans/<scene>/`` and ``RAW/scans_test/<scene>/``, or ``RAW/<scene>/``)::

    <scene>.sens                          RGB-D frames, poses, calibration (required)
    <scene>_vh_clean_2.ply                mesh (required)
    <scene>_vh_clean_2.0.010000.segs.json per-vertex segments (required)
    <scene>.aggregation.json              instances (or <scene>_vh_clean.aggregation.json;
                                          absent for the hidden test scenes: no ground truth)
    <scene>_2d-label-filt.zip, <scene>_2d-instance-filt.zip   optional 2D labels
    RAW/scannetv2-labels.combined.tsv     raw category -> id, nyu40id (needed with labels)
    RAW/scannetv2_{train,val,test}.txt    optional split lists (ScanNet's Tasks/Benchmark)

Output, as docs/design.md#data-on-disk (``odinseg.data.read_scannet_scene`` and training read it)::

    OUT/<scene>/color/<i>.png, depth/<i>.png (uint16 mm), pose/<i>.txt, intrinsic/*.txt,
        label-filt/<i>.png, instance-filt/<i>.png (from the zips), mesh, segs, aggregation
    OUT/scannetv2-labels.combined.tsv, OUT/splits/{train,val,test}.txt
    OUT/gt_instance/<scene>.txt, gt_semantic/<scene>.txt          ScanNet-20 (nyu40id)
    OUT/gt200_instance/<scene>.txt, gt200_semantic/<scene>.txt    ScanNet200 (the tsv id)

Frames as the official ODIN export (``data_preparation/scannet/preprocess_sens.sh``,
``reader.py`` / ``SensorData.py``): every 20th frame (0, 20, 40, ...), named by its index in
the .sens file, colour and depth resized to 480x640 with OpenCV's INTER_NEAREST, colour as
PNG, depth as 16-bit PNG; poses as stored (``-inf`` where tracking was lost: readers skip
those frames). The intrinsic files describe the written images: ``intrinsic_depth.txt`` and
``intrinsic_color.txt`` are the .sens calibrations scaled to the output size.

Benchmark ground truth per mesh vertex (ScanNet's ``export_train_mesh_for_evaluation.py``):
instance file ``label * 1000 + objectId + 1`` (0 = unannotated), semantic file the label, with
label = ``nyu40id`` (ScanNet-20) or the tsv ``id`` (ScanNet200).

Scenes run in parallel worker processes with a progress bar. Each scene is written into
``OUT/.partial/<scene>`` and renamed into place last, after its ground-truth files (each
written to a temporary name and renamed): a finished scene is complete, an interrupted one
leaves only ``.partial``, and a rerun skips finished scenes. A scene that fails is named and
skipped; the others are prepared, then the command reports the failures (non-zero exit).
"""

from __future__ import annotations

import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from odinseg.data.prepare.common import (
    LABEL_TSV,
    FrameOptions,
    finish_partial,
    resize_nearest,
    run_scenes,
    save_matrix,
    scaled_intrinsics,
    start_partial,
    write_benchmark_files,
)
from odinseg.errors import InputError

FRAME_SKIP = 20  # official ODIN export: every 20th frame
IMAGE_SIZE = (480, 640)  # (H, W) of the official export, colour and depth
SPLITS = {"train": "scannetv2_train.txt", "val": "scannetv2_val.txt", "test": "scannetv2_test.txt"}
# (folder, tsv column) of each benchmark's ground truth
BENCHMARK_GT = (("gt", "nyu40id"), ("gt200", "id"))


@dataclass(frozen=True)
class PrepareOptions(FrameOptions):
    """scannet frames (:class:`FrameOptions`) at the official export's size by default."""

    frame_skip: int = FRAME_SKIP
    image_size: tuple[int, int] = IMAGE_SIZE


def raw_files(folder: Path) -> dict[str, Path | None]:
    """The raw files of one scene folder (None: optional and absent); InputError naming the
    first required file that is missing."""
    name = folder.name
    files: dict[str, Path | None] = {
        "sens": folder / f"{name}.sens",
        "mesh": folder / f"{name}_vh_clean_2.ply",
        "segs": folder / f"{name}_vh_clean_2.0.010000.segs.json",
    }
    for path in files.values():
        if not path.is_file():
            raise InputError(f"{path}: missing (a raw ScanNet scene needs its .sens, "
                             "_vh_clean_2.ply and _vh_clean_2.0.010000.segs.json)")
    candidates = [folder / f"{name}.aggregation.json", folder / f"{name}_vh_clean.aggregation.json"]
    files["aggregation"] = next((p for p in candidates if p.is_file()), None)
    for key in ("label-filt", "instance-filt"):
        path = folder / f"{name}_2d-{key}.zip"
        files[key] = path if path.is_file() else None
    return files


def find_raw_scenes(raw: Path) -> list[Path]:
    """Scene folders of a raw release: ``scans/`` and ``scans_test/`` when present, else the
    folders directly in ``raw`` (sorted by name)."""
    if not raw.is_dir():
        raise InputError(f"{raw}: raw ScanNet folder not found")
    bases = [raw / sub for sub in ("scans", "scans_test") if (raw / sub).is_dir()] or [raw]
    scenes = sorted((p for base in bases for p in base.iterdir() if p.is_dir() and not p.name.startswith(".")),
                    key=lambda p: p.name)
    if not scenes:
        raise InputError(f"{raw}: no scene folders (expected scans/<scene>/<scene>.sens, ...)")
    return scenes


def _export_frames(sens: Path, out: Path, options: PrepareOptions) -> list[int]:
    """color/, depth/, pose/, intrinsic/ of the kept frames; returns their indices."""
    from odinseg.data.sens import iter_sens_frames, read_sens_header

    header = read_sens_header(sens)
    if header.num_frames == 0:
        raise InputError(f"{sens}: .sens file has no frames")
    if header.depth_shift != 1000.0:
        raise InputError(f"{sens}: depth_shift {header.depth_shift:g}, expected 1000 (depth pngs in millimetres)")
    for sub in ("color", "depth", "pose", "intrinsic"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    hw = tuple(int(x) for x in options.image_size)
    indices = []
    for _, frame in iter_sens_frames(sens, frame_stride=options.frame_skip):
        Image.fromarray(np.ascontiguousarray(resize_nearest(frame.color, hw))).save(out / "color" / f"{frame.index}.png")
        Image.fromarray(np.ascontiguousarray(resize_nearest(frame.depth, hw))).save(out / "depth" / f"{frame.index}.png")
        save_matrix(out / "pose" / f"{frame.index}.txt", frame.camera_to_world)
        indices.append(frame.index)
    save_matrix(out / "intrinsic" / "intrinsic_color.txt",
                 scaled_intrinsics(header.intrinsic_color, header.color_size, hw))
    save_matrix(out / "intrinsic" / "intrinsic_depth.txt",
                 scaled_intrinsics(header.intrinsic_depth, header.depth_size, hw))
    save_matrix(out / "intrinsic" / "extrinsic_color.txt", header.extrinsic_color)
    save_matrix(out / "intrinsic" / "extrinsic_depth.txt", header.extrinsic_depth)
    return indices


def _export_2d_labels(archive: Path, kind: str, indices: list[int], out: Path, hw: tuple[int, int]) -> None:
    """``<kind>/<i>.png`` of the kept frames from ScanNet's ``_2d-<kind>.zip``."""
    (out / kind).mkdir(parents=True, exist_ok=True)
    try:
        with zipfile.ZipFile(archive) as zipped:
            names = {Path(n).stem: n for n in zipped.namelist() if n.endswith(".png")}
            for index in indices:
                if str(index) not in names:
                    raise InputError(f"{archive}: no {kind}/{index}.png for frame {index}")
                with zipped.open(names[str(index)]) as file:
                    image = np.array(Image.open(file))
                Image.fromarray(np.ascontiguousarray(resize_nearest(image, hw))).save(out / kind / f"{index}.png")
    except zipfile.BadZipFile:
        raise InputError(f"{archive}: not a zip file") from None


def benchmark_gt(files: dict[str, Path | None], label_tsv: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{gt folder prefix: (semantic label, instance = objectId + 1)} per mesh vertex."""
    from odinseg.data.scannet import read_label_tsv, read_mesh, read_segments, vertex_labels

    xyz, _, _ = read_mesh(files["mesh"])
    segments = read_segments(files["segs"], num_vertices=len(xyz))
    out = {}
    for prefix, column in BENCHMARK_GT:
        semantic, instance = vertex_labels(segments, files["aggregation"], read_label_tsv(label_tsv, column))
        if instance.max(initial=0) >= 1000:
            raise InputError(f"{files['aggregation']}: objectId {instance.max() - 1} does not fit label*1000+instance")
        out[prefix] = (semantic, instance)
    return out


def is_prepared(scene: str, out: Path, labelled: bool) -> bool:
    """Whether a previous run finished ``scene`` (its folder and, with labels, its GT files)."""
    if not (out / scene).is_dir():
        return False
    return not labelled or all((out / f"{prefix}_{kind}" / f"{scene}.txt").is_file()
                               for prefix, _ in BENCHMARK_GT for kind in ("instance", "semantic"))


def prepare_scene(folder: Path, out: Path, label_tsv: Path | None, options: PrepareOptions) -> str:
    """Prepare one raw scene folder into ``out/<scene>`` (module docstring); returns its name."""
    name = folder.name
    files = raw_files(folder)
    if files["aggregation"] is not None and label_tsv is None:
        raise InputError(f"{files['aggregation']}: has labels but there is no {LABEL_TSV}")
    partial = start_partial(out, name)
    indices = _export_frames(files["sens"], partial, options)
    hw = tuple(int(x) for x in options.image_size)
    for kind in ("label-filt", "instance-filt"):
        if files[kind] is not None:
            _export_2d_labels(files[kind], kind, indices, partial, hw)
    shutil.copyfile(files["mesh"], partial / files["mesh"].name)
    shutil.copyfile(files["segs"], partial / files["segs"].name)
    if files["aggregation"] is not None:
        shutil.copyfile(files["aggregation"], partial / f"{name}.aggregation.json")
        for prefix, (semantic, instance) in benchmark_gt(files, label_tsv).items():
            write_benchmark_files(out, prefix, name, semantic, instance)
    finish_partial(out, name)
    return name


def prepare_scannet(raw: str | Path, out: str | Path, *, workers: int = 1, label_tsv: str | Path | None = None,
                    options: PrepareOptions | None = None, progress: bool = True) -> dict:
    """Prepare every scene of a raw ScanNet release (module docstring).

    Returns ``{"prepared": [...], "skipped": [...], "failed": {scene: message}}``; raises
    InputError naming the failed scenes after all others are done.
    """
    options = options or PrepareOptions()
    options.validate()
    raw, out = Path(raw), Path(out)
    scenes = find_raw_scenes(raw)
    tsv = Path(label_tsv) if label_tsv is not None else raw / LABEL_TSV
    if label_tsv is not None and not tsv.is_file():
        raise InputError(f"{tsv}: label tsv not found")
    tsv = tsv if tsv.is_file() else None
    out.mkdir(parents=True, exist_ok=True)
    if tsv is not None:
        shutil.copyfile(tsv, out / LABEL_TSV)
    for split, listing in SPLITS.items():
        if (raw / listing).is_file():
            (out / "splits").mkdir(exist_ok=True)
            shutil.copyfile(raw / listing, out / "splits" / f"{split}.txt")
    folders = {f.name: f for f in scenes}

    def labelled(folder: Path) -> bool:
        return any((folder / f"{folder.name}{suffix}").is_file()
                   for suffix in (".aggregation.json", "_vh_clean.aggregation.json"))

    jobs = [(f.name, (f, out, tsv, options)) for f in scenes]
    return run_scenes(prepare_scene, jobs, out, done=lambda name: is_prepared(name, out, labelled(folders[name])),
                      workers=workers, desc="preparing scannet", progress=progress)


__all__ = ["PrepareOptions", "find_raw_scenes", "prepare_scannet", "prepare_scene", "raw_files"]

"""``odinseg prepare ai2thor RAW OUT``: ODIN's AI2THOR (ProcTHOR) frames -> the layout
training reads, with a target point cloud and its ground truth.

Input: what the official generator writes (``data_preparation/ai2thor/ai2thor_datagen.py``;
the official download holds the same), one folder per house::

    RAW/scene_<n>/color/<i>.jpg     512x512 RGB, field of view 90 degrees
    RAW/scene_<n>/depth/<i>.png     uint16 millimetres
    RAW/scene_<n>/instance/<i>.png  class id * 200 + instance (0 = none; class ids 1..117)
    RAW/scene_<n>/pose/<i>.txt      4x4 camera-to-world (x right, y down, z forward; z up)

Output, scene ``scene_<n>``::

    color/, depth/, pose/ (copied), intrinsic/intrinsic_{color,depth}.txt (the 90 degree
    pinhole of ``get_ai2thor_intrinsics``: f = W / 2, principal point (W / 2, H / 2)),
    label-filt/<i>.png (class id), instance-filt/<i>.png (instance), both 16-bit
    <scene>_vh_clean_2.ply, segs.json, <scene>.aggregation.json: the target points
    OUT/gt_instance, gt_semantic, OUT/splits/{train,val}.txt (scene_0..1299 / scene_1300..1619,
    ODIN's ai2thor_{train,val}.txt), OUT/scannetv2-labels.combined.tsv (id = nyu40id = class id)

AI2THOR has no mesh; the official evaluation scores the labelled sensor points. Ours: the
target points are every frame's pixels with depth in (0, 15 m] (the official
``IGNORE_DEPTH_MAX 15``) unprojected and pooled into 2 cm voxels (mean position and colour);
a voxel takes the most frequent non-zero instance value of its pixels (ties: the smaller).
"""

from __future__ import annotations

import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from odinseg.data.classes import ai2thor
from odinseg.data.prepare.common import (
    LABEL_TSV,
    FrameOptions,
    copy_split_lists,
    finish_partial,
    point_groups,
    run_scenes,
    save_matrix,
    start_partial,
    write_benchmark_files,
    write_label_table,
    write_points_and_annotations,
)
from odinseg.errors import InputError

CLASS_MULTIPLIER = 200  # instance png value = class id * 200 + instance
FIELD_OF_VIEW = 90.0  # degrees, horizontal = vertical (square frames)
MAX_DEPTH = 15.0  # metres (the official IGNORE_DEPTH_MAX)
VOXEL = 0.02  # metres
TRAIN_SCENES = 1300  # scene_0 .. scene_1299 train, then validation
_PACK = 1 << 20


@dataclass(frozen=True)
class AI2THOROptions(FrameOptions):
    """ai2thor frames (:class:`FrameOptions`; they keep the generator's size, which the official
    intrinsics are tied to); voxel: target-point voxel size in metres."""

    voxel: float = VOXEL

    def validate(self) -> None:
        super().validate()
        if self.image_size is not None:
            raise InputError("--image-size: ai2thor keeps the generator's frames (the official intrinsics are "
                             "tied to them)")
        if not self.voxel > 0:
            raise InputError(f"voxel: expected a size > 0 m, got {self.voxel}")


def intrinsics(height: int, width: int) -> np.ndarray:
    """K [3,3] of the official 90 degree AI2THOR camera at ``height`` x ``width``."""
    if height != width:
        raise InputError(f"AI2THOR frames are square (the official intrinsics assume it), got {width}x{height}")
    f = (width / 2.0) / np.tan(np.radians(FIELD_OF_VIEW) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def _frames(folder: Path) -> list[int]:
    """Frame numbers with all four files; InputError naming the first missing file."""
    numbers = sorted(int(p.stem) for p in (folder / "color").glob("*.jpg") if p.stem.isdigit()) \
        if (folder / "color").is_dir() else []
    if not numbers:
        raise InputError(f"{folder / 'color'}: missing or empty (expected color/<i>.jpg)")
    for i in numbers:
        for sub, suffix in (("depth", "png"), ("instance", "png"), ("pose", "txt")):
            if not (folder / sub / f"{i}.{suffix}").is_file():
                raise InputError(f"{folder / sub / f'{i}.{suffix}'}: missing")
    return numbers


def _read_pose(path: Path) -> np.ndarray:
    try:
        pose = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError:
        pose = np.zeros(0)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise InputError(f"{path}: expected a finite 4x4 camera-to-world matrix")
    return pose


def _pack(cells: np.ndarray) -> np.ndarray:
    cells = cells + _PACK
    return (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]


def voxel_cloud(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], K: np.ndarray,
                voxel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xyz [M,3], rgb [M,3] uint8, instance value [M]) of the 2 cm voxels of every frame's
    pixels with depth in (0, MAX_DEPTH]; frames: (rgb [H,W,3], depth m [H,W], value [H,W],
    camera-to-world [4,4])."""
    keys, sums, colors, counts, votes = [], [], [], [], []
    for rgb, depth, value, pose in frames:
        v, u = np.nonzero((depth > 0) & (depth <= MAX_DEPTH))
        z = depth[v, u].astype(np.float64)
        camera = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
        world = camera @ pose[:3, :3].T + pose[:3, 3]
        key = _pack(np.floor(world / voxel).astype(np.int64))
        unique, inverse = np.unique(key, return_inverse=True)
        keys.append(unique)
        sums.append(np.stack([np.bincount(inverse, world[:, k], len(unique)) for k in range(3)], 1))
        colors.append(np.stack([np.bincount(inverse, rgb[v, u, k].astype(np.float64), len(unique))
                                for k in range(3)], 1))
        counts.append(np.bincount(inverse, minlength=len(unique)))
        labelled = value[v, u] > 0
        votes.append(np.stack([key[labelled], value[v, u][labelled].astype(np.int64)], 1))
    key = np.concatenate(keys)
    unique, inverse = np.unique(key, return_inverse=True)
    count = np.bincount(inverse, np.concatenate(counts).astype(np.float64), len(unique))
    xyz = np.stack([np.bincount(inverse, np.concatenate(sums)[:, k], len(unique)) for k in range(3)], 1) / count[:, None]
    rgb = np.stack([np.bincount(inverse, np.concatenate(colors)[:, k], len(unique)) for k in range(3)], 1) / count[:, None]
    value = np.zeros(len(unique), dtype=np.int64)
    vote = np.concatenate(votes) if votes else np.zeros((0, 2), dtype=np.int64)
    if len(vote):
        pairs, tally = np.unique(vote, axis=0, return_counts=True)  # sorted by key, then value
        order = np.lexsort((pairs[:, 1], -tally, pairs[:, 0]))  # per key: most votes, then smaller value
        first = order[np.r_[True, pairs[order[1:], 0] != pairs[order[:-1], 0]]]
        value[np.searchsorted(unique, pairs[first, 0])] = pairs[first, 1]
    return xyz.astype(np.float32), np.clip(np.round(rgb), 0, 255).astype(np.uint8), value


def prepare_house(folder: Path, out: Path, options: AI2THOROptions) -> str:
    """One ``scene_<n>`` folder into ``out/scene_<n>`` (module docstring)."""
    name = folder.name
    numbers = _frames(folder)[:: int(options.frame_skip)]
    classes = ai2thor()
    names = dict(zip(classes.ids, classes.names))
    partial = start_partial(out, name)
    for sub in ("color", "depth", "pose", "intrinsic", "label-filt", "instance-filt"):
        (partial / sub).mkdir()
    frames, K = [], None
    for i in numbers:
        rgb = np.array(Image.open(folder / "color" / f"{i}.jpg").convert("RGB"))
        depth_mm = np.array(Image.open(folder / "depth" / f"{i}.png"))
        value = np.array(Image.open(folder / "instance" / f"{i}.png")).astype(np.int64)
        if depth_mm.shape != rgb.shape[:2] or value.shape != rgb.shape[:2]:
            raise InputError(f"{folder / 'depth' / f'{i}.png'}: depth or instance size differs from color/{i}.jpg")
        if K is None:
            K = intrinsics(*rgb.shape[:2])
        unknown = sorted(set(np.unique(value // CLASS_MULTIPLIER).tolist()) - {0} - set(names))
        if unknown:
            raise InputError(f"{folder / 'instance' / f'{i}.png'}: class ids {unknown[:5]} are not AI2THOR classes 1..117")
        pose = _read_pose(folder / "pose" / f"{i}.txt")
        shutil.copyfile(folder / "color" / f"{i}.jpg", partial / "color" / f"{i}.jpg")
        shutil.copyfile(folder / "depth" / f"{i}.png", partial / "depth" / f"{i}.png")
        save_matrix(partial / "pose" / f"{i}.txt", pose)
        Image.fromarray((value // CLASS_MULTIPLIER).astype(np.uint16)).save(partial / "label-filt" / f"{i}.png")
        Image.fromarray((value % CLASS_MULTIPLIER).astype(np.uint16)).save(partial / "instance-filt" / f"{i}.png")
        frames.append((rgb, depth_mm.astype(np.float64) / 1000.0, value, pose))
    for file in ("intrinsic_color.txt", "intrinsic_depth.txt"):
        save_matrix(partial / "intrinsic" / file, K)
    xyz, rgb, value = voxel_cloud(frames, K, options.voxel)
    semantic, instance = value // CLASS_MULTIPLIER, value % CLASS_MULTIPLIER
    instance[semantic == 0] = 0
    write_points_and_annotations(partial, name, xyz, rgb, np.arange(len(xyz)), point_groups(instance, semantic, names))
    write_benchmark_files(out, "gt", name, semantic, instance)
    finish_partial(out, name)
    return name


def find_houses(raw: Path) -> list[Path]:
    if not raw.is_dir():
        raise InputError(f"{raw}: raw AI2THOR folder not found")
    houses = sorted((p for p in raw.iterdir() if p.is_dir() and re.fullmatch(r"scene_\d+", p.name)),
                    key=lambda p: int(p.name[6:]))
    if not houses:
        raise InputError(f"{raw}: no scene_<n>/ folders (expected scene_<n>/color/<i>.jpg, depth/, instance/, pose/)")
    return houses


def prepare_ai2thor(raw: str | Path, out: str | Path, *, workers: int = 1, options: AI2THOROptions | None = None,
                    progress: bool = True) -> dict:
    """Prepare every ``scene_<n>`` of RAW (module docstring); the summary and failure handling
    of :func:`odinseg.data.prepare.common.run_scenes`."""
    options = options or AI2THOROptions()
    options.validate()
    raw, out = Path(raw), Path(out)
    houses = find_houses(raw)
    out.mkdir(parents=True, exist_ok=True)
    classes = ai2thor()
    write_label_table(out / LABEL_TSV, [(i, n, i) for i, n in zip(classes.ids, classes.names)])
    copy_split_lists(out, {"train": [h.name for h in houses if int(h.name[6:]) < TRAIN_SCENES],
                           "val": [h.name for h in houses if int(h.name[6:]) >= TRAIN_SCENES]})
    jobs = [(h.name, (h, out, options)) for h in houses]
    return run_scenes(prepare_house, jobs, out,
                      done=lambda n: (out / n).is_dir() and (out / "gt_instance" / f"{n}.txt").is_file(),
                      workers=workers, desc="preparing ai2thor", progress=progress)


__all__ = ["AI2THOROptions", "intrinsics", "prepare_ai2thor", "voxel_cloud"]

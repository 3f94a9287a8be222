"""``odinseg prepare s3dis RAW OUT``: S3DIS (point clouds) + 2D-3D-S (posed RGB-D frames) ->
the layout training reads, as the official ODIN preparation does it.

Input (the two releases of the Stanford building dataset side by side in RAW)::

    RAW/Stanford3dDataset_v1.2/Area_<N>/<room>/Annotations/<class>_<k>.txt
        one object per file, "x y z r g b" per line (the non-aligned release: the frame the
        2D-3D-S cameras live in)
    RAW/area_<N>/data/{rgb,depth,pose}/camera_<uuid>_<roomType>_<roomNum>_frame_<j>_domain_<rgb.png|depth.png|pose.json>
        2D-3D-S frames, 1080x1080; area 5 comes as area_5a and area_5b

Output per room, scene ``area_<N>_<room>`` (lower case, the official scene names)::

    color/<i>.png, depth/<i>.png (uint16 mm), pose/<i>.txt, intrinsic/<i>.txt (per-frame K)
    <scene>_vh_clean_2.ply (the room's points), segs.json (one segment per point),
    <scene>.aggregation.json (one group per annotation file)
    OUT/gt_instance/<scene>.txt, gt_semantic/<scene>.txt, OUT/splits/{train,val}.txt
    OUT/scannetv2-labels.combined.tsv (the 13 classes: id = nyu40id = S3DIS class id)

Facts from the official code (ODIN ``data_preparation/s3dis/convert_dataset.py``:
``parse_scenes``, ``process_pose`` / ``_color`` / ``_depth``, the same steps as
``convert_dataset_raw.py``; ``s3dis_preprocessing.py`` (Mask3D's); ``get_s3dis_intrinsics``;
``S3DIS_NAME_MAP``; the ``s3dis_{train,val}.txt`` splits):
frames of a room are its pose files in natural order, numbered 0, 1, ...; colour resized to
256x256 with PIL bilinear, depth (units of 1/512 m; readings above 50 m, among them the
65535 "missing", set to 0) to millimetres, then 256x256 with PIL nearest; camera-to-world =
inverse of ``[camera_rt_matrix; 0 0 0 1]``, for area 5b first moved into area 5a's frame by
the official fixed transform; K = ``camera_k_matrix`` scaled from 1080 to the output size.
3D: the points of ``Annotations/*.txt``, class from the file-name prefix (Mask3D's map,
stairs -> clutter), id = class index + 1 (ceiling 1 .. clutter 13), one instance per file;
GT ``class * 1000 + instance``. Area 5 is the test split (``s3dis_val``), areas 1-4 and 6
train. Ours: annotation files and area 5b's frames (after 5a's) in natural order (the
official loop takes the directory order and lets 5b overwrite 5a's frame numbers).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from odinseg.data.classes import S3DIS
from odinseg.data.formats.common import natural_key
from odinseg.data.prepare.common import (
    LABEL_TSV,
    FrameOptions,
    finish_partial,
    point_groups,
    run_scenes,
    save_matrix,
    scaled_intrinsics,
    start_partial,
    write_benchmark_files,
    write_label_table,
    write_points_and_annotations,
)
from odinseg.errors import InputError

POINT_RELEASE = "Stanford3dDataset_v1.2"
IMAGE_SIZE = (256, 256)  # (H, W) of the official frames
DEPTH_UNITS = 512.0  # 2D-3D-S depth png units per metre
MAX_DEPTH = 50.0  # metres; the official preparation drops readings beyond
TEST_AREA = 5
# Mask3D's S3DIS class map (index + 1 = ODIN's class id); stairs count as clutter
CLASS_INDEX = {name: i for i, name in S3DIS.items()} | {"stairs": 13}
# area_5b's poses -> area_5a's frame (the official convert_dataset_raw.py)
AREA_5B_TO_5A = np.array([[0.0, 1.0, 0.0, -4.10], [-1.0, 0.0, 0.0, 6.25], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
FRAME_NAME = re.compile(r"camera_(?P<uuid>[^_]+)_(?P<room>[^_]+_\d+)_frame_(?P<frame>\d+)_domain_pose\.json")


@dataclass(frozen=True)
class S3DISOptions(FrameOptions):
    """s3dis frames (:class:`FrameOptions`) at the official export's size by default."""

    image_size: tuple[int, int] = IMAGE_SIZE


def scene_name(area: int, room: str) -> str:
    return f"area_{area}_{room}".lower()


def room_frames(raw: Path, area: int) -> dict[str, list[tuple[Path, bool]]]:
    """{room (``office_1``): [(pose json, from area 5b), ...]} of the 2D-3D-S folders of an area,
    each room's frames in natural order (5a's before 5b's)."""
    halves = [(f"area_{area}", False)] if area != TEST_AREA else [("area_5a", False), ("area_5b", True)]
    rooms: dict[str, list[tuple[Path, bool]]] = {}
    for folder, is_5b in halves:
        pose_dir = raw / folder / "data" / "pose"
        if not pose_dir.is_dir():
            continue
        for path in sorted(pose_dir.glob("*_domain_pose.json"), key=lambda p: natural_key(p.name)):
            match = FRAME_NAME.fullmatch(path.name)
            if match is None:
                raise InputError(f"{path}: expected camera_<uuid>_<roomType>_<roomNum>_frame_<j>_domain_pose.json")
            rooms.setdefault(match["room"], []).append((path, is_5b))
    return rooms


def _frame_file(pose: Path, modality: str) -> Path:
    path = pose.parent.parent / modality / pose.name.replace("_domain_pose.json", f"_domain_{modality}.png")
    if not path.is_file():
        raise InputError(f"{path}: missing ({modality} image of {pose.name})")
    return path


def read_pose(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(camera-to-world [4,4], K [3,3]) of a 2D-3D-S pose json."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        rt = np.asarray(data["camera_rt_matrix"], dtype=np.float64)
        K = np.asarray(data["camera_k_matrix"], dtype=np.float64)
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise InputError(f"{path}: not a 2D-3D-S pose json with camera_rt_matrix and camera_k_matrix ({error})") from None
    if rt.shape != (3, 4) or K.shape != (3, 3) or not (np.isfinite(rt).all() and np.isfinite(K).all()):
        raise InputError(f"{path}: expected a 3x4 camera_rt_matrix and a 3x3 camera_k_matrix")
    return np.linalg.inv(np.vstack([rt, [0.0, 0.0, 0.0, 1.0]])), K


def convert_depth(raw: np.ndarray) -> np.ndarray:
    """2D-3D-S depth png values -> uint16 millimetres (the official float32 steps, 0 beyond 50 m)."""
    metres = raw.astype(np.float32) / np.float32(DEPTH_UNITS)
    metres[metres > MAX_DEPTH] = 0.0
    return (metres * np.float32(1000.0)).astype(np.uint16)


def read_room_points(room: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """(xyz [M,3], rgb [M,3] uint8, semantic [M], instance [M], file names) of a room's
    ``Annotations/<class>_<k>.txt`` (natural order; instance = file number + 1)."""
    folder = room / "Annotations"
    files = sorted(folder.glob("*.txt"), key=lambda p: natural_key(p.name)) if folder.is_dir() else []
    if not files:
        raise InputError(f"{folder}: missing or empty (expected <class>_<k>.txt per object)")
    xyz, rgb, semantic, instance = [], [], [], []
    for number, path in enumerate(files):
        name = path.stem.split("_")[0]
        if name not in CLASS_INDEX:
            raise InputError(f"{path}: class {name!r} is not an S3DIS class ({', '.join(CLASS_INDEX)})")
        try:
            points = np.loadtxt(path, dtype=np.float64, ndmin=2)
        except ValueError as error:
            raise InputError(f"{path}: not 'x y z r g b' lines ({error})") from None
        if points.shape[1] != 6:
            raise InputError(f"{path}: expected 6 columns (x y z r g b), got {points.shape[1]}")
        xyz.append(points[:, :3])
        rgb.append(np.clip(points[:, 3:], 0, 255).astype(np.uint8))
        semantic.append(np.full(len(points), CLASS_INDEX[name], dtype=np.int64))
        instance.append(np.full(len(points), number + 1, dtype=np.int64))
    return (np.concatenate(xyz), np.concatenate(rgb), np.concatenate(semantic), np.concatenate(instance),
            [p.name for p in files])


def prepare_room(room: Path, area: int, frames: list[tuple[Path, bool]], out: Path, options: S3DISOptions) -> str:
    """One room into ``out/<scene>`` (module docstring); returns the scene name."""
    name = scene_name(area, room.name)
    if not frames:
        raise InputError(f"{room}: no 2D-3D-S frames of room {room.name} under area_{area}/data/pose "
                         f"({'area_5a, area_5b' if area == TEST_AREA else f'area_{area}'})")
    xyz, rgb, semantic, instance, _ = read_room_points(room)
    partial = start_partial(out, name)
    for sub in ("color", "depth", "pose", "intrinsic"):
        (partial / sub).mkdir()
    hw = tuple(int(x) for x in options.image_size)
    for index, (pose_path, is_5b) in enumerate(frames[:: int(options.frame_skip)]):
        pose, K = read_pose(pose_path)
        if is_5b:
            pose = AREA_5B_TO_5A @ pose
        with Image.open(_frame_file(pose_path, "rgb")) as image:
            color = image.convert("RGB")
            source_hw = (color.height, color.width)
            color.resize((hw[1], hw[0]), resample=Image.BILINEAR).save(partial / "color" / f"{index}.png")
        with Image.open(_frame_file(pose_path, "depth")) as image:
            depth = convert_depth(np.array(image))
        if depth.shape != source_hw:
            raise InputError(f"{_frame_file(pose_path, 'depth')}: size {depth.shape[::-1]} differs from its rgb image's")
        Image.fromarray(depth).resize((hw[1], hw[0]), resample=Image.NEAREST).save(partial / "depth" / f"{index}.png")
        save_matrix(partial / "pose" / f"{index}.txt", pose)
        save_matrix(partial / "intrinsic" / f"{index}.txt", scaled_intrinsics(K, source_hw, hw))
    groups = point_groups(instance, semantic, S3DIS)
    write_points_and_annotations(partial, name, xyz, rgb, np.arange(len(xyz)), groups)
    write_benchmark_files(out, "gt", name, semantic, instance)
    finish_partial(out, name)
    return name


def find_rooms(raw: Path) -> list[tuple[int, Path]]:
    """(area number, room folder) of every room of the point-cloud release, sorted."""
    release = raw / POINT_RELEASE
    if not release.is_dir():
        raise InputError(f"{release}: not found (a raw S3DIS folder holds {POINT_RELEASE}/Area_<N>/<room>/ "
                         "beside the 2D-3D-S area_<N>/ folders)")
    rooms = []
    for area_dir in sorted(release.glob("Area_*"), key=lambda p: natural_key(p.name)):
        if not area_dir.is_dir() or not area_dir.name[5:].isdigit():
            continue
        rooms += [(int(area_dir.name[5:]), p) for p in sorted(area_dir.iterdir(), key=lambda p: natural_key(p.name))
                  if p.is_dir()]
    if not rooms:
        raise InputError(f"{release}: no Area_<N>/<room>/ folders")
    return rooms


def prepare_s3dis(raw: str | Path, out: str | Path, *, workers: int = 1, options: S3DISOptions | None = None,
                  progress: bool = True) -> dict:
    """Prepare every room of a raw S3DIS + 2D-3D-S folder that has frames (module docstring);
    the summary and failure handling of :func:`odinseg.data.prepare.common.run_scenes`, plus
    ``without_frames``: the point-release rooms no 2D-3D-S frame belongs to (not scenes)."""
    options = options or S3DISOptions()
    options.validate()
    raw, out = Path(raw), Path(out)
    rooms = find_rooms(raw)
    frames = {area: room_frames(raw, area) for area in sorted({a for a, _ in rooms})}
    out.mkdir(parents=True, exist_ok=True)
    write_label_table(out / LABEL_TSV, [(i, n, i) for i, n in S3DIS.items()])
    names = [scene_name(area, room.name) for area, room in rooms]
    (out / "splits").mkdir(exist_ok=True)
    for split, keep in (("train", lambda a: a != TEST_AREA), ("val", lambda a: a == TEST_AREA)):
        (out / "splits" / f"{split}.txt").write_text(
            "".join(f"{n}\n" for n, (a, room) in zip(names, rooms) if keep(a) and frames[a].get(room.name)))
    jobs = [(name, (room, area, frames[area][room.name], out, options))
            for name, (area, room) in zip(names, rooms) if frames[area].get(room.name)]
    summary = run_scenes(prepare_room, jobs, out,
                         done=lambda n: (out / n).is_dir() and (out / "gt_instance" / f"{n}.txt").is_file(),
                         workers=workers, desc="preparing s3dis", progress=progress)
    # rooms without 2D-3D-S frames are no official scenes (nothing to feed the model)
    summary["without_frames"] = [n for n, (a, room) in zip(names, rooms) if not frames[a].get(room.name)]
    return summary


__all__ = ["S3DISOptions", "convert_depth", "prepare_s3dis", "read_pose", "read_room_points"]

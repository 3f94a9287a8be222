"""``odinseg prepare matterport3d RAW OUT``: the Matterport3D release -> one scene per region
in the layout training reads, as the official ODIN preparation does it.

Input, per house (``RAW/v1/scans/<house>/``, ``RAW/scans/<house>/`` or ``RAW/<house>/``), the
release's zips (or the same folders already extracted, ``<house>/<kind>/`` or
``<house>/<house>/<kind>/``)::

    undistorted_color_images.zip      <pano>_i<camera>_<yaw>.jpg, 1280x1024
    undistorted_depth_images.zip      <pano>_d<camera>_<yaw>.png, uint16, 0.25 mm units
    undistorted_camera_parameters.zip <house>.conf: intrinsics_matrix / scan lines
    house_segmentations.zip           panorama_to_region.txt: "<n> <pano> <region> <label>"
    region_segmentations.zip          region<r>.ply, region<r>.vsegs.json, region<r>.semseg.json

Output, scene ``<house>_region<r>`` (the official names)::

    color/<i>.jpg, depth/<i>.png (uint16 mm), pose/<i>.txt, intrinsic/<i>.txt (per-frame K)
    <scene>_vh_clean_2.ply (the region mesh), segs.json (its vsegs), <scene>.aggregation.json
    OUT/gt_instance, gt_semantic    the 160 ODIN classes (ids 1..160)
    OUT/gt21_instance, gt21_semantic the 21 ScanNet-style classes (NYU40 ids)
    OUT/scannetv2-labels.combined.tsv (raw label -> id = ODIN class, nyu40id = 21-class id),
    OUT/splits/{train,val}.txt (the official houses)

Facts (Matterport3D ``data_organization.md``; ODIN ``data_preparation/matterport3d/
process_matterport.py``, ``process_matterport_3d.py``, ``get_matterport_intrinsics``,
``MATTERPORT_CLASS_LABELS`` / ``MATTERPORT_ALL_CLASSES_TO_21``): a region's frames are all
images of the panoramas ``panorama_to_region.txt`` puts in it (region -1 dropped), in natural
order, numbered 0, 1, ...; frames at 640x512 (the official RGB-D data's size); depth / 4 to
millimetres; the .conf camera looks down -z with +y up and pixel origin bottom-left, so
camera-to-world gets its y and z axes negated (OpenCV) and cy becomes H - cy; 3D from the
region mesh, its per-vertex segments (``vsegs.json``) and ``semseg.json`` groups, a group's raw
``label`` matched against the 160 class names (others unannotated), instance = group id + 1.
Ours: the resize (colour bilinear, depth nearest; the official RGB-D export is not published).
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from odinseg.data.classes import matterport3d, matterport3d_houses, matterport3d_to_nyu40
from odinseg.data.formats.common import natural_key
from odinseg.data.prepare.common import (
    LABEL_TSV,
    FrameOptions,
    copy_split_lists,
    finish_partial,
    resize_nearest,
    run_scenes,
    save_matrix,
    scaled_intrinsics,
    start_partial,
    write_benchmark_files,
    write_label_table,
)
from odinseg.errors import InputError

IMAGE_SIZE = (512, 640)  # (H, W) of the official frames
DEPTH_UNITS_PER_MM = 4.0  # 0.25 mm per png unit
KINDS = ("undistorted_color_images", "undistorted_depth_images", "undistorted_camera_parameters",
         "house_segmentations", "region_segmentations")
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class MatterportOptions(FrameOptions):
    """matterport3d frames (:class:`FrameOptions`) at the official export's size by default."""

    image_size: tuple[int, int] = IMAGE_SIZE


class HouseFiles:
    """The files of one kind (``undistorted_color_images``, ...) of a house: its zip or its
    extracted folder. ``names()`` are file names inside the kind's folder."""

    def __init__(self, house: Path, kind: str):
        self.where = house / f"{kind}.zip"
        self.zip: zipfile.ZipFile | None = None
        self.folder: Path | None = None
        self.members: dict[str, str] = {}
        if self.where.is_file():
            try:
                self.zip = zipfile.ZipFile(self.where)
            except zipfile.BadZipFile:
                raise InputError(f"{self.where}: not a zip file") from None
            self.members = {Path(n).name: n for n in self.zip.namelist() if not n.endswith("/")
                            and Path(n).parent.name == kind}
            return
        for folder in (house / kind, house / house.name / kind):
            if folder.is_dir():
                self.folder, self.where = folder, folder
                self.members = {p.name: p.name for p in folder.iterdir() if p.is_file()}
                return
        raise InputError(f"{house / (kind + '.zip')}: missing (a Matterport3D house needs {', '.join(KINDS)})")

    def close(self) -> None:
        if self.zip is not None:
            self.zip.close()

    def names(self) -> list[str]:
        return sorted(self.members, key=natural_key)

    def read(self, name: str) -> bytes:
        if name not in self.members:
            raise InputError(f"{self.where}: no {name}")
        if self.zip is not None:
            return self.zip.read(self.members[name])
        return (self.folder / name).read_bytes()


def read_conf(text: str, where: str) -> dict[str, tuple[str, np.ndarray, np.ndarray]]:
    """{colour image name: (depth image name, K [3,3], camera-to-world [4,4] as stored)} of an
    undistorted_camera_parameters ``.conf`` (each ``scan`` takes the last ``intrinsics_matrix``)."""
    K, scans = None, {}
    for number, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if parts and parts[0] == "scan" and K is None:
            raise InputError(f"{where} line {number}: scan before any intrinsics_matrix")
        try:
            if parts and parts[0] == "intrinsics_matrix":
                K = np.array([float(v) for v in parts[1:10]]).reshape(3, 3)
            elif parts and parts[0] == "scan":
                scans[parts[2]] = (parts[1], K, np.array([float(v) for v in parts[3:19]]).reshape(4, 4))
        except (ValueError, IndexError):
            raise InputError(f"{where} line {number}: expected 'intrinsics_matrix' + 9 numbers or "
                             "'scan <depth> <color>' + 16 numbers") from None
    if not scans:
        raise InputError(f"{where}: no scan lines")
    return scans


def read_panorama_regions(text: str, where: str) -> dict[int, list[str]]:
    """{region: [panorama uuid, ...]} of ``panorama_to_region.txt`` (region -1 dropped)."""
    regions: dict[int, list[str]] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < 3 or not parts[2].lstrip("-").isdigit():
            raise InputError(f"{where} line {number}: expected '<n> <panorama> <region> <label>'")
        if int(parts[2]) >= 0 and parts[1] not in regions.setdefault(int(parts[2]), []):
            regions[int(parts[2])].append(parts[1])
    return regions


def _json(data: bytes, where: str) -> dict:
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        try:  # some semseg files carry a bad "\o" escape (ODIN's loader repairs it the same way)
            return json.loads(data.decode("utf-8").replace(r"\o", r"\\o"))
        except (UnicodeDecodeError, ValueError) as error:
            raise InputError(f"{where}: not valid JSON ({error})") from None


def region_labels(semseg: dict, num_vertices: int, segments: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """(class id [M] of the 160, instance [M] = group id + 1, aggregation groups) of a region."""
    ids = dict(zip(matterport3d().names, matterport3d().ids))
    semantic = np.zeros(num_vertices, dtype=np.int64)
    instance = np.zeros(num_vertices, dtype=np.int64)
    groups = []
    for number, group in enumerate(semseg.get("segGroups", [])):
        try:
            label, group_id, group_segments = str(group["label"]), int(group["id"]), [int(s) for s in group["segments"]]
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{where}: segGroups[{number}] needs id, label and a segments list") from None
        if label not in ids:
            continue
        members = np.isin(segments, group_segments)
        semantic[members] = ids[label]
        instance[members] = group_id + 1
        groups.append({"id": len(groups), "objectId": group_id, "label": label, "segments": group_segments})
    return semantic, instance, groups


def prepare_region(house: Path, region: int, panoramas: list[str], out: Path, options: MatterportOptions) -> str:
    """One region of a house into ``out/<house>_region<r>`` (module docstring)."""
    name = f"{house.name}_region{region}"
    files = {kind: HouseFiles(house, kind) for kind in KINDS}
    try:
        _write_region(name, files, house, region, panoramas, out, options)
    finally:
        for handle in files.values():
            handle.close()
    return name


def _write_region(name: str, files: dict[str, HouseFiles], house: Path, region: int, panoramas: list[str],
                  out: Path, options: MatterportOptions) -> None:
    conf_name = f"{house.name}.conf"
    scans = read_conf(files["undistorted_camera_parameters"].read(conf_name).decode("utf-8", "replace"),
                      f"{files['undistorted_camera_parameters'].where}/{conf_name}")
    colors = [n for n in files["undistorted_color_images"].names() if n.split("_")[0] in set(panoramas)]
    if not colors:
        raise InputError(f"{files['undistorted_color_images'].where}: no images of region {region}'s panoramas")
    seg = files["region_segmentations"]
    mesh, vsegs, semseg = (f"region{region}.ply", f"region{region}.vsegs.json", f"region{region}.semseg.json")
    partial = start_partial(out, name)
    for sub in ("color", "depth", "pose", "intrinsic"):
        (partial / sub).mkdir()
    hw = tuple(int(x) for x in options.image_size)
    for index, color_name in enumerate(colors[:: int(options.frame_skip)]):
        if color_name not in scans:
            raise InputError(f"{conf_name}: no scan line for {color_name}")
        depth_name, K, pose = scans[color_name]
        color = np.array(Image.open(io.BytesIO(files["undistorted_color_images"].read(color_name))).convert("RGB"))
        depth = np.array(Image.open(io.BytesIO(files["undistorted_depth_images"].read(depth_name))))
        if depth.shape != color.shape[:2]:
            raise InputError(f"{depth_name}: size {depth.shape[::-1]} differs from {color_name}'s")
        source_hw = color.shape[:2]
        color = cv2.resize(color, (hw[1], hw[0]), interpolation=cv2.INTER_LINEAR) if source_hw != hw else color
        Image.fromarray(color).save(partial / "color" / f"{index}.jpg", quality=95)
        depth_mm = (resize_nearest(depth, hw).astype(np.float32) / DEPTH_UNITS_PER_MM).astype(np.uint16)
        Image.fromarray(depth_mm).save(partial / "depth" / f"{index}.png")
        K = scaled_intrinsics(K, source_hw, hw)
        K[1, 2] = hw[0] - K[1, 2]  # pixel origin bottom-left -> top-left
        save_matrix(partial / "intrinsic" / f"{index}.txt", K)
        save_matrix(partial / "pose" / f"{index}.txt", pose @ OPENGL_TO_OPENCV)
    from odinseg.data.scannet import aggregation_path, mesh_path, read_mesh, segs_path

    (mesh_path(partial, name)).write_bytes(seg.read(mesh))
    xyz, _, _ = read_mesh(mesh_path(partial, name))
    segments = np.asarray(_json(seg.read(vsegs), f"{seg.where}/{vsegs}").get("segIndices", []), dtype=np.int64)
    if len(segments) != len(xyz):
        raise InputError(f"{seg.where}/{vsegs}: {len(segments)} segIndices but {mesh} has {len(xyz)} vertices")
    semantic, instance, groups = region_labels(_json(seg.read(semseg), f"{seg.where}/{semseg}"), len(xyz), segments,
                                               f"{seg.where}/{semseg}")
    segs_path(partial, name).write_text(json.dumps({"sceneId": name, "segIndices": segments.tolist()}))
    aggregation_path(partial, name).write_text(json.dumps({"sceneId": name, "segGroups": groups}))
    to21 = matterport3d_to_nyu40()
    semantic21 = np.array([to21.get(int(c), 0) for c in range(int(semantic.max(initial=0)) + 1)])[semantic]
    write_benchmark_files(out, "gt", name, semantic, instance)
    write_benchmark_files(out, "gt21", name, semantic21, np.where(semantic21 > 0, instance, 0))
    finish_partial(out, name)


def find_houses(raw: Path) -> list[Path]:
    """House folders of a raw release (``v1/scans/``, ``scans/`` or RAW itself), sorted."""
    if not raw.is_dir():
        raise InputError(f"{raw}: raw Matterport3D folder not found")
    base = next((b for b in (raw / "v1" / "scans", raw / "scans") if b.is_dir()), raw)
    houses = sorted(p for p in base.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not houses:
        raise InputError(f"{base}: no house folders (expected <house>/undistorted_color_images.zip, ...)")
    return houses


def house_regions(house: Path) -> tuple[list[tuple[int, list[str]]], list[int]]:
    """([(region, its panoramas)] of the regions with panoramas and a region mesh (the official
    scenes: frames from the former, 3D ground truth from the latter), [regions with a mesh
    but no panorama])."""
    segmentations, regions = HouseFiles(house, "house_segmentations"), HouseFiles(house, "region_segmentations")
    try:
        panoramas = read_panorama_regions(segmentations.read("panorama_to_region.txt").decode("utf-8", "replace"),
                                          f"{segmentations.where}/panorama_to_region.txt")
        meshes = {int(m.group(1)) for n in regions.names() if (m := re.fullmatch(r"region(\d+)\.ply", n))}
    finally:
        segmentations.close()
        regions.close()
    return ([(r, panoramas[r]) for r in sorted(meshes) if panoramas.get(r)],
            [r for r in sorted(meshes) if not panoramas.get(r)])


def prepare_matterport3d(raw: str | Path, out: str | Path, *, workers: int = 1,
                         options: MatterportOptions | None = None, progress: bool = True) -> dict:
    """Prepare every region of every house (module docstring); the summary and failure
    handling of :func:`odinseg.data.prepare.common.run_scenes` (a house whose region list
    cannot be read fails as one scene named ``<house>``), plus ``without_frames``: region
    meshes no panorama belongs to (not scenes)."""
    options = options or MatterportOptions()
    options.validate()
    raw, out = Path(raw), Path(out)
    houses = find_houses(raw)
    out.mkdir(parents=True, exist_ok=True)
    to21 = matterport3d_to_nyu40()
    write_label_table(out / LABEL_TSV, [(i, n, to21[i]) for i, n in zip(matterport3d().ids, matterport3d().names)])
    jobs, without_frames = [], []
    for house in houses:
        try:
            regions, meshes_only = house_regions(house)
        except InputError as error:  # fails in the runner, named by the house, with the others
            jobs.append((house.name, (str(error),)))
            continue
        jobs += [(f"{house.name}_region{r}", (house, r, panos, out, options)) for r, panos in regions]
        without_frames += [f"{house.name}_region{r}" for r in meshes_only]
    copy_split_lists(out, {split: [name for name, _ in jobs if name.split("_region")[0] in matterport3d_houses(split)]
                           for split in ("train", "val")})
    summary = run_scenes(_prepare_job, jobs, out,
                         done=lambda n: (out / n).is_dir() and (out / "gt21_instance" / f"{n}.txt").is_file(),
                         workers=workers, desc="preparing matterport3d", progress=progress)
    summary["without_frames"] = without_frames
    return summary


def _prepare_job(*args) -> None:
    """A region job, or the error of a house whose regions could not be listed."""
    if len(args) == 1:
        raise InputError(args[0])
    prepare_region(*args)


__all__ = ["MatterportOptions", "prepare_matterport3d", "read_conf", "read_panorama_regions"]

"""ScanNet export layout: read a scene folder into a :class:`Scene`, write one back.

Layout of ``<scene>/`` (docs/design.md#data-on-disk; ``<i>`` = integer frame number)::

    color/<i>.jpg|.png          colour, any size
    depth/<i>.png               uint16, depth_scale units per metre (1000: millimetres)
    pose/<i>.txt                4x4 camera-to-world
    intrinsic/intrinsic_depth.txt, intrinsic_color.txt   4x4 (or 3x3) pinhole K
    intrinsic/<i>.txt           optional per-frame K of the depth image (cameras that differ
                                per frame: Matterport3D's three, S3DIS); overrides the above
    label-filt/<i>.png          optional, 16-bit label-tsv ``id`` per pixel
    instance-filt/<i>.png       optional, 8/16-bit objectId + 1 per pixel (0 = none)
    <scene>_vh_clean_2.ply      optional mesh: vertices x y z, red green blue (nx ny nz)
    <scene>_vh_clean_2.0.010000.segs.json   per-vertex ``segIndices``
    <scene>.aggregation.json    ``segGroups``: id, objectId, label, segments

Views come out at the depth resolution: colour (e.g. ScanNet's 1296x968) is resized to the
depth size (640x480), labels with nearest neighbour. K is ``intrinsic_depth.txt`` (the depth
image's own camera, which is what unprojection needs); without it ``intrinsic_color.txt``
scaled from the colour to the depth resolution (:func:`resize_intrinsics`). ``image_size``
then resizes every view (and K) once more. Frames whose pose is not finite (ScanNet marks
lost tracking with ``-inf``) are skipped with one warning.

Vertex ground truth follows ScanNet's ``export_train_mesh_for_evaluation.py``: a vertex's
semantic label is the label-tsv value (``nyu40id`` by default) of the raw ``label`` of the
segGroup holding its segment, its instance is that group's ``objectId + 1``; 0 = unannotated.
"""

from __future__ import annotations

import csv
import json
import os
import stat
import time
import warnings
from collections import OrderedDict
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from odinseg.data.classes import LABEL_DIVISOR, NYU40, ClassList, benchmark_gt_values
from odinseg.data.depth import inpaint_depth as inpaint_depth_frames
from odinseg.data.images import PNG16_MODES, open_image, read_color_image, read_png16
from odinseg.data.scene import Scene, invalid_pose_views, resize_image, resize_intrinsics
from odinseg.errors import InputError

LABEL_TSV_NAME = "scannetv2-labels.combined.tsv"
# Column order of ScanNet's scannetv2-labels.combined.tsv.
TSV_COLUMNS = ("id", "raw_category", "category", "count", "nyu40id", "eigen13id", "nyuClass",
               "nyu40class", "eigen13class", "ModelNet40", "ModelNet10", "ShapeNetCore55",
               "synsetoffset", "wnsynsetid", "wnsynsetkey", "mpcat40", "mpcat40index")
COLOR_SUFFIXES = (".jpg", ".jpeg", ".png")


MESH_SUFFIX = "_vh_clean_2.ply"


def scene_name(folder: Path) -> str:
    """The scene name of a ScanNet-layout folder: the folder's own name, or, for a folder its
    user renamed (``my_scan/`` holding ``scene0011_00_vh_clean_2.ply``), the prefix of the one
    ``*_vh_clean_2.ply`` inside (InputError when there are several)."""
    if (folder / f"{folder.name}{MESH_SUFFIX}").is_file():
        return folder.name
    meshes = sorted(path.name for path in folder.glob(f"*{MESH_SUFFIX}"))
    if len(meshes) > 1:
        raise InputError(f"{folder}: several meshes ({', '.join(meshes[:4])}); expected one "
                         f"<scene>{MESH_SUFFIX} (move the others out, or pass --no-mesh)")
    return meshes[0].removesuffix(MESH_SUFFIX) if meshes else folder.name


def mesh_path(folder: Path, name: str | None = None) -> Path:
    return folder / f"{name or scene_name(folder)}{MESH_SUFFIX}"


def segs_path(folder: Path, name: str | None = None) -> Path:
    return folder / f"{name or scene_name(folder)}_vh_clean_2.0.010000.segs.json"


def aggregation_path(folder: Path, name: str | None = None) -> Path:
    return folder / f"{name or scene_name(folder)}.aggregation.json"


# ----------------------------------------------------------------------------- files


def read_label_image(path: Path) -> np.ndarray:
    """8- or 16-bit single-channel label PNG -> [H,W] int32."""
    image = open_image(path)
    if image.mode not in (*PNG16_MODES, "L", "I"):
        raise InputError(f"{path}: label png must be single-channel 8/16-bit, got PIL mode {image.mode}")
    return np.asarray(image).astype(np.int32)


def read_matrix(path: Path, shapes: tuple[tuple[int, int], ...] = ((4, 4),)) -> np.ndarray:
    """Whitespace-separated matrix text file -> float64 array of one of ``shapes``."""
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy warns on empty files; the shape check reports it
            matrix = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as error:
        raise InputError(f"{path}: not a numeric matrix ({error})") from None
    if matrix.shape not in shapes:
        expected = " or ".join(f"{h}x{w}" for h, w in shapes)
        raise InputError(f"{path}: expected a {expected} matrix, got shape {list(matrix.shape)}")
    return matrix


def read_intrinsics_file(path: Path) -> np.ndarray:
    """A 3x3 or 4x4 pinhole K file -> K [3,3] float64, checked: finite, fx and fy > 0, no skew
    row (InputError naming the file otherwise)."""
    K = read_matrix(path, ((3, 3), (4, 4)))[:3, :3]
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{path}: expected a pinhole K with finite, positive focal lengths fx, fy, "
                         f"got fx={K[0, 0]:g} fy={K[1, 1]:g}")
    if np.abs(K[2] - (0, 0, 1)).max() > 1e-6 or abs(K[1, 0]) > 1e-6:
        raise InputError(f"{path}: expected K = fx s cx / 0 fy cy / 0 0 1, got last rows "
                         f"{K[1].tolist()} {K[2].tolist()}")
    return K


# Frame listings of folders, reused while a folder's mtime is unchanged: a training sample reads
# a few frames of a scene, and listing its frame folders again would cost more than reading them.
_LISTINGS: OrderedDict[tuple[Path, tuple[str, ...]], tuple[int, dict[int, Path]]] = OrderedDict()
_MAX_LISTED_FILES = 100_000  # about 25 MB per process, the oldest listings go first
# a listing taken this soon after the folder's last change is not kept: a coarse file-system
# clock could give a change made right after the listing the same mtime (git's "racy" entries)
_RACY_NS = 2_000_000_000


def _frame_files(directory: Path, suffixes: tuple[str, ...]) -> dict[int, Path]:
    """{frame number: file} for files named ``<int><suffix>`` in ``directory``."""
    try:
        status = os.stat(directory)
    except OSError:
        status = None
    if status is None or not stat.S_ISDIR(status.st_mode):
        raise InputError(f"{directory}: folder not found")
    mtime_ns = status.st_mtime_ns
    key = (directory, suffixes)
    cached = _LISTINGS.get(key)
    if cached is not None and cached[0] == mtime_ns:
        _LISTINGS.move_to_end(key)
        return dict(cached[1])
    listed_ns = time.time_ns()
    files: dict[int, Path] = {}
    for name in os.listdir(directory):  # names as strings: pathlib per entry costs more
        stem, suffix = os.path.splitext(name)
        if suffix.lower() not in suffixes or not stem.isdigit():
            continue
        index = int(stem)
        if index in files:
            raise InputError(f"{directory}: frame {index} appears twice ({files[index].name}, {name})")
        files[index] = directory / name
    if listed_ns - mtime_ns > _RACY_NS:
        _LISTINGS[key] = (mtime_ns, dict(files))
        while sum(len(listing) for _, listing in _LISTINGS.values()) > _MAX_LISTED_FILES:
            _LISTINGS.popitem(last=False)
    return files


# ----------------------------------------------------------------------------- label tsv


def _read_tsv_rows(path: Path) -> list[dict[str, str]]:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: label tsv not found")
    with open(path, newline="", encoding="utf-8") as file:
        reader = csv.DictReader(file, delimiter="\t")
        missing = {"id", "raw_category", "nyu40id"} - set(reader.fieldnames or ())
        if missing:
            raise InputError(f"{path}: label tsv lacks columns {sorted(missing)} (expected ScanNet's header)")
        return list(reader)


def _tsv_int(path: Path, row_number: int, row: dict[str, str], column: str) -> int:
    value = (row.get(column) or "").strip()
    if value == "":
        return 0  # ScanNet leaves some mappings empty: unlabelled
    try:
        return int(value)
    except ValueError:
        raise InputError(f"{path}: line {row_number}: {column} {value!r} is not an integer") from None


def read_label_tsv(path: str | Path, label_column: str = "nyu40id") -> dict[str, int]:
    """ScanNet label tsv -> {raw_category: label} with label = ``label_column`` (nyu40id or id)."""
    path = Path(path)
    rows = _read_tsv_rows(path)
    return {row["raw_category"]: _tsv_int(path, n + 2, row, label_column) for n, row in enumerate(rows)}


def read_label_id_map(path: str | Path, label_column: str = "nyu40id") -> dict[int, int]:
    """ScanNet label tsv -> {tsv id (the value in label-filt pngs): label}."""
    path = Path(path)
    rows = _read_tsv_rows(path)
    return {_tsv_int(path, n + 2, row, "id"): _tsv_int(path, n + 2, row, label_column)
            for n, row in enumerate(rows)}


def write_label_tsv(path: str | Path, classes_or_mapping: ClassList | Mapping[int, str]) -> Path:
    """Write a tsv with ScanNet's columns, one row per class with ``id == nyu40id`` = class id
    and ``raw_category`` = ``category`` = class name (what the writer puts in aggregation files)."""
    if isinstance(classes_or_mapping, ClassList):
        items = list(zip(classes_or_mapping.ids, classes_or_mapping.names))
    else:
        items = [(int(k), str(v)) for k, v in classes_or_mapping.items()]
    names = [name for _, name in items]
    if len(set(names)) != len(names):
        raise InputError("classes: duplicate class names cannot be told apart in a label tsv")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as file:
        writer = csv.writer(file, delimiter="\t", lineterminator="\n")
        writer.writerow(TSV_COLUMNS)
        for label_id, name in items:
            row = {"id": label_id, "raw_category": name, "category": name, "count": 0,
                   "nyu40id": label_id, "nyuClass": name, "nyu40class": NYU40.get(label_id, name)}
            writer.writerow([row.get(column, "") for column in TSV_COLUMNS])
    return path


def _find_label_tsv(folder: Path, label_tsv: str | Path | None) -> Path:
    if label_tsv is not None:
        path = Path(label_tsv)
        if not path.is_file():
            raise InputError(f"{path}: label tsv not found")
        return path
    for candidate in (folder / LABEL_TSV_NAME, folder.parent / LABEL_TSV_NAME):
        if candidate.is_file():
            return candidate
    raise InputError(f"{folder}: has labels but no {LABEL_TSV_NAME} in it or its parent; "
                     "pass label_tsv=PATH (or load_labels=False)")


# ----------------------------------------------------------------------------- mesh + annotations


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """PLY mesh -> (xyz [M,3] float32, rgb [M,3] uint8 | None, normals [M,3] float32 | None).

    Normals: the file's nx ny nz when present, else area-weighted face normals when the mesh
    has faces (vertices on no face get 0), else None.
    """
    from plyfile import PlyData

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: mesh not found")
    try:
        ply = PlyData.read(str(path))
        vertex = ply["vertex"].data
    except Exception as error:  # plyfile raises many types on corrupt input
        raise InputError(f"{path}: unreadable or truncated PLY ({type(error).__name__}: {error})") from None
    names = set(vertex.dtype.names or ())
    if not {"x", "y", "z"} <= names:
        raise InputError(f"{path}: PLY vertices lack x, y, z")
    xyz = np.stack([vertex["x"], vertex["y"], vertex["z"]], 1).astype(np.float32)
    rgb = (np.stack([vertex["red"], vertex["green"], vertex["blue"]], 1).astype(np.uint8)
           if {"red", "green", "blue"} <= names else None)
    normals = None
    if {"nx", "ny", "nz"} <= names:
        normals = np.stack([vertex["nx"], vertex["ny"], vertex["nz"]], 1).astype(np.float32)
    elif "face" in ply and ply["face"].count:
        normals = _vertex_normals(path, xyz, ply["face"].data)
    return xyz, rgb, normals


def _vertex_normals(path: Path, xyz: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals of a polygon mesh (polygons fan-triangulated)."""
    field = "vertex_indices" if "vertex_indices" in faces.dtype.names else faces.dtype.names[0]
    polygons = faces[field]
    lengths = np.fromiter((len(p) for p in polygons), dtype=np.int64, count=len(polygons))
    if (lengths == 3).all():
        triangles = np.stack(polygons).astype(np.int64)  # [F,3]
    else:
        triangles = np.array([(p[0], p[i], p[i + 1]) for p in polygons for i in range(1, len(p) - 1)],
                             dtype=np.int64).reshape(-1, 3)
    if triangles.size and (triangles.min() < 0 or triangles.max() >= len(xyz)):
        raise InputError(f"{path}: face vertex index out of range [0, {len(xyz)})")
    p = xyz.astype(np.float64)
    face_normals = np.cross(p[triangles[:, 1]] - p[triangles[:, 0]], p[triangles[:, 2]] - p[triangles[:, 0]])
    normals = np.zeros_like(p)
    for corner in range(3):  # |cross| = 2 * area: area weighting for free
        np.add.at(normals, triangles[:, corner], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0).astype(np.float32)


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        with open(path, encoding="utf-8") as file:
            data = json.load(file)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise InputError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object")
    return data


def read_segments(path: str | Path, num_vertices: int | None = None) -> np.ndarray:
    """``segs.json`` -> segIndices [M] int64 (checked against the mesh's vertex count)."""
    path = Path(path)
    data = _read_json(path)
    if "segIndices" not in data:
        raise InputError(f"{path}: no 'segIndices' key")
    try:
        segments = np.asarray(data["segIndices"], dtype=np.int64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{path}: 'segIndices' must be a list of integers") from None
    if num_vertices is not None and len(segments) != num_vertices:
        raise InputError(f"{path}: {len(segments)} segIndices but the mesh has {num_vertices} vertices")
    return segments


def vertex_labels(segments: np.ndarray, aggregation_file: str | Path,
                  label_map: Mapping[str, int]) -> tuple[np.ndarray, np.ndarray]:
    """(semantic [M], instance [M]) int64 from per-vertex segments and an aggregation file.

    As ScanNet's export: labels are applied per raw label (in order of first appearance, all
    its groups' segments), instances per group as ``objectId + 1``; later groups win overlaps.
    """
    path = Path(aggregation_file)
    data = _read_json(path)
    groups = data.get("segGroups")
    if not isinstance(groups, list):
        raise InputError(f"{path}: no 'segGroups' list")
    object_segments: dict[int, list[int]] = {}
    label_segments: dict[str, list[int]] = {}
    for number, group in enumerate(groups):
        try:
            object_id = int(group["objectId"]) + 1
            label = str(group["label"])
            group_segments = [int(s) for s in group["segments"]]
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{path}: segGroups[{number}] needs objectId, label and a segments list") from None
        object_segments[object_id] = group_segments
        label_segments.setdefault(label, []).extend(group_segments)
    known = set(np.unique(segments).tolist())
    semantic = np.zeros(len(segments), dtype=np.int64)
    instance = np.zeros(len(segments), dtype=np.int64)
    for label, group_segments in label_segments.items():
        if label not in label_map:
            raise InputError(f"{path}: label {label!r} is not a raw_category of the label tsv")
        missing = set(group_segments) - known
        if missing:
            raise InputError(f"{path}: segments {sorted(missing)[:10]} of label {label!r} are not in segs.json")
        semantic[np.isin(segments, group_segments)] = label_map[label]
    for object_id, group_segments in object_segments.items():
        instance[np.isin(segments, group_segments)] = object_id
    return semantic, instance


# ----------------------------------------------------------------------------- reader


def check_read_options(frame_stride: int, max_frames: int | None, image_size: tuple[int, int] | None,
                depth_scale: float) -> tuple[int, int] | None:
    if int(frame_stride) < 1:
        raise InputError(f"frame_stride: expected an integer >= 1, got {frame_stride}")
    if max_frames is not None and int(max_frames) < 1:
        raise InputError(f"max_frames: expected an integer >= 1 or None, got {max_frames}")
    if not depth_scale > 0:
        raise InputError(f"depth_scale: expected depth-image units per metre > 0, got {depth_scale}")
    if image_size is None:
        return None
    size = tuple(int(s) for s in image_size)
    if len(size) != 2 or min(size) < 1:
        raise InputError(f"image_size: expected (height, width) of positive integers, got {image_size}")
    return size  # type: ignore[return-value]


def _read_intrinsics(folder: Path) -> tuple[np.ndarray, bool]:
    """(K [3,3], whether it is the depth camera's) from intrinsic_depth.txt, else intrinsic_color.txt."""
    for name, is_depth in (("intrinsic_depth.txt", True), ("intrinsic_color.txt", False)):
        path = folder / "intrinsic" / name
        if path.is_file():
            return read_intrinsics_file(path), is_depth
    raise InputError(f"{folder / 'intrinsic'}: needs intrinsic_depth.txt or intrinsic_color.txt")


def _read_frame_intrinsics(folder: Path, frame_ids: list[int]) -> tuple[np.ndarray, bool]:
    """(K [V,3,3] from ``intrinsic/<i>.txt`` of every frame, True) when the folder has per-frame
    files, else :func:`_read_intrinsics`; a frame without its file is an InputError."""
    per_frame = _frame_files(folder / "intrinsic", (".txt",)) if (folder / "intrinsic").is_dir() else {}
    if not per_frame:
        return _read_intrinsics(folder)
    missing = [i for i in frame_ids if i not in per_frame]
    if missing:
        raise InputError(f"{folder / 'intrinsic'}: per-frame intrinsics but no {missing[0]}.txt for frame {missing[0]}")
    return np.stack([read_intrinsics_file(per_frame[i]) for i in frame_ids]), True


def check_registered(color_hw: tuple[int, int], depth_hw: tuple[int, int], name: str) -> None:
    """Colour of another aspect ratio than its depth frame cannot be resized onto it
    (ScanNet's 1296x968 colour on 640x480 depth differs by 0.4%)."""
    from odinseg.data.formats.common import ASPECT_TOLERANCE

    color_aspect, depth_aspect = color_hw[1] / color_hw[0], depth_hw[1] / depth_hw[0]
    if abs(color_aspect / depth_aspect - 1) > ASPECT_TOLERANCE:
        raise InputError(f"{name}: colour {color_hw[1]}x{color_hw[0]} and depth {depth_hw[1]}x{depth_hw[0]} "
                         "have different aspect ratios; expected colour registered with its depth frame "
                         "(a photo rotated by its EXIF orientation, or depth from another camera?)")


def assemble_scene(views: list[dict], intrinsics: np.ndarray, *, image_size: tuple[int, int] | None,
                   inpaint_depth: bool, source: str, **scene_fields) -> Scene:
    """Stack per-frame views into a Scene at one resolution.

    views[i]: ``color`` [h,w,3] uint8 (any size), ``depth`` [H,W] float32 metres, ``pose``
    [4,4], ``frame_id``, optional ``semantic`` / ``instance`` [*,*] int32 (any size);
    intrinsics: K [3,3] or per view [V,3,3] at the depth resolution H, W. Colour and labels are resized to the
    depth size, then everything to ``image_size`` when given. Inpainting runs on the final
    depth; frames without any depth reading are listed in one warning and left empty.
    """
    depth_hw = views[0]["depth"].shape
    for view in views:
        check_registered(view["color"].shape[:2], view["depth"].shape, f"{source}: frame {view['frame_id']}")
    out_hw = image_size or depth_hw
    K = resize_intrinsics(intrinsics, depth_hw, out_hw)
    num_views = len(views)
    rgb = np.empty((num_views, *out_hw, 3), dtype=np.uint8)  # [V,H,W,3]
    depth = np.empty((num_views, *out_hw), dtype=np.float32)
    labels = {name: np.empty((num_views, *out_hw), dtype=np.int64)
              for name in ("semantic", "instance") if name in views[0]}
    for v, view in enumerate(views):
        rgb[v] = resize_image(resize_image(view["color"], depth_hw, nearest=False), out_hw, nearest=False)
        depth[v] = resize_image(view["depth"], out_hw, nearest=True)
        for name, stack in labels.items():
            stack[v] = resize_image(resize_image(view[name], depth_hw, nearest=True), out_hw, nearest=True)
    frame_ids = [int(view["frame_id"]) for view in views]
    if inpaint_depth:
        empty = [v for v in range(num_views) if not (depth[v] > 0).any()]
        if empty:
            warnings.warn(f"{source}: frames {[frame_ids[v] for v in empty]} have no depth reading; "
                          "left empty (nothing to inpaint from)", stacklevel=3)
        filled = [v for v in range(num_views) if v not in set(empty)]
        if filled:
            depth[filled] = inpaint_depth_frames(depth[filled])
    return Scene(
        rgb=torch.from_numpy(rgb).permute(0, 3, 1, 2).contiguous(),
        depth=torch.from_numpy(depth),
        intrinsics=torch.from_numpy(np.broadcast_to(K.astype(np.float32), (num_views, 3, 3)).copy()),
        cam_to_world=torch.from_numpy(np.stack([view["pose"] for view in views]).astype(np.float32)),
        semantic=torch.from_numpy(labels["semantic"]) if "semantic" in labels else None,
        instance=torch.from_numpy(labels["instance"]) if "instance" in labels else None,
        frame_ids=frame_ids,
        **scene_fields,
    )


def check_rigid_pose(pose: np.ndarray, path: str | Path) -> None:
    """A camera-to-world pose [4,4] must be rigid: scale or shear would warp the cloud."""
    if invalid_pose_views(torch.from_numpy(np.asarray(pose, dtype=np.float64))[None])[0]:
        singular = np.linalg.svd(pose[:3, :3], compute_uv=False)
        raise InputError(f"{path}: pose is not a rigid transform (rotation singular values "
                         f"{np.round(singular, 4).tolist()}; expected orthonormal within 1e-3, det +1, "
                         "last row 0 0 0 1)")


def select_frames(frame_ids: list[int], poses: dict[int, np.ndarray], *, max_frames: int | None,
                  source: str) -> list[int]:
    """Drop frames with non-finite poses (one warning), keep the first ``max_frames``; raises
    naming ``source`` if none is left and for finite poses that are not rigid."""
    skipped = [i for i in frame_ids if not np.isfinite(poses[i]).all()]
    if skipped:
        shown = ", ".join(map(str, skipped[:20])) + (" ..." if len(skipped) > 20 else "")
        warnings.warn(f"{source}: skipping {len(skipped)} frames with non-finite poses: {shown}", stacklevel=3)
    kept = [i for i in frame_ids if i not in set(skipped)][:max_frames]
    if not kept:
        raise InputError(f"{source}: no frame with a finite camera pose left ({len(skipped)} skipped)")
    return kept


def _scene_frames(folder: Path, frame_stride: int, max_frames: int | None,
                  frames: Sequence[int] | None = None) -> tuple[dict, dict, list[int]]:
    """(frame files by kind, poses, the frame numbers to read) of a scene folder, checked.

    frames: these frame numbers (of every ``frame_stride``-th), in this order; only their poses
    are read. None: every ``frame_stride``-th frame with a finite pose, at most ``max_frames``.
    """
    files = {name: _frame_files(folder / name, suffixes)
             for name, suffixes in (("color", COLOR_SUFFIXES), ("depth", (".png",)), ("pose", (".txt",)))}
    all_ids = set().union(*files.values())
    for name, found in files.items():
        missing = sorted(all_ids - set(found))
        if missing:
            counts = ", ".join(f"{n}/ {len(f)}" for n, f in files.items())
            raise InputError(f"{folder / name}: mismatched frame counts ({counts}); "
                             f"frames {missing[:10]} missing here")
    if not all_ids:
        raise InputError(f"{folder / 'color'}: no frames (expected color/<i>.jpg, depth/<i>.png, pose/<i>.txt)")
    candidates = sorted(all_ids)[:: int(frame_stride)]
    if frames is None:
        poses = {i: read_matrix(files["pose"][i]) for i in candidates}
        frame_ids = select_frames(candidates, poses, max_frames=max_frames, source=str(folder))
    else:
        frame_ids = [int(i) for i in frames]
        unknown = sorted(set(frame_ids) - set(candidates))
        if unknown or not frame_ids or max_frames is not None:
            raise InputError(f"{folder}: frames {unknown[:10] or list(frame_ids)[:10]}: expected a non-empty list "
                             f"of the scene's frame numbers ({len(candidates)} frames at stride {frame_stride}, "
                             f"{candidates[0]}..{candidates[-1]}) and no max_frames")
        poses = {i: read_matrix(files["pose"][i]) for i in set(frame_ids)}
        for i in frame_ids:
            if not np.isfinite(poses[i]).all():
                raise InputError(f"{files['pose'][i]}: frame {i} has a non-finite pose; expected one of the "
                                 "frames with a camera pose (scannet_frame_ids lists them)")
    for i in dict.fromkeys(frame_ids):
        check_rigid_pose(poses[i], files["pose"][i])
    return files, poses, frame_ids


def scannet_frame_ids(folder: str | Path, *, frame_stride: int = 1, max_frames: int | None = None) -> list[int]:
    """The frame numbers :func:`read_scannet_scene` reads from ``folder`` with these options, in
    order (only the poses are read; the same checks)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: scene folder not found")
    check_read_options(frame_stride, max_frames, None, 1000.0)
    return _scene_frames(folder, frame_stride, max_frames)[2]


def read_scannet_points(folder: str | Path, *, load_labels: bool = True, label_tsv: str | Path | None = None,
                        label_column: str = "nyu40id") -> dict[str, torch.Tensor | None]:
    """The mesh of a ScanNet-layout scene as Scene point fields: ``points``, ``colors``,
    ``normals``, ``segments`` and (load_labels, with an aggregation file) ``semantic_points`` /
    ``instance_points`` mapped like :func:`read_scannet_scene`; {} without a mesh file."""
    folder = Path(folder)
    scene_id = scene_name(folder)
    if not mesh_path(folder, scene_id).is_file():
        return {}
    has_vertex_labels = load_labels and aggregation_path(folder, scene_id).is_file()
    raw_map = read_label_tsv(_find_label_tsv(folder, label_tsv), label_column) if has_vertex_labels else {}
    xyz, rgb, normals = read_mesh(mesh_path(folder, scene_id))
    fields: dict[str, torch.Tensor | None] = {
        "points": torch.from_numpy(xyz), "colors": None if rgb is None else torch.from_numpy(rgb),
        "normals": None if normals is None else torch.from_numpy(normals)}
    if segs_path(folder, scene_id).is_file():
        segments = read_segments(segs_path(folder, scene_id), len(xyz))
        fields["segments"] = torch.from_numpy(segments)
        if has_vertex_labels:
            semantic, instance = vertex_labels(segments, aggregation_path(folder, scene_id), raw_map)
            fields["semantic_points"] = torch.from_numpy(semantic)
            fields["instance_points"] = torch.from_numpy(instance)
    elif has_vertex_labels:
        raise InputError(f"{segs_path(folder, scene_id)}: needed by {aggregation_path(folder, scene_id).name} "
                         "but not found")
    return fields


def read_scannet_scene(
    folder: str | Path,
    *,
    frame_stride: int = 1,
    max_frames: int | None = None,
    frames: Sequence[int] | None = None,
    image_size: tuple[int, int] | None = None,
    inpaint_depth: bool = False,
    load_labels: bool = True,
    load_mesh: bool = True,
    label_tsv: str | Path | None = None,
    depth_scale: float = 1000.0,
    label_column: str = "nyu40id",
) -> Scene:
    """Read a ScanNet-layout scene folder (module docstring) into a Scene.

    frame_stride / max_frames: take every ``frame_stride``-th frame (in frame-number order),
    then at most ``max_frames`` of those with a finite pose. frames (instead of max_frames):
    only these of those frame numbers, as views in this order (repeats allowed;
    :func:`scannet_frame_ids` lists them): the same views as selecting them from the whole
    scene, reading only their files. image_size: (H, W) of the output
    views (default: the depth resolution). depth_scale: depth png units per metre.
    load_labels: per-frame ``label-filt``/``instance-filt`` and vertex labels from
    segs.json + aggregation.json, mapped through ``label_tsv`` (default: ``scannetv2-labels.
    combined.tsv`` in the folder or its parent) to ``label_column`` (``nyu40id``; ``id`` for
    ScanNet200). load_mesh: vertices (+ colours, normals, segments) as target points
    (:func:`read_scannet_points`).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: scene folder not found")
    image_size = check_read_options(frame_stride, max_frames, image_size, depth_scale)
    scene_id = scene_name(folder) if load_mesh else folder.name
    views = list(tqdm(iter_scannet_views(folder, frame_stride=frame_stride, max_frames=max_frames, frames=frames,
                                         load_labels=load_labels, label_tsv=label_tsv, depth_scale=depth_scale,
                                         label_column=label_column),
                      desc=f"reading {folder.name}", unit="frame", disable=None, leave=False))
    point_fields = read_scannet_points(folder, load_labels=load_labels, label_tsv=label_tsv,
                                       label_column=label_column) if load_mesh else {}
    return assemble_scene(views, np.stack([view["K"] for view in views]), image_size=image_size,
                          inpaint_depth=inpaint_depth, source=str(folder), scene_id=scene_id, **point_fields)


def iter_scannet_views(folder: str | Path, *, frame_stride: int = 1, max_frames: int | None = None,
                       frames: Sequence[int] | None = None, load_labels: bool = False,
                       label_tsv: str | Path | None = None, depth_scale: float = 1000.0,
                       label_column: str = "nyu40id") -> Iterator[dict]:
    """The views of a ScanNet-layout folder, read one at a time (options as
    :func:`read_scannet_scene`, which stacks them): ``color`` [h,w,3] uint8 as stored,
    ``depth`` [H,W] float32 metres, ``K`` [3,3] of the depth pixels, ``pose`` [4,4],
    ``frame_id`` and, with load_labels, ``semantic`` / ``instance`` [h,w] int32. The frame list
    and poses are checked before the first view is read; a frame repeated in ``frames`` is read
    once (the same view again)."""
    folder = Path(folder)
    check_read_options(frame_stride, max_frames, None, depth_scale)
    files, poses, frame_ids = _scene_frames(folder, frame_stride, max_frames, frames)
    intrinsics, intrinsics_at_depth = _read_frame_intrinsics(folder, frame_ids)
    label_dirs = {name: folder / sub for name, sub in (("semantic", "label-filt"), ("instance", "instance-filt"))
                  if load_labels and (folder / sub).is_dir()}
    id_map: dict[int, int] = {}
    if "semantic" in label_dirs:
        id_map = read_label_id_map(_find_label_tsv(folder, label_tsv), label_column)
    return _scannet_views(folder, files, poses, frame_ids, intrinsics, intrinsics_at_depth, label_dirs, id_map,
                          depth_scale, repeats=frames is not None)


def _scannet_views(folder: Path, files: dict, poses: dict, frame_ids: list[int], intrinsics: np.ndarray,
                   intrinsics_at_depth: bool, label_dirs: dict[str, Path], id_map: dict[int, int],
                   depth_scale: float, *, repeats: bool) -> Iterator[dict]:
    read: dict[int, dict] = {}  # frame number -> view, when frames may repeat
    color_hw = depth_hw = None
    unknown_ids: set[int] = set()
    for v, i in enumerate(frame_ids):
        if i in read:
            yield read[i]
            continue
        color = read_color_image(files["color"][i])
        raw_depth = read_png16(files["depth"][i])
        color_hw = color_hw or color.shape[:2]
        depth_hw = depth_hw or raw_depth.shape
        if color.shape[:2] != color_hw:
            raise InputError(f"{files['color'][i]}: size {color.shape[1]}x{color.shape[0]} differs from "
                             f"the first colour frame's {color_hw[1]}x{color_hw[0]}")
        if raw_depth.shape != depth_hw:
            raise InputError(f"{files['depth'][i]}: size {raw_depth.shape[1]}x{raw_depth.shape[0]} differs "
                             f"from the first depth frame's {depth_hw[1]}x{depth_hw[0]}")
        K = intrinsics[v] if intrinsics.ndim == 3 else intrinsics
        view = {"color": color, "depth": (raw_depth / np.float32(depth_scale)).astype(np.float32),
                "pose": poses[i], "frame_id": i,
                "K": K if intrinsics_at_depth else resize_intrinsics(K, color_hw, depth_hw)}
        for name, directory in label_dirs.items():
            label = read_label_image(directory / f"{i}.png")
            if name == "semantic":
                values, inverse = np.unique(label, return_inverse=True)
                unknown_ids.update(int(x) for x in values if x != 0 and x not in id_map)
                label = np.array([id_map.get(int(x), 0) for x in values], dtype=np.int32)[inverse].reshape(label.shape)
            view[name] = label
        if repeats:
            read[i] = view
        yield view
    if unknown_ids:
        warnings.warn(f"{folder / 'label-filt'}: label ids {sorted(unknown_ids)[:20]} are not in the label "
                      "tsv; those pixels are unlabelled (0)", stacklevel=2)


# ----------------------------------------------------------------------------- writer


def _label_name(label_id: int, classes: ClassList | None) -> str:
    if classes is not None and label_id in classes.ids:
        return classes.name_of(label_id)
    if label_id in NYU40:
        return NYU40[label_id]
    raise InputError(f"semantic_points: label id {label_id} has no name; give the scene a ClassList containing it")


def _write_png(path: Path, array: np.ndarray) -> None:
    Image.fromarray(array).save(path)


def _annotation_groups(scene: Scene) -> tuple[np.ndarray, list[dict]]:
    """(segments [M], segGroups) representing the scene's vertex labels in ScanNet's format."""
    semantic = scene.semantic_points.cpu().numpy()
    instance = scene.instance_points.cpu().numpy()
    bad = np.flatnonzero((semantic > 0) != (instance > 0))
    if bad.size:
        raise InputError(
            f"semantic_points/instance_points: vertex {int(bad[0])} has semantic {int(semantic[bad[0]])} and "
            f"instance {int(instance[bad[0]])}; ScanNet aggregation files label whole objects, so both must be "
            "> 0 or both 0")
    key = np.stack([semantic, instance], 1)  # [M,2]
    if scene.segments is None:
        segments = np.unique(key, axis=0, return_inverse=True)[1].reshape(-1).astype(np.int64)
    else:
        segments = scene.segments.cpu().numpy()
        pairs = np.unique(np.concatenate([segments[:, None], key], 1), axis=0)  # [P,3] unique (seg, sem, inst)
        split = np.unique(pairs[:, 0], return_counts=True)
        if (split[1] > 1).any():
            raise InputError(f"segments: segments {split[0][split[1] > 1][:10].tolist()} span several "
                             "(semantic, instance) labels; ScanNet aggregation needs each segment in one object")
    groups = []
    for number, object_id in enumerate(np.unique(instance[instance > 0]).tolist()):
        members = instance == object_id
        labels = np.unique(semantic[members])
        if len(labels) != 1:
            raise InputError(f"instance_points: instance {object_id} has several semantic labels {labels.tolist()}")
        groups.append({"id": number, "objectId": object_id - 1, "label": _label_name(int(labels[0]), scene.classes),
                       "segments": np.unique(segments[members]).tolist()})
    return segments, groups


def write_mesh(path: Path, points: np.ndarray, colors: np.ndarray | None, normals: np.ndarray | None) -> None:
    """Binary PLY of vertices: x y z (float32), red green blue (uchar), nx ny nz (float32)."""
    from plyfile import PlyData, PlyElement

    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    columns = [points[:, 0], points[:, 1], points[:, 2]]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        columns += [colors[:, 0], colors[:, 1], colors[:, 2]]
    if normals is not None:
        fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
        columns += [normals[:, 0], normals[:, 1], normals[:, 2]]
    vertex = np.empty(len(points), dtype=fields)
    for (name, _), column in zip(fields, columns):
        vertex[name] = column
    PlyData([PlyElement.describe(vertex, "vertex")], text=False).write(str(path))


def write_scannet_scene(scene: Scene, folder: str | Path, *, color_format: str = "png",
                        depth_scale: float = 1000.0) -> Path:
    """Write ``scene`` in the ScanNet layout under ``folder`` (its name is the scene id in
    file names). Colour as png (lossless, default) or jpg; depth as uint16
    ``round(depth * depth_scale)``; poses with 9 significant digits (float32-exact); one K for
    all views (intrinsic_color.txt = intrinsic_depth.txt, colour and depth share the size);
    label-filt holds the NYU40 ids themselves, so read it with a tsv whose ``id`` equals
    ``nyu40id`` (:func:`write_label_tsv`); instance-filt is 8-bit unless an id exceeds 255.
    Vertex labels become segs.json (the scene's segments, or one segment per labelled object
    without them) + aggregation.json with raw labels = class names. Returns the folder.
    """
    if color_format not in ("png", "jpg"):
        raise InputError(f"color_format: expected 'png' or 'jpg', got {color_format!r}")
    if not depth_scale > 0:
        raise InputError(f"depth_scale: expected depth-image units per metre > 0, got {depth_scale}")
    scene = scene.to("cpu")
    frame_ids = scene.frame_ids if scene.frame_ids is not None else list(range(scene.num_views))
    if len(set(frame_ids)) != len(frame_ids) or min(frame_ids) < 0:
        raise InputError(f"frame_ids: expected distinct frame numbers >= 0, got {frame_ids[:10]}")
    K = scene.intrinsics.double()
    if (K - K[:1]).abs().max() > 1e-5:
        raise InputError("intrinsics: the ScanNet layout stores one K per scene; views have different K")
    depth_units = np.round(scene.depth.double().numpy() * depth_scale)
    if depth_units.max() > 65535:
        raise InputError(f"depth: {depth_units.max() / depth_scale:.3f} m exceeds what uint16 at depth_scale "
                         f"{depth_scale:g} holds ({65535 / depth_scale:.3f} m)")
    folder = Path(folder)
    for sub in ("color", "depth", "pose", "intrinsic"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    K4 = np.eye(4)
    K4[:3, :3] = K[0].numpy()
    for name in ("intrinsic_color.txt", "intrinsic_depth.txt"):
        np.savetxt(folder / "intrinsic" / name, K4, fmt="%.9g")
    rgb = scene.rgb.permute(0, 2, 3, 1).numpy()  # [V,H,W,3]
    poses = scene.cam_to_world.numpy()
    labels = {}
    if scene.semantic is not None:
        labels["label-filt"] = scene.semantic.numpy().astype(np.uint16)
        if scene.semantic.max() > 65535:
            raise InputError("semantic: label ids above 65535 do not fit label-filt pngs")
    if scene.instance is not None:
        dtype = np.uint8 if scene.instance.max() <= 255 else np.uint16
        if scene.instance.max() > 65535:
            raise InputError("instance: instance ids above 65535 do not fit instance-filt pngs")
        labels["instance-filt"] = scene.instance.numpy().astype(dtype)
    for sub in labels:
        (folder / sub).mkdir(exist_ok=True)
    for v, frame in enumerate(frame_ids):
        image = Image.fromarray(np.ascontiguousarray(rgb[v]))
        if color_format == "jpg":
            image.save(folder / "color" / f"{frame}.jpg", quality=95)
        else:
            image.save(folder / "color" / f"{frame}.png")
        _write_png(folder / "depth" / f"{frame}.png", depth_units[v].astype(np.uint16))
        np.savetxt(folder / "pose" / f"{frame}.txt", poses[v].astype(np.float64), fmt="%.9g")
        for sub, stack in labels.items():
            _write_png(folder / sub / f"{frame}.png", stack[v])

    if scene.points is not None:
        write_mesh(mesh_path(folder, folder.name), scene.points.numpy(),
                   None if scene.colors is None else scene.colors.numpy(),
                   None if scene.normals is None else scene.normals.numpy())
        segments = None if scene.segments is None else scene.segments.numpy()
        if scene.semantic_points is not None and scene.instance_points is not None:
            segments, groups = _annotation_groups(scene)
            with open(aggregation_path(folder, folder.name), "w", encoding="utf-8") as file:
                json.dump({"sceneId": folder.name, "appId": "odinseg", "segGroups": groups,
                           "segmentsFile": segs_path(folder, folder.name).name}, file)
        elif (scene.semantic_points is None) != (scene.instance_points is None):
            raise InputError("semantic_points/instance_points: ScanNet aggregation files need both")
        if segments is not None:
            with open(segs_path(folder, folder.name), "w", encoding="utf-8") as file:
                json.dump({"sceneId": folder.name, "segIndices": segments.tolist()}, file)
    return folder


def write_benchmark_gt(scene: Scene, instance_path: str | Path | None, semantic_path: str | Path | None) -> None:
    """ScanNet benchmark ground truth, one integer per vertex: instance file
    ``semantic * 1000 + instance`` (0 where instance is 0), semantic file the label id."""
    if scene.semantic_points is None or scene.instance_points is None:
        raise InputError("scene: benchmark ground truth needs semantic_points and instance_points")
    semantic = scene.semantic_points.cpu().numpy()
    instance = scene.instance_points.cpu().numpy()
    if instance.max() >= LABEL_DIVISOR:
        raise InputError(f"instance_points: ids must stay below {LABEL_DIVISOR} for label*{LABEL_DIVISOR}+instance, "
                         f"got {instance.max()}")
    for path, values in ((instance_path, benchmark_gt_values(semantic, instance)),
                         (semantic_path, semantic)):
        if path is None:
            continue
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savetxt(path, values.astype(np.int64), fmt="%d")

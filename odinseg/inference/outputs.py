"""Files a person can look at or a benchmark can read, written from segmentation results.

One scene's output folder::

    instances.ply        points coloured by instance (grey = none); vertex fields x y z,
                         red green blue, instance (id, 0 = none), label (label id)
    semantic.ply         points coloured by predicted class; same fields
    predictions.json     per instance: id, label, score, point count, centroid, axis-aligned
                         and oriented 3D boxes (standing on the up direction); the frame the
                         model ran in (schema: docs/predictions.md)
    instances/<id>_<label>.ply   one point cloud per instance (OutputConfig.instance_plys)
    panoptic.txt         one panoptic value per target point (OutputConfig.panoptic)
    scannet/instance/    ScanNet benchmark instance files (<scene>.txt + pred_mask/)
    scannet/semantic/    <scene>.txt, one label id per target point
    overlays/<frame>.png instances drawn on the colour frames
    viewer.html          a self-contained 3D viewer (see :mod:`odinseg.inference.viewer`)

PLY files are binary little-endian with one vertex element, as MeshLab and CloudCompare read.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from odinseg.data.classes import LABEL_DIVISOR
from odinseg.data.gravity import SceneFrame, identity_frame
from odinseg.inference.palette import class_colors, color_points_by_instance
from odinseg.inference.results import ImageInstances, SceneInstances

# predictions.json schema version (docs/predictions.md); 1 was the unversioned layout, 2 had no frame
PREDICTIONS_VERSION = 3


@dataclass
class OutputConfig:
    """Deployment options for a 3D result's files, all off by default so the benchmark files
    stay protocol-exact (every instance, overlapping masks). score_threshold / min_points /
    non_overlapping: see :meth:`SceneInstances.deployable` (applied before every file is
    written, ScanNet files included); instance_plys: one PLY per instance under
    ``instances/``; panoptic: ``panoptic.txt`` and a ``panoptic`` section in predictions.json
    (things scoring >= ``panoptic_min_score``, see :meth:`SceneInstances.panoptic`)."""

    score_threshold: float = 0.0
    min_points: int = 0
    non_overlapping: bool = False
    instance_plys: bool = False
    panoptic: bool = False
    panoptic_min_score: float = 0.5


def _numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def write_point_cloud(path: str | Path, xyz, colors, **scalar_fields) -> Path:
    """Write a binary PLY point cloud.

    xyz: [N,3] float, colors: [N,3] uint8, scalar_fields: name -> [N] int (stored int32).
    """
    from plyfile import PlyData, PlyElement

    xyz = _numpy(xyz).astype(np.float32).reshape(-1, 3)
    colors = _numpy(colors).astype(np.uint8).reshape(-1, 3)
    if colors.shape[0] != xyz.shape[0]:
        raise ValueError(f"{path}: {xyz.shape[0]} points but {colors.shape[0]} colours")
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
             ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    dtype += [(name, "<i4") for name in scalar_fields]
    vertices = np.empty(xyz.shape[0], dtype=dtype)
    vertices["x"], vertices["y"], vertices["z"] = xyz.T
    vertices["red"], vertices["green"], vertices["blue"] = colors.T
    for name, values in scalar_fields.items():
        vertices[name] = _numpy(values).astype(np.int32).reshape(-1)
    path = Path(path)
    PlyData([PlyElement.describe(vertices, "vertex")], byte_order="<").write(str(path))
    return path


def _point_ids(result: SceneInstances, point_instance: np.ndarray) -> np.ndarray:
    """[M] the written id (``result.ids()``: persistent ids of a stream) of each point's
    instance index, 0 for -1 (none)."""
    ids = np.concatenate([[0], _numpy(result.ids())])
    return ids[point_instance + 1]


def write_instances_ply(result: SceneInstances, path: str | Path, min_score: float = 0.0) -> Path:
    """Points coloured by instance (instances scoring below ``min_score`` not shown); the
    ``instance`` field holds the ids of predictions.json."""
    point_instance = _numpy(result.point_instance(min_score))
    colors = color_points_by_instance(point_instance, result.num_instances)
    return write_point_cloud(path, result.points, colors, instance=_point_ids(result, point_instance),
                             label=result.semantic)


def write_semantic_ply(result: SceneInstances, path: str | Path, min_score: float = 0.0) -> Path:
    """Points coloured by their predicted class."""
    point_instance = _numpy(result.point_instance(min_score))
    return write_point_cloud(path, result.points, class_colors(_numpy(result.semantic)),
                             instance=_point_ids(result, point_instance), label=result.semantic)


def _rounded(values, digits: int = 4) -> list[float]:
    return [round(float(v), digits) + 0.0 for v in values]  # + 0.0: no -0.0


def frame_record(frame: SceneFrame | None) -> dict:
    """predictions.json's ``frame``: how the model's frame relates to the input's (identity and
    +z up for None)."""
    frame = identity_frame("") if frame is None else frame
    floor = None
    if frame.floor is not None:
        f = frame.floor
        floor = {"up": _rounded(f.up, 6), "height": round(f.height, 4), "tilt_deg": round(f.tilt_deg, 3),
                 "num_points": f.num_points, "rms_m": round(f.rms_m, 5), "support": round(f.support, 5),
                 "confident": f.confident}
    return {"aligned": frame.aligned, "up": _rounded(frame.up, 6),
            "transform": [_rounded(row, 9) for row in frame.transform], "floor": floor, "reason": frame.reason}


def scene_predictions(result: SceneInstances) -> dict:
    """The content of predictions.json for a 3D result (every instance, descending score;
    schema: docs/predictions.md)."""
    boxes = _numpy(result.boxes())
    oriented_tensor = result.oriented_boxes()
    oriented = _numpy(oriented_tensor)
    axes = _numpy(result.box_axes(oriented_tensor))
    centroids = _numpy(result.centroids())
    counts = _numpy(result.masks.sum(1))
    ids = _numpy(result.ids())
    instances = []
    for k, (label_id, name, score) in enumerate(zip(_numpy(result.label_ids), result.label_names(),
                                                    _numpy(result.scores))):
        box = obb = centroid = None
        if counts[k] > 0:
            low, high = boxes[k, :3], boxes[k, 3:]
            box = {"min": _rounded(low), "max": _rounded(high), "center": _rounded((low + high) / 2),
                   "size": _rounded(high - low)}
            obb = {"center": _rounded(oriented[k, :3]), "size": _rounded(oriented[k, 3:6]),
                   "yaw": round(float(oriented[k, 6]), 5), "axes": [_rounded(row, 6) for row in axes[k]]}
            centroid = _rounded(centroids[k])
        instances.append({"id": int(ids[k]), "label": name, "label_id": int(label_id),
                          "score": round(float(score), 5), "num_points": int(counts[k]),
                          "centroid": centroid, "box": box, "oriented_box": obb})
    semantic_ids, semantic_counts = np.unique(_numpy(result.semantic), return_counts=True)
    semantic = {(result.classes.name_of(int(i)) if int(i) in result.classes.ids else str(int(i))):
                int(c) for i, c in zip(semantic_ids, semantic_counts)}
    return {"version": PREDICTIONS_VERSION, "scene_id": result.scene_id, "mode": "3d",
            "class_list": result.classes.name,
            "num_points": result.num_points, "num_views": result.num_views,
            "num_instances": result.num_instances, "frame": frame_record(result.frame),
            "instances": instances, "semantic_points": semantic}


def image_predictions(result: ImageInstances, name: str = "") -> dict:
    """The content of predictions.json for a 2D result (boxes are pixel x0, y0, x1, y1)."""
    boxes = _numpy(result.boxes())
    areas = _numpy(result.masks.flatten(1).sum(1)) if result.num_instances else np.zeros(0)
    instances = []
    for k, (label_id, label, score) in enumerate(zip(_numpy(result.label_ids), result.label_names(),
                                                     _numpy(result.scores))):
        box = None if areas[k] == 0 else [int(v) for v in boxes[k]]
        instances.append({"id": k + 1, "label": label, "label_id": int(label_id),
                          "score": round(float(score), 5), "num_pixels": int(areas[k]), "box": box})
    height, width = result.semantic.shape
    return {"version": PREDICTIONS_VERSION, "image": name, "mode": "2d", "class_list": result.classes.name, "height": int(height),
            "width": int(width), "num_instances": result.num_instances, "instances": instances}


def write_json(path: str | Path, data: dict) -> Path:
    path = Path(path)
    path.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    return path


def write_submission(result: SceneInstances, folder: str | Path) -> dict[str, Path]:
    """ScanNet benchmark files for this scene: ``folder/instance/<scene>.txt`` (+ pred_mask/)
    and ``folder/semantic/<scene>.txt`` (one label id per target point); whitespace and
    slashes in the scene id become ``_``."""
    from odinseg.evaluation import write_instance_predictions, write_semantic_predictions

    scene_id = re.sub(r"[\s/\\]+", "_", result.scene_id)
    if not scene_id:
        raise ValueError("a ScanNet submission needs a scene id (SceneInstances.scene_id is empty)")
    folder = Path(folder)
    instance_path = write_instance_predictions(folder / "instance", scene_id, _numpy(result.masks),
                                               _numpy(result.label_ids), _numpy(result.scores))
    semantic_path = write_semantic_predictions(folder / "semantic", scene_id, _numpy(result.semantic))
    return {"instance": instance_path, "semantic": semantic_path}


def _file_label(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_") or "object"


def write_instance_plys(result: SceneInstances, folder: str | Path) -> list[Path]:
    """One binary PLY per instance with a point: ``folder/<id>_<label>.ply`` holding its
    points (x y z, their colours, or the instance colour without point colours)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    palette = color_points_by_instance(np.arange(result.num_instances), result.num_instances)
    paths = []
    for k, (instance_id, name) in enumerate(zip(_numpy(result.ids()), result.label_names())):
        mask = result.masks[k]
        if not bool(mask.any()):
            continue
        colors = (_numpy(result.colors[mask]) if result.colors is not None
                  else np.repeat(palette[k:k + 1], int(mask.sum()), 0))
        paths.append(write_point_cloud(folder / f"{int(instance_id)}_{_file_label(name)}.ply",
                                       result.points[mask], colors))
    return paths


def panoptic_summary(result: SceneInstances, values: np.ndarray) -> list[dict]:
    """predictions.json's ``panoptic`` list: one entry per segment of ``values`` [M]
    (label id * 1000 + instance id; instance 0 = stuff)."""
    segments, counts = np.unique(values[values > 0], return_counts=True)
    return [{"value": int(v), "label_id": int(v) // 1000,
             "label": result.classes.name_of(int(v) // 1000) if int(v) // 1000 in result.classes.ids
             else str(int(v) // LABEL_DIVISOR), "instance": int(v) % LABEL_DIVISOR, "num_points": int(c),
             "kind": "stuff" if int(v) % LABEL_DIVISOR == 0 else "thing"} for v, c in zip(segments, counts)]


def write_scene_outputs(result: SceneInstances, rgb, out_dir: str | Path, *, min_score: float = 0.5,
                        max_overlays: int | None = 30, viewer: bool = True,
                        submission: bool = True, config: OutputConfig | None = None) -> dict[str, Path]:
    """Write every output of one 3D result into ``out_dir`` (which must exist).

    rgb: [V,3,H,W] uint8 colour frames matching ``result.pixel_points`` (for the overlays;
    None skips them). ``min_score`` hides weaker instances in the pictures (PLY colours,
    overlays, viewer); predictions.json and the ScanNet files keep every instance, unless
    ``config`` (:class:`OutputConfig`, deployment options) drops some first.
    ``max_overlays`` frames are drawn, evenly spaced (None = all).
    """
    from odinseg.inference.overlay import draw_instances, write_png
    from odinseg.inference.viewer import write_viewer

    config = config or OutputConfig()
    result = result.deployable(score_threshold=config.score_threshold, min_points=config.min_points,
                               non_overlapping=config.non_overlapping)
    out_dir = Path(out_dir)
    predictions = scene_predictions(result)
    written = {
        "instances_ply": write_instances_ply(result, out_dir / "instances.ply", min_score),
        "semantic_ply": write_semantic_ply(result, out_dir / "semantic.ply", min_score),
    }
    if config.panoptic:
        from odinseg.evaluation import write_int_file

        values = _numpy(result.panoptic(min_score=config.panoptic_min_score))
        predictions["panoptic"] = panoptic_summary(result, values)
        written["panoptic"] = write_int_file(out_dir / "panoptic.txt", values)
    written["predictions"] = write_json(out_dir / "predictions.json", predictions)
    if config.instance_plys:
        write_instance_plys(result, out_dir / "instances")
        written["instance_plys"] = out_dir / "instances"
    if submission:
        written.update({f"scannet_{k}": v for k, v in write_submission(result, out_dir / "scannet").items()})
    if rgb is not None and result.pixel_points is not None and result.num_views:
        overlay_dir = out_dir / "overlays"
        overlay_dir.mkdir(exist_ok=True)
        views = np.arange(result.num_views)
        if max_overlays is not None and views.size > max_overlays:
            views = np.unique(np.linspace(0, views.size - 1, max_overlays).round().astype(int))
        frame_ids = result.frame_names or result.frame_ids or list(range(result.num_views))
        captions = [f"{name} {score:.2f}"
                    for name, score in zip(result.label_names(), _numpy(result.scores))]
        for v in views:
            image = _numpy(rgb[v]).transpose(1, 2, 0)
            index = result.frame_instance_map(int(v), min_score)
            drawn = draw_instances(image, _numpy(index), captions, num_instances=result.num_instances)
            write_png(overlay_dir / f"{frame_ids[v]}.png", drawn)
        written["overlays"] = overlay_dir
    if viewer:
        written["viewer"] = write_viewer(result, out_dir / "viewer.html", min_score=min_score)
    return written


def write_image_outputs(result: ImageInstances, out_dir: str | Path, *, name: str = "image",
                        min_score: float = 0.5) -> dict[str, Path]:
    """Write a 2D result: ``overlay.png``, ``instances.png`` (16-bit instance id per pixel,
    0 = none), ``semantic.png`` (16-bit label id per pixel) and ``predictions.json``."""
    from odinseg.inference.overlay import draw_instances, write_png

    out_dir = Path(out_dir)
    index = _numpy(result.instance_map(min_score))
    captions = [f"{n} {s:.2f}" for n, s in zip(result.label_names(), _numpy(result.scores))]
    image = _numpy(result.rgb).transpose(1, 2, 0)
    return {
        "overlay": write_png(out_dir / "overlay.png",
                             draw_instances(image, index, captions, num_instances=result.num_instances)),
        "instances": write_png(out_dir / "instances.png", (index + 1).astype(np.uint16)),
        "semantic": write_png(out_dir / "semantic.png", _numpy(result.semantic).astype(np.uint16)),
        "predictions": write_json(out_dir / "predictions.json", image_predictions(result, name)),
    }

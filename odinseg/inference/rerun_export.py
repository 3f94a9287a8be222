"""Record a 3D result for the rerun viewer (``rerun-sdk``, optional: ``pip install 'odinseg[rerun]'``).

One ``.rrd`` file, world z up, entities:

    world/instances      Points3D: target points coloured by instance (grey = none), class ids
    world/classes        Points3D: target points coloured by predicted class
    world/boxes          Boxes3D: oriented boxes (standing on ``result.frame.up``) of the instances scoring
                         >= min_score, labelled "<label> <id> <score>", coloured as their points
    world/trajectory     LineStrips3D: the camera centres in frame order
    world/camera         Transform3D per frame (timeline "frame" = the frame id)
    world/camera/image   Pinhole (the camera frustum) with rgb Image, DepthImage (metres) and,
                         when the result maps pixels to points, a SegmentationImage
                         ``segmentation``: the class of the instance each pixel shows

Class ids carry an AnnotationContext (names and colours of the label set) on ``world``.
Open it with ``rerun FILE.rrd``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from odinseg.data.scene import Scene
from odinseg.errors import InputError
from odinseg.inference.palette import class_color, class_colors, color_points_by_instance
from odinseg.inference.results import SceneInstances


def require_rerun(what: str = "rerun"):
    """The ``rerun`` module, or a one-line InputError naming ``what`` and the install command."""
    try:
        import rerun
    except ImportError:
        raise InputError(f"{what}: needs the rerun-sdk package (pip install 'odinseg[rerun]' "
                         "or pip install rerun-sdk)") from None
    return rerun


def _numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def write_rerun(result: SceneInstances, path: str | Path, *, scene: Scene | None = None,
                min_score: float = 0.5, max_frames: int | None = 200) -> Path:
    """Record ``result`` (and, with ``scene``, its camera frames: at most ``max_frames``,
    evenly spaced; None = all) into ``path`` (module docstring). Returns the path."""
    rr = require_rerun("--rerun")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("odinseg")
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    classes = result.classes
    rec.log("world", rr.AnnotationContext([rr.AnnotationInfo(id=int(i), label=name, color=class_color(int(i)))
                                           for i, name in zip(classes.ids, classes.names)]), static=True)
    points = _numpy(result.points).astype(np.float32)
    point_instance = _numpy(result.point_instance(min_score))
    instance_rgb = color_points_by_instance(point_instance, result.num_instances)
    semantic = _numpy(result.semantic).astype(np.int64)
    rec.log("world/instances", rr.Points3D(points, colors=instance_rgb, radii=0.01,
                                           class_ids=np.where(point_instance >= 0, _numpy(result.label_ids)[
                                               point_instance.clip(0)] if result.num_instances else 0, 0)),
            static=True)
    rec.log("world/classes", rr.Points3D(points, colors=class_colors(semantic), radii=0.01, class_ids=semantic),
            static=True)
    shown = np.nonzero((_numpy(result.scores) >= min_score) & _numpy(result.masks.any(1)))[0]
    if shown.size:
        oriented = result.oriented_boxes()
        boxes = _numpy(oriented)[shown]
        if result.frame is not None and result.frame.aligned:  # boxes stand on the floor normal
            from scipy.spatial.transform import Rotation

            rotvecs = Rotation.from_matrix(_numpy(result.box_axes(oriented))[shown].transpose(0, 2, 1)).as_rotvec()
            angles = np.linalg.norm(rotvecs, axis=1)
            axes = rotvecs / np.where(angles > 0, angles, 1.0)[:, None] + (angles == 0)[:, None] * [0.0, 0.0, 1.0]
        else:  # about +z
            angles, axes = boxes[:, 6], np.tile([0.0, 0.0, 1.0], (len(shown), 1))
        palette = color_points_by_instance(np.arange(result.num_instances), result.num_instances)
        names = result.label_names()
        ids, scores = _numpy(result.ids()), _numpy(result.scores)
        rec.log("world/boxes", rr.Boxes3D(
            centers=boxes[:, :3], half_sizes=boxes[:, 3:6] / 2,
            rotation_axis_angles=[rr.RotationAxisAngle(axis=axis.tolist(), radians=float(angle))
                                  for axis, angle in zip(axes, angles)],
            colors=palette[shown], labels=[f"{names[k]} {int(ids[k])} {scores[k]:.2f}" for k in shown],
            class_ids=_numpy(result.label_ids)[shown]), static=True)
    if scene is not None:
        _log_frames(rr, rec, result, scene, min_score, max_frames)
    rec.flush()
    rec.disconnect()
    return path


def _log_frames(rr, rec, result: SceneInstances, scene: Scene, min_score: float, max_frames: int | None) -> None:
    poses = _numpy(scene.cam_to_world).astype(np.float64)
    rec.log("world/trajectory", rr.LineStrips3D([poses[:, :3, 3]], colors=[(255, 255, 255)]), static=True)
    views = np.arange(scene.num_views)
    if max_frames is not None and views.size > max_frames:
        views = np.unique(np.linspace(0, views.size - 1, max_frames).round().astype(int))
    frame_ids = scene.frame_ids or list(range(scene.num_views))
    mapped = result.pixel_points is not None and result.num_views == scene.num_views
    for v in views.tolist():
        rec.set_time("frame", sequence=int(frame_ids[v]))
        rec.log("world/camera", rr.Transform3D(translation=poses[v, :3, 3], mat3x3=poses[v, :3, :3]))
        rec.log("world/camera/image", rr.Pinhole(image_from_camera=_numpy(scene.intrinsics[v]),
                                                 resolution=[scene.width, scene.height],
                                                 camera_xyz=rr.ViewCoordinates.RDF))
        rec.log("world/camera/image/rgb", rr.Image(_numpy(scene.rgb[v]).transpose(1, 2, 0)))
        rec.log("world/camera/image/depth", rr.DepthImage(_numpy(scene.depth[v]), meter=1.0))
        if mapped:
            index = _numpy(result.frame_instance_map(v, min_score))
            labels = np.where(index >= 0, _numpy(result.label_ids)[index.clip(0)] if result.num_instances else 0, 0)
            rec.log("world/camera/image/segmentation", rr.SegmentationImage(labels.astype(np.uint16)))

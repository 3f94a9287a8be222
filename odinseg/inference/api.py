"""Segment your own data from Python.

    import odinseg
    segmenter = odinseg.load_model()               # the shipped model (or a checkpoint folder)
    scene = odinseg.data.read_scene("capture/")    # any capture format (odinseg.data.formats)
    result = segmenter.segment_scene(scene)        # odinseg.data.Scene -> SceneInstances
    image = segmenter.segment_image(rgb)           # [H,W,3] / [3,H,W] uint8 -> ImageInstances

    # an open-vocabulary model (class_head.kind "text") segments the classes you name
    segmenter = odinseg.load_model("ckpt", class_names=["chair", "table", "lamp"])

Targets: the scene's points (mesh vertices) when it has them, else the 2 cm voxels of its
sensor point cloud (:mod:`odinseg.geometry.sensor_cloud`); superpoints from
``odinseg.geometry.segment_points`` when the scene carries no segments. Long sequences run in
passes of at most ``views_per_pass`` views (views interleaved, so every pass covers the whole
trajectory), merged on the shared target points: memory stays flat as views grow.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from odinseg import checkpoint
from odinseg.data.classes import ClassList
from odinseg.data.gravity import SceneFrame
from odinseg.data.scene import Scene, resize_image, resize_intrinsics
from odinseg.errors import InputError
from odinseg.geometry.normals import estimate_normals
from odinseg.geometry.sensor_cloud import (
    PIXEL_MATCH_DISTANCE,
    VOXEL_SIZE,
    scan_depth,
    sensor_cloud,
)
from odinseg.geometry.voxel import voxelize
from odinseg.inference.results import ImageInstances, SceneInstances

log = logging.getLogger(__name__)


@dataclass
class SegmenterConfig:
    """Inference options.

    views_per_pass: most views the model sees at once (longer scenes run in interleaved
    passes, merged); 0 = all views in one pass (the paper's method, for benchmark numbers
    of converted official weights; memory grows with the views); short_edge: views (and
    images) larger than this are downscaled so their shorter edge has this many pixels before the model (240 = the paper's ScanNet test size;
    None = native size; outputs stay at the input resolution); score_threshold: drop instances scoring below (0 = keep all, as
    the benchmark protocol wants); topk: instances per pass (None = the number of queries);
    superpoints: compute segments for target points that have none; pixel_match_distance: a
    pixel maps to the nearest mesh vertex within this distance (with the sensor cloud as
    targets, to the voxel it was pooled into); merge_iou: passes' instances of one class whose
    masks overlap more than this are one instance.
    """

    views_per_pass: int = 30
    short_edge: int | None = 240
    score_threshold: float = 0.0
    topk: int | None = None
    superpoints: bool = True
    voxel_size: float = VOXEL_SIZE
    pixel_match_distance: float = PIXEL_MATCH_DISTANCE
    merge_iou: float = 0.5


def _resized_hw(height: int, width: int, short_edge: int | None) -> tuple[int, int]:
    if short_edge is None or min(height, width) <= short_edge:
        return height, width
    scale = short_edge / min(height, width)
    return max(1, round(height * scale)), max(1, round(width * scale))


def _image_tensor(rgb) -> torch.Tensor:
    """[H,W,3] or [3,H,W] uint8 (numpy or torch) -> [3,H,W] uint8 tensor."""
    if isinstance(rgb, np.ndarray):
        rgb = np.ascontiguousarray(rgb)
        rgb = torch.from_numpy(rgb if rgb.flags.writeable else rgb.copy())
    if not isinstance(rgb, torch.Tensor):
        raise InputError(f"rgb: expected a uint8 image array, got {type(rgb).__name__}")
    if rgb.dtype != torch.uint8:
        raise InputError(f"rgb: expected dtype uint8 (0-255), got {rgb.dtype}")
    if rgb.dim() == 3 and rgb.shape[-1] == 3 and rgb.shape[0] != 3:
        rgb = rgb.permute(2, 0, 1)
    if rgb.dim() != 3 or rgb.shape[0] != 3 or 0 in rgb.shape:
        raise InputError(f"rgb: expected an image [H,W,3] or [3,H,W], got shape {list(rgb.shape)}")
    return rgb.contiguous()


def _pairwise_iou(masks: torch.Tensor, chunk: int = 1 << 16) -> torch.Tensor:
    """masks: [K,M] bool -> [K,K] float64 IoU (intersections by matrix products over point
    chunks; float32 sums are exact below 2**24 points per chunk)."""
    inter = torch.zeros(masks.shape[0], masks.shape[0], dtype=torch.float64)
    for start in range(0, masks.shape[1], chunk):
        block = masks[:, start:start + chunk].to(torch.float32)  # [K,chunk]
        inter += (block @ block.T).to(torch.float64)
    sizes = masks.sum(1).to(torch.float64)
    union = sizes[:, None] + sizes[None, :] - inter
    return torch.where(union > 0, inter / union.clamp_min(1), torch.zeros_like(inter))


def _merge_passes(passes: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]], merge_iou: float
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Merge the instances of several passes over the same target points.

    passes: per pass (masks [K,M] bool, classes [K], scores [K]). Greedy in descending score:
    an instance joins the first group (in creation order) of its class whose seed mask
    overlaps it by IoU > merge_iou, unless that group already holds a member of the same
    pass; otherwise it seeds a new group. A group's mask is the majority vote of its members,
    its score the sum of their scores divided by the number of passes (an object found in
    every pass keeps its score).
    """
    masks = torch.cat([p[0] for p in passes])
    classes = torch.cat([p[1] for p in passes])
    scores = torch.cat([p[2] for p in passes])
    source = torch.cat([torch.full((p[0].shape[0],), i) for i, p in enumerate(passes)]).tolist()
    members: list[list[int]] = []
    for c in torch.unique(classes).tolist():
        rows = torch.nonzero(classes == c).flatten()
        rows = rows[torch.argsort(-scores[rows], stable=True)]  # this class, descending score
        iou = _pairwise_iou(masks[rows]).tolist()
        seeds: list[int] = []  # local index of each group's seed
        groups: list[list[int]] = []
        for i in range(len(rows)):
            for seed, group in zip(seeds, groups):
                if iou[seed][i] > merge_iou and all(source[int(rows[m])] != source[int(rows[i])] for m in group):
                    group.append(i)
                    break
            else:
                seeds.append(i)
                groups.append([i])
        members += [[int(rows[m]) for m in group] for group in groups]
    if not members:
        return masks[:0], classes[:0], scores[:0].float()
    out_masks = torch.empty(len(members), masks.shape[1], dtype=torch.bool)
    for g, m in enumerate(members):
        out_masks[g] = masks[m[0]] if len(m) == 1 else masks[m].sum(0, dtype=torch.int32) * 2 > len(m)
    out_scores = torch.tensor([float(scores[m].sum()) / len(passes) for m in members], dtype=torch.float32)
    out_classes = torch.tensor([int(classes[m[0]]) for m in members], dtype=torch.int64)
    return out_masks, out_classes, out_scores


def _voxel_order(points: torch.Tensor, voxel_size: float) -> torch.Tensor:
    """[M] int64: the points sorted by their voxel key (x, then y, then z), ties by coordinates.
    Superpoints depend on the points' order, so a cloud built in the input's axes is put in
    this order in the model's frame: two captures of one room in different frames then give
    the same segments. points: [M,3]."""
    index, _ = voxelize(points, voxel_size)
    xyz = points.to(torch.float64).numpy()
    return torch.from_numpy(np.lexsort((xyz[:, 2], xyz[:, 1], xyz[:, 0], index.numpy())))


def custom_classes(class_names: Sequence[str]) -> ClassList:
    """The ClassList of a user's label set: ids 1..C in the given order, names as given, every
    class an instance class."""
    ids = tuple(range(1, len(class_names) + 1))
    return ClassList(name="custom", ids=ids, names=tuple(class_names), instance_ids=ids)


class Segmenter:
    """An ODIN model with its label space, ready to segment scenes and images.

    model: an ``odinseg.model.odin.ODIN``; classes: the ClassList of its outputs (model class
    i = ``classes.ids[i]``); device: where the model runs.

    class_names: for an open-vocabulary model (``class_head.kind == "text"``) the label set
    to segment, e.g. ``["chair", "table", "lamp"]``: the names are encoded once and scored by
    every model call, and ``classes`` becomes :func:`custom_classes` of them (ids 1..C, the
    names in results, predictions.json, colours and the viewer). None: the checkpoint's label
    set (the config's ``class_head.class_names``, else the names of ``classes``). A
    closed-vocabulary model given class_names raises InputError.
    """

    def __init__(self, model: torch.nn.Module, classes: ClassList, *, config: SegmenterConfig | None = None,
                 device: str | torch.device = "cpu", class_names: Sequence[str] | None = None) -> None:
        from odinseg.model.open_vocab import TextClassHead, encode_classes

        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        head = model.mask_decoder.class_head
        self.text = None  # the encoded label set of an open-vocabulary model, passed to every call
        if class_names is not None and not isinstance(head, TextClassHead):
            raise InputError("class_names: the model has a closed-vocabulary class head (class_head.kind="
                             "'linear'); naming classes needs a model trained with class_head.kind='text'")
        if isinstance(head, TextClassHead):
            names = class_names if class_names is not None else head.class_names or classes.names
            with torch.no_grad():
                self.text = encode_classes(model, names)  # bad names (empty, duplicates) fail here
            if class_names is not None:
                classes = custom_classes(class_names)
        self.classes = classes
        self.config = config or SegmenterConfig()
        # where each setting came from (load_model fills it: "inference.yaml of <folder>", "option")
        self.config_sources: dict[str, str] = {}
        if self.config.views_per_pass < 0:
            raise InputError(f"views_per_pass: expected >= 0 (0 = all views in one pass), "
                             f"got {self.config.views_per_pass}")
        # wall/floor (any class not evaluated as instances) never become instances
        self.ignore_classes = classes.stuff_classes

    def model_size(self, height: int, width: int) -> tuple[int, int]:
        """(height, width) of a height x width view as the model sees it (``short_edge``)."""
        return _resized_hw(height, width, self.config.short_edge)

    def describe_model_size(self, height: int, width: int) -> str:
        """One line: the views' size as the model sees them and where that size came from."""
        h, w = self.model_size(height, width)
        short_edge = self.config.short_edge
        source = self.config_sources.get("short_edge", "the default")
        setting = "native size" if short_edge is None else f"short_edge {short_edge}"
        size = f"{w}x{h}" + ("" if (h, w) == (height, width) else f" (from {width}x{height})")
        return f"model input: views at {size}, {setting} from {source}"

    # ------------------------------------------------------------------ shared

    def _check_outputs(self, class_logits: torch.Tensor) -> None:
        if class_logits.shape[-1] != len(self.classes) + 1:
            raise InputError(f"classes: the model predicts {class_logits.shape[-1] - 1} classes but the "
                             f"class list {self.classes.name!r} has {len(self.classes)}")

    def _label_ids(self, model_classes: torch.Tensor) -> torch.Tensor:
        return torch.tensor(self.classes.ids, dtype=torch.int64)[model_classes.cpu()]

    # ------------------------------------------------------------------ 2D

    @torch.inference_mode()
    def segment_image(self, rgb) -> ImageInstances:
        """2D instances of one image. rgb: [H,W,3] or [3,H,W] uint8 (numpy or torch).

        Instances and scores are computed at the model's input size; when the image was
        downscaled (``short_edge``) the masks (bilinear) and the semantic map (nearest) are
        resized back to the image, so memory stays O(K*H*W) bools, not O(Q*H*W) floats."""
        from odinseg.model.batch import ImageBatch
        from odinseg.model.postprocess import decode_image

        image = _image_tensor(rgb)
        height, width = image.shape[1:]
        model_hw = _resized_hw(height, width, self.config.short_edge)
        model_image = image
        if model_hw != (height, width):
            resized = resize_image(image.permute(1, 2, 0).numpy(), model_hw, nearest=False)
            model_image = torch.from_numpy(np.ascontiguousarray(resized)).permute(2, 0, 1)
        out = self.model(ImageBatch(model_image[None].to(self.device)), text=self.text)
        self._check_outputs(out.class_logits)
        decoded = decode_image(out, model_hw, topk=self.config.topk, ignore_classes=self.ignore_classes,
                               device="cpu")
        order = torch.argsort(-decoded.scores, stable=True)  # ids in score order, as in 3D
        classes, scores = decoded.classes[order], decoded.scores[order]
        semantic = self._label_ids(decoded.semantic.argmax(0)).reshape(model_hw)
        masks = decoded.masks.reshape(-1, *model_hw)[order]
        if model_hw != (height, width):  # back to the input size, a few masks at a time
            full = torch.empty(masks.shape[0], height, width, dtype=torch.bool)
            for k in range(0, masks.shape[0], 4):
                block = torch.nn.functional.interpolate(masks[k:k + 4, None].float(), size=(height, width),
                                                        mode="bilinear", align_corners=False)
                full[k:k + 4] = block[:, 0] > 0.5
            masks = full
            semantic = torch.from_numpy(resize_image(semantic.numpy().astype(np.int32), (height, width),
                                                     nearest=True)).long()
        result = ImageInstances(masks=masks, label_ids=self._label_ids(classes), scores=scores,
                                semantic=semantic, classes=self.classes, rgb=image)
        return result.filter(self.config.score_threshold) if self.config.score_threshold > 0 else result

    # ------------------------------------------------------------------ 3D

    def prepare_targets(self, scene: Scene) -> Scene:
        """The scene with target points (the sensor cloud when it has none), colours, normals
        and segments filled in; views unchanged."""
        fields = {}
        if scene.points is None:
            points, colors, normals = sensor_cloud(scene.depth, scene.intrinsics, scene.cam_to_world,
                                                   scene.rgb, voxel_size=self.config.voxel_size)
            fields = {"points": points, "colors": colors, "normals": normals}
        elif scene.normals is None and self.config.superpoints and scene.segments is None:
            fields["normals"] = estimate_normals(scene.points)
        if scene.segments is None and self.config.superpoints:
            from odinseg.geometry import segment_points

            points = fields.get("points", scene.points)
            fields["segments"] = segment_points(points, fields.get("normals", scene.normals),
                                                fields.get("colors", scene.colors))
        return dataclasses.replace(scene, **fields) if fields else scene

    def frame_origin(self, cam_to_world: torch.Tensor, points: torch.Tensor | None = None) -> torch.Tensor:
        """[3] float64: the minimum corner of the camera centres (and points) rounded down to the
        16 cm lattice (``FRAME_GRID``; every voxel size divides it); zeros for a model that
        needs the world frame (``ODIN.needs_world_frame``). cam_to_world [V,4,4], points [M,3]."""
        from odinseg.model.fusion import FRAME_GRID

        c2w = cam_to_world.to(torch.float64)
        if self.model.needs_world_frame:
            return torch.zeros(3, dtype=torch.float64, device=c2w.device)
        corners = [c2w[:, :3, 3].min(0).values]
        if points is not None:
            corners.append(points.to(torch.float64).min(0).values)
        low = torch.stack(corners).min(0).values
        return torch.floor(low / FRAME_GRID) * FRAME_GRID

    def recentre(self, scene: Scene) -> tuple[Scene, torch.Tensor]:
        """(the scene in a local frame, its origin [3] float64 in world coordinates).

        The origin (:meth:`frame_origin`) is subtracted in float64 before the coordinates
        become float32. Every 3D step after it (sensor cloud, superpoints, the model) works in
        that frame, so a translation of the input by a multiple of 16 cm gives the same
        instances however far from the world origin (docs/design.md, "Internal frame")."""
        c2w = scene.cam_to_world.to(torch.float64)
        origin = self.frame_origin(c2w, scene.points)
        local = c2w.clone()
        local[:, :3, 3] -= origin
        changes = {"cam_to_world": local.to(torch.float32)}
        if scene.points is not None:
            changes["points"] = (scene.points.to(torch.float64) - origin).to(torch.float32)
        return dataclasses.replace(scene, **changes), origin.cpu()

    def prepare_scene(self, scene: Scene, *, align_up: bool | None = False) -> PreparedScene:
        """The scene ready for the model, from one pass over its depth (every pixel unprojected
        once, :func:`odinseg.geometry.sensor_cloud.scan_depth`): the targets, the pixel -> point
        map, the floor estimate and the frame to run in.

        align_up: None = turn the scene so that the floor is at z = 0 with its normal +z when
        the floor estimate is confident (what ScanNet-trained weights assume); True = always
        (InputError ``align_up: ...`` without a confident floor); False = the input frame, no
        estimate. Results come back in the input frame either way.
        """
        from odinseg.data.gravity import choose_frame, floor_sample_step
        from odinseg.geometry.gravity import estimate_floor

        if not isinstance(scene, Scene):
            raise InputError(f"scene: expected an odinseg.data.Scene, got {type(scene).__name__}")
        local, origin = self.recentre(scene)
        step = 0 if align_up is False else floor_sample_step(local.depth)
        scan = scan_depth(local.depth, local.intrinsics, local.cam_to_world, local.rgb, targets=local.points,
                          voxel_size=self.config.voxel_size, max_distance=self.config.pixel_match_distance,
                          sample_step=step)
        floor, failure = None, ""
        if step:
            try:
                floor = estimate_floor(scan.sample_xyz.numpy(), scan.sample_normals.numpy(),
                                       local.cam_to_world.double().cpu().numpy(), source=scene.scene_id or "scene")
                # the estimate was made in the local frame: its height back in the input's
                floor = dataclasses.replace(floor, height=floor.height + float(np.dot(floor.up, origin.numpy())))
            except InputError as error:
                failure = str(error)
        frame = choose_frame(floor, align_up=align_up, cam_to_world=scene.cam_to_world.double().cpu().numpy(),
                             failure=failure)
        if scene.points is None:
            local = dataclasses.replace(local, points=scan.points, colors=scan.colors, normals=scan.normals)
            input_points = (scan.points.to(torch.float64) + origin).to(torch.float32)
        else:
            input_points = scene.points.to(torch.float32)
        pixel_points = scan.pixel_points
        if frame.aligned:
            local, input_points, pixel_points = self._to_aligned(scene, local, origin, frame, input_points,
                                                                 pixel_points)
        return PreparedScene(scene=self.prepare_targets(local), points=input_points, pixel_points=pixel_points,
                             frame=frame)

    def _to_aligned(self, scene: Scene, local: Scene, origin: torch.Tensor, frame: SceneFrame,
                    input_points: torch.Tensor, pixel_points: torch.Tensor
                    ) -> tuple[Scene, torch.Tensor, torch.Tensor]:
        """``local`` (re-centred on ``origin``, with its targets) moved into the aligned frame
        re-centred on that frame's own lattice origin; a sensor cloud is put in that frame's
        voxel order (:func:`_voxel_order`), with ``input_points`` and ``pixel_points`` [V,H,W]
        renumbered to match. Returns (scene, input_points, pixel_points)."""
        T = torch.from_numpy(frame.transform)
        aligned_points = None  # the lattice origin takes given points into account, as recentre does
        if scene.points is not None:
            aligned_points = scene.points.to(torch.float64).cpu() @ T[:3, :3].T + T[:3, 3]
        model_origin = self.frame_origin(T @ scene.cam_to_world.to(torch.float64).cpu(), aligned_points)
        to_model = T.clone()
        to_model[:3, 3] += T[:3, :3] @ origin - model_origin  # local -> aligned, re-centred
        local = local.transformed(to_model)
        if scene.points is not None:
            return local, input_points, pixel_points
        order = _voxel_order(local.points, self.config.voxel_size)
        local = dataclasses.replace(local, points=local.points[order], colors=local.colors[order],
                                    normals=local.normals[order])
        rank = torch.empty_like(order)
        rank[order] = torch.arange(order.numel())
        mapped = pixel_points >= 0
        pixel_points = pixel_points.clone()
        pixel_points[mapped] = rank[pixel_points[mapped].long()].to(torch.int32)
        return local, input_points[order], pixel_points

    def _model_views(self, scene: Scene) -> Scene:
        """The views resized for the model (short_edge), target points unchanged."""
        hw = _resized_hw(scene.height, scene.width, self.config.short_edge)
        if hw == (scene.height, scene.width):
            return scene
        rgb = np.stack([resize_image(im, hw, nearest=False) for im in scene.rgb.permute(0, 2, 3, 1).cpu().numpy()])
        depth = np.stack([resize_image(d, hw, nearest=True) for d in scene.depth.cpu().numpy()])
        K = resize_intrinsics(scene.intrinsics, (scene.height, scene.width), hw)
        return dataclasses.replace(scene, rgb=torch.from_numpy(rgb).permute(0, 3, 1, 2).contiguous(),
                                   depth=torch.from_numpy(depth), intrinsics=torch.from_numpy(K).float(),
                                   semantic=None, instance=None)

    @torch.inference_mode()
    def _run_pass(self, scene: Scene):
        """One model pass: (masks [K,M] bool, model classes [K], scores [K], semantic class
        scores [C,M])."""
        from odinseg.model.batch import SceneBatch
        from odinseg.model.postprocess import decode_scene

        batch = SceneBatch.from_scenes([scene]).to(self.device)
        out = self.model(batch, text=self.text)
        self._check_outputs(out.class_logits)
        decoded = decode_scene(out, topk=self.config.topk, ignore_classes=self.ignore_classes, device="cpu")
        return decoded.masks, decoded.classes, decoded.scores, decoded.semantic

    def segment_scene(self, scene: Scene, *, align_up: bool | None = False,
                      progress: bool = False) -> SceneInstances:
        """3D instances of a posed RGB-D scene on its target points, in the scene's own frame.

        Targets: ``scene.points`` (mesh vertices) or the 2 cm sensor cloud. ``align_up``: the
        frame the model runs in (:meth:`prepare_scene`; ``result.frame`` records it). Returns
        instances sorted by score with per-point semantic labels and the per-frame pixel ->
        point map (``SceneInstances.frame_masks(v)`` gives view v's 2D masks).
        """
        return self.segment_prepared(self.prepare_scene(scene, align_up=align_up), progress=progress)

    def segment_prepared(self, prepared: PreparedScene, *, progress: bool = False) -> SceneInstances:
        """3D instances of a :meth:`prepare_scene` result (see :meth:`segment_scene`)."""
        from tqdm import tqdm

        targets = prepared.scene
        model_scene = self._model_views(targets)
        num_views = targets.num_views
        per_pass = self.config.views_per_pass or num_views
        num_passes = -(-num_views // per_pass)
        results = []
        semantic_scores = None
        for p in tqdm(range(num_passes), desc="segmenting", unit="pass", disable=not progress or num_passes == 1):
            views = model_scene.select_views(list(range(p, num_views, num_passes)))
            masks, classes, scores, sem = self._run_pass(views)
            results.append((masks, classes, scores))
            semantic_scores = sem if semantic_scores is None else semantic_scores + sem
        if num_passes == 1:
            masks, classes, scores = results[0]
        else:
            log.info("merging %d passes of %d views", num_passes, per_pass)
            masks, classes, scores = _merge_passes(results, self.config.merge_iou)
        order = torch.argsort(-scores, stable=True)
        masks, classes, scores = masks[order], classes[order], scores[order]
        keep = scores >= self.config.score_threshold
        return SceneInstances(points=prepared.points, masks=masks[keep], label_ids=self._label_ids(classes[keep]),
                              scores=scores[keep], semantic=self._label_ids(semantic_scores.argmax(0)),
                              classes=self.classes, colors=targets.colors, pixel_points=prepared.pixel_points,
                              frame_ids=targets.frame_ids or list(range(num_views)),
                              frame_names=targets.frame_names, scene_id=targets.scene_id, frame=prepared.frame)


@dataclass
class PreparedScene:
    """A scene ready for the model (:meth:`Segmenter.prepare_scene`).

    scene: the views and target points (with colours, normals, segments) in the frame the
    model runs in (aligned when ``frame.aligned``, re-centred, float32), views at the input
    resolution; points: [M,3] float32 the same target points in the input frame (what results
    carry); pixel_points: [V,H,W] int32 the target point each pixel sees (-1 none); frame: the
    frame record (:class:`odinseg.data.gravity.SceneFrame`).
    """

    scene: Scene
    points: torch.Tensor
    pixel_points: torch.Tensor
    frame: SceneFrame


# ---------------------------------------------------------------------- checkpoints


def _trained_short_edge(folder: Path) -> tuple[int, str] | None:
    """(short edge, where it came from) of a training checkpoint's frames (``data.image_size``
    in its state.json), or None: no state.json, frames at their own size, or unreadable (a
    warning; the default then applies)."""
    path = folder / "state.json"
    if not path.is_file():
        return None
    try:
        size = json.loads(path.read_text(encoding="utf-8"))["config"]["data"]["image_size"]
        if size is None:
            return None
        height, width = (int(v) for v in size)
    except (OSError, ValueError, KeyError, TypeError) as error:
        log.warning("%s: no training image size readable (%s); short_edge keeps its default", path, error)
        return None
    return min(height, width), f"the training checkpoint's data.image_size {height}x{width} ({path})"


def load_model(folder_or_preset: str | Path | None = None, *, device: str | torch.device = "cpu",
               class_names: Sequence[str] | None = None, **options) -> Segmenter:
    """A :class:`Segmenter` for a checkpoint folder (docs/design.md#checkpoints: model.safetensors,
    config.yaml, classes.json), a preset name (``"odin_tiny"``..., random weights) or, with
    None, the shipped model. ``class_names``: the label set of an open-vocabulary model (see
    :class:`Segmenter`). ``options`` are :class:`SegmenterConfig` fields; they override
    the folder's optional ``inference.yaml`` (the settings that suit that model); a training
    checkpoint without one (``RUN/checkpoints/step_<N>``) runs its views at the short edge
    it was trained at (``data.image_size`` in its state.json), not the default 240.
    ``Segmenter.config_sources`` records where each setting came from (``"the options"`` for
    ``options``; :meth:`Segmenter.describe_model_size` prints it)."""
    import yaml

    from odinseg.config import config_from_dict, config_to_dict, load_config

    model, classes, folder = checkpoint.build_model(folder_or_preset)
    config, sources = SegmenterConfig(), {}
    if folder is not None and (folder / checkpoint.INFERENCE_FILE).is_file():
        config = load_config(folder / checkpoint.INFERENCE_FILE, SegmenterConfig)
        with open(folder / checkpoint.INFERENCE_FILE, encoding="utf-8") as f:
            written = yaml.safe_load(f) or {}
        sources = {name: f"the checkpoint's {folder / checkpoint.INFERENCE_FILE}" for name in written}
    elif folder is not None and (trained := _trained_short_edge(folder)) is not None:
        # a training checkpoint: its weights learned the scale of the frames it was trained on
        config = dataclasses.replace(config, short_edge=trained[0])
        sources = {"short_edge": trained[1]}
    unknown = sorted(set(options) - set(config_to_dict(config)))
    if unknown:
        raise InputError(f"{unknown[0]}: not a Segmenter option (expected one of "
                         f"{', '.join(config_to_dict(config))})")
    config = dataclasses.replace(config, **options) if options else config
    config_from_dict(SegmenterConfig, config_to_dict(config))  # type-checks the overrides
    segmenter = Segmenter(model, classes, config=config, device=device, class_names=class_names)
    segmenter.config_sources = {**sources, **{name: "the options" for name in options}}
    return segmenter


def export_checkpoint(source: str | Path, destination: str | Path, *, half: bool = True,
                      **inference_options) -> Path:
    """Copy a checkpoint folder (e.g. a training run's ``RUN/checkpoints/step_<N>``) into a
    shippable one (:func:`odinseg.checkpoint.export_checkpoint`); ``inference_options``
    (SegmenterConfig fields), when given, become its ``inference.yaml``, which ``load_model``
    uses as defaults. Returns the destination folder."""
    from odinseg.config import config_to_dict

    unknown = sorted(set(inference_options) - set(config_to_dict(SegmenterConfig())))
    if unknown:
        raise InputError(f"{unknown[0]}: not a Segmenter option")
    inference = SegmenterConfig(**inference_options) if inference_options else None
    return checkpoint.export_checkpoint(source, destination, half=half, inference=inference)

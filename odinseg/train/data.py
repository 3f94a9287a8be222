"""Training data: 3D samples of consecutive frames, 2D samples of single frames, collation.

A 3D sample (docs/design.md#training) is F frames of one scene from a random
start at a random stride of 1..max_stride, wrapping at the end; the batch's camera-drop count
then keeps n of them (without replacement, in temporal order). Views are augmented, the mesh
targets restricted to what the views see and the 3D transform applied
(:mod:`odinseg.train.augment`). Ground truth per target point comes from the mesh labels:
every instance (``instance_points`` > 0) whose semantic label is in the class list is a
target, the rest is void; the criterion turns it into token masks through
``ODINOutput.point_to_token``.

A 2D sample is one augmented frame with its per-frame instance masks: a frame of a training
scene (``instance`` / ``semantic`` images, :class:`ImageDataset`) or an image of a COCO
instances JSON (``data.coco_train``, :class:`CocoImageDataset`), for 2D-mode batches.

Label spaces: the model class indices of a sample's targets are positions in that dataset's
label set. The 3D scenes use the run's class list minus ``data.holdout_classes``
(:func:`seen_classes`); a COCO dataset maps its category ids through ``category_to_class``
(closed vocabulary: into the same list; open vocabulary: its own categories).

Every random choice of a sample comes from a ``numpy.random.Generator`` seeded with the
sample's own seed (:class:`odinseg.train.distributed.SampleKey`), never from global state.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from odinseg.data.classes import ClassList
from odinseg.data.scene import Scene
from odinseg.errors import InputError
from odinseg.train.augment import AugmentConfig, augment_image, augment_scene, augment_views
from odinseg.train.criterion import Targets
from odinseg.train.distributed import SampleKey


@dataclass
class DataConfig:
    """Where the scenes are and how samples are drawn from them.

    Splits: ``<root>/<split>.txt`` or ``<root>/splits/<split>.txt`` lists scene folder names
    (one per line; ScanNet's ``scannetv2_train.txt``, ``odinseg synth``'s ``splits/``), else
    ``<root>/<split>/`` holds the scene folders, else every scene folder directly in
    ``<root>`` is used.
    """

    root: str = ""
    classes: str = "scannet20"  # odinseg.data.classes name: scannet20 | scannet200
    train_split: str = "train"
    val_split: str = "val"
    num_frames: int = 25  # F
    max_stride: int = 4
    camera_drop_prob: float = 0.5
    batch_size: int = 6  # 3D samples per process and step
    image_size: tuple[int, int] | None = None  # (H, W) frames are read at (None: depth size)
    frame_stride: int = 1  # read every n-th frame of the export
    label_column: str = "nyu40id"  # label-tsv column of the class ids ("id" for ScanNet200)
    inpaint_depth: bool = False
    use_segments: bool = True
    num_workers: int = 1
    cache_scenes: int = 8  # 3D: scene meshes kept in memory per worker (0: read every time)
    prob_3d: float = 1.0  # joint 2D/3D training: P(3D batch) per step
    batch_size_2d: int = 16
    coco_train: str = ""  # COCO instances JSON of the 2D batches (empty: the training scenes' frames)
    coco_val: str = ""  # COCO instances JSON of the 2D validation (empty: the validation scenes' frames)
    val_2d: bool | None = None  # COCO mask AP during validation (None: when 2D batches are trained)
    val_2d_frames: int = 10  # frames per validation scene for the 2D validation (evenly spaced)
    holdout_classes: tuple[str, ...] = ()  # class names left out of training (zero-shot evaluation)
    val_max_frames: int | None = None  # frames per validation scene (evenly spaced; None: all)
    val_max_scenes: int | None = None
    val_target_radius: float = 0.0  # > 0: score only vertices this close to what the views see
    # > 0: repeat-factor sampling of the training scenes (repeat_factors): scenes holding a class
    # that fewer than this share of scenes hold are drawn more often (0: each scene once)
    repeat_threshold: float = 0.0


@dataclass
class Sample:
    """One training sample. 3D: ``scene`` (augmented, with target points); 2D: ``rgb [3,H,W]``."""

    targets: Targets
    seed: int
    scene_id: str
    scene: Scene | None = None
    rgb: torch.Tensor | None = None


@dataclass
class TrainBatch:
    """A collated batch: ``inputs`` is a SceneBatch (mode "3d") or an ImageBatch (mode "2d")."""

    mode: str
    inputs: object
    targets: list[Targets]
    seeds: list[int]
    scene_ids: list[str] = field(default_factory=list)

    def to(self, device: torch.device | str) -> TrainBatch:
        return TrainBatch(self.mode, self.inputs.to(device), [t.to(device) for t in self.targets],
                          self.seeds, self.scene_ids)


def class_list(name: str) -> ClassList:
    """A class list by name: ``scannet20``, ``scannet200``, ``matterport3d``,
    ``matterport3d21``, ``s3dis`` or ``ai2thor`` (:data:`odinseg.data.classes.CLASS_LISTS`)."""
    from odinseg.data import classes

    factories = classes.CLASS_LISTS
    if name not in factories:
        raise InputError(f"data.classes: unknown class list {name!r} (expected one of {list(factories)})")
    return factories[name]()


def seen_classes(classes: ClassList, holdout: tuple[str, ...] | list[str]) -> ClassList:
    """``classes`` without the ``holdout`` class names (the label set a run trains on)."""
    if not holdout:
        return classes
    unknown = [name for name in holdout if name not in classes.names]
    if unknown:
        raise InputError(f"data.holdout_classes: {unknown} not in class list {classes.name!r} "
                         f"(names: {list(classes.names)})")
    keep = [i for i, name in enumerate(classes.names) if name not in holdout]
    if not keep:
        raise InputError("data.holdout_classes: every class is held out; nothing left to train on")
    ids = tuple(classes.ids[i] for i in keep)
    return ClassList(name=f"{classes.name}-seen", ids=ids, names=tuple(classes.names[i] for i in keep),
                     instance_ids=tuple(i for i in classes.instance_ids if i in ids))


def scene_classes(folder: Path, classes: ClassList, label_column: str = "nyu40id") -> set[int]:
    """Class ids of ``classes`` that the annotated instances of scene ``folder`` carry."""
    from odinseg.data.scannet import _find_label_tsv, _read_json, aggregation_path, read_label_tsv

    path = aggregation_path(folder)
    groups = _read_json(path).get("segGroups")
    if not isinstance(groups, list):
        raise InputError(f"{path}: expected a ScanNet aggregation file with a segGroups list")
    labels = read_label_tsv(_find_label_tsv(folder, None), label_column)
    known = set(classes.ids)
    return {labels[g["label"]] for g in groups if labels.get(g["label"]) in known}


def repeat_factors(scene_class_sets: list[set[int]], threshold: float) -> np.ndarray:
    """LVIS repeat-factor sampling (Gupta et al., 2019) over scenes: with f(c) the share of
    scenes holding class c, r(c) = max(1, sqrt(threshold / f(c))), and a scene's factor is the
    largest r(c) of its classes (1 for a scene without any) -> [S]."""
    if not 0.0 < threshold <= 1.0:
        raise InputError(f"data.repeat_threshold: expected a share in (0, 1] (0 turns it off), got {threshold}")
    num_scenes = len(scene_class_sets)
    counts: dict[int, int] = collections.Counter(c for found in scene_class_sets for c in found)
    class_factor = {c: max(1.0, math.sqrt(threshold / (n / num_scenes))) for c, n in counts.items()}
    return np.array([max((class_factor[c] for c in found), default=1.0) for found in scene_class_sets])


def repeated_scenes(folders: list[Path], factors: np.ndarray, seed: int) -> list[Path]:
    """Each scene floor(r) times, and once more with probability r - floor(r) (one draw per
    ``seed``, as detectron2's RepeatFactorTrainingSampler draws per epoch)."""
    rng = np.random.default_rng(seed)
    extra = rng.random(len(folders)) < factors - np.floor(factors)
    repeats = np.floor(factors).astype(np.int64) + extra
    return [folder for folder, n in zip(folders, repeats) for _ in range(int(n))]


def sample_frame_indices(num_available: int, num_frames: int, max_stride: int,
                         rng: np.random.Generator) -> np.ndarray:
    """F consecutive frames from a random start at a random stride in 1..max_stride, wrapping.

    Returns [num_frames] indices into the scene's frames (repeats when the scene is short).
    """
    if num_available <= 0:
        raise InputError("scene: no frames to sample from")
    start = int(rng.integers(0, num_available))
    stride = int(rng.integers(1, max_stride + 1))
    return (start + stride * np.arange(num_frames)) % num_available


def drop_cameras(indices: np.ndarray, num_views: int, rng: np.random.Generator) -> np.ndarray:
    """Keep ``num_views`` of the frames (without replacement, temporal order); 0 keeps all."""
    if num_views <= 0 or num_views >= len(indices):
        return indices
    keep = np.sort(rng.choice(len(indices), size=num_views, replace=False))
    return indices[keep]


def instance_targets_3d(scene: Scene, classes: ClassList) -> Targets:
    """Targets of a scene's target points: one per instance whose label is in ``classes``.

    Needs ``instance_points`` and ``semantic_points``. An instance's class is the most common
    semantic label of its points (ties: the smallest label); points of void instances get -1.
    """
    if scene.instance_points is None or scene.semantic_points is None:
        raise InputError(f"scene {scene.scene_id!r}: training needs per-point instance and semantic "
                         "labels (mesh, segments and aggregation files)")
    ids, inverse = torch.unique(scene.instance_points, return_inverse=True)  # [I], [M]
    semantic = scene.semantic_points
    num_labels = int(semantic.max()) + 1
    counts = torch.bincount(inverse * num_labels + semantic, minlength=len(ids) * num_labels)
    labels = counts.view(len(ids), num_labels).argmax(1)  # [I] most common label per instance
    model_class = _label_lookup(classes, num_labels)[labels]  # [I], -1 = not a class
    keep = (ids > 0) & (model_class >= 0)
    remap = torch.full((len(ids),), -1, dtype=torch.int64)
    remap[keep] = torch.arange(int(keep.sum()))
    return Targets(classes=model_class[keep], point_instance=remap[inverse])


def _label_lookup(classes: ClassList, size: int) -> torch.Tensor:
    """Dense table dataset label id -> model class index (-1: not in the class list)."""
    table = torch.full((max(size, max(classes.ids) + 1),), -1, dtype=torch.int64)
    for index, label_id in enumerate(classes.ids):
        table[label_id] = index
    return table


def instance_targets_2d(instance: torch.Tensor, semantic: torch.Tensor, classes: ClassList) -> Targets:
    """Per-frame targets: one mask per instance id > 0 whose most common label is a class.

    instance, semantic: [H,W] int64 -> Targets(classes [G], masks [G,H,W] bool).
    """
    lookup = _label_lookup(classes, int(semantic.max()) + 1)
    target_classes, masks = [], []
    for instance_id in torch.unique(instance).tolist():
        if instance_id == 0:
            continue
        mask = instance == instance_id
        model_class = int(lookup[int(torch.mode(semantic[mask]).values)])
        if model_class >= 0:
            target_classes.append(model_class)
            masks.append(mask)
    height, width = instance.shape
    return Targets(classes=torch.tensor(target_classes, dtype=torch.int64),
                   masks=torch.stack(masks) if masks else torch.zeros(0, height, width, dtype=torch.bool))


class _ScenesDataset:
    """Scene folders; items are scenes. A sample reads only the frames it uses (a scene's frame
    list is read once per worker, from its poses) and, for 3D, the scene's mesh through a
    per-worker LRU cache of ``config.cache_scenes`` meshes."""

    def __init__(self, folders: list[Path], classes: ClassList, config: DataConfig,
                 augment: AugmentConfig):
        if not folders:
            raise InputError("training scenes: expected at least one scene folder, got none")
        self.folders = folders
        self.classes = classes
        self.config = config
        self.augment = augment
        self._frame_ids: dict[int, list[int]] = {}
        self._points: collections.OrderedDict[int, dict] = collections.OrderedDict()

    def __len__(self) -> int:
        return len(self.folders)

    def frame_ids(self, index: int) -> list[int]:
        """Frame numbers of scene ``index`` (those :func:`read_scannet_scene` reads)."""
        if index not in self._frame_ids:
            from odinseg.data.scannet import scannet_frame_ids

            self._frame_ids[index] = scannet_frame_ids(self.folders[index], frame_stride=self.config.frame_stride)
        return self._frame_ids[index]

    def points(self, index: int) -> dict:
        """Mesh fields of scene ``index`` ({} without a mesh), cached."""
        if index in self._points:
            self._points.move_to_end(index)
            return self._points[index]
        from odinseg.data.scannet import read_scannet_points

        fields = read_scannet_points(self.folders[index], label_column=self.config.label_column)
        if self.config.cache_scenes > 0:
            self._points[index] = fields
            while len(self._points) > self.config.cache_scenes:
                self._points.popitem(last=False)
        return fields

    def read(self, index: int, views: Sequence[int] | np.ndarray, points: dict | None = None) -> Scene:
        """Views ``views`` (positions in :meth:`frame_ids`, in that order) of scene ``index``,
        with the mesh fields ``points`` (:meth:`points`) when given: the same Scene as reading the
        whole scene and selecting them."""
        from odinseg.data.scannet import read_scannet_scene, scene_name

        ids = self.frame_ids(index)
        folder = self.folders[index]
        scene = read_scannet_scene(folder, frame_stride=self.config.frame_stride,
                                   frames=[ids[int(v)] for v in views], image_size=self.config.image_size,
                                   inpaint_depth=self.config.inpaint_depth, load_mesh=False,
                                   label_column=self.config.label_column)
        if points is None:
            return scene
        return dataclasses.replace(scene, scene_id=scene_name(folder), **points)


DEPTH_WINDOW_TRIES = 8  # frame windows a 3D sample draws before a scene without depth is an error


class SceneDataset(_ScenesDataset):
    """3D training samples; indexed by :class:`SampleKey` (see the module docstring)."""

    def __getitem__(self, key: SampleKey) -> Sample:
        rng = np.random.default_rng(key.seed)
        points = self.points(key.index)
        if "points" not in points:
            raise InputError(f"scene {self.folders[key.index]}: 3D training needs the mesh "
                             "(<scene>_vh_clean_2.ply with segments and aggregation)")
        num_views = len(self.frame_ids(key.index))
        # a window can see nothing (close sweeps of the apartment family: every frame nearer
        # than the sensor's range, or a crop of its holes): draw again from the same stream, so
        # a sample whose first window has depth is what it was before
        for _ in range(DEPTH_WINDOW_TRIES):
            indices = sample_frame_indices(num_views, self.config.num_frames, self.config.max_stride, rng)
            indices = drop_cameras(indices, key.num_views, rng)
            scene = augment_scene(self.read(key.index, indices, points), self.augment, rng)
            if bool((torch.isfinite(scene.depth) & (scene.depth > 0)).any()):
                break
        else:
            raise InputError(f"scene {self.folders[key.index]}: no valid depth in {DEPTH_WINDOW_TRIES} "
                             "sampled frame windows (expected depth > 0 in some view of a 3D sample)")
        targets = instance_targets_3d(scene, self.classes)
        if not self.config.use_segments:
            scene = dataclasses.replace(scene, segments=None)
        return Sample(targets=targets, seed=key.seed, scene_id=scene.scene_id, scene=scene)


class ImageDataset(_ScenesDataset):
    """2D training samples: one frame of a scene with its per-frame instance masks.

    Items are scenes; each sample takes a random frame of its scene (so an epoch sees every
    scene once, whatever its length).
    """

    def __getitem__(self, key: SampleKey) -> Sample:
        rng = np.random.default_rng(key.seed)
        view = int(rng.integers(0, len(self.frame_ids(key.index))))
        scene = self.read(key.index, [view])
        if scene.instance is None or scene.semantic is None:
            raise InputError(f"scene {self.folders[key.index]}: 2D training needs per-frame labels "
                             "(label-filt/ and instance-filt/)")
        frame = augment_views(scene, self.augment, rng)
        targets = instance_targets_2d(frame.instance[0], frame.semantic[0], self.classes)
        return Sample(targets=targets, seed=key.seed, scene_id=scene.scene_id, rgb=frame.rgb[0])


class CocoImageDataset:
    """2D training samples from a COCO instances JSON (:class:`odinseg.data.coco.CocoInstances`).

    category_to_class: COCO category id -> model class index; annotations of other categories
    are left out (held-out classes). Items are images, indexed by :class:`SampleKey`.
    """

    def __init__(self, json_path: str | Path, category_to_class: dict[int, int], augment: AugmentConfig):
        from odinseg.data.coco import CocoInstances

        self.images = CocoInstances(json_path)
        if len(self.images) == 0:
            raise InputError(f"data.coco_train {json_path}: no images")
        self.category_to_class = dict(category_to_class)
        self.augment = augment

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, key: SampleKey) -> Sample:
        rng = np.random.default_rng(key.seed)
        rgb, masks, category_ids, image_id = self.images[key.index]
        model_class = torch.tensor([self.category_to_class.get(int(c), -1) for c in category_ids],
                                   dtype=torch.int64)
        keep = model_class >= 0
        rgb, masks, kept = augment_image(rgb, masks[keep], self.augment, rng)
        return Sample(targets=Targets(classes=model_class[keep][kept], masks=masks), seed=key.seed,
                      scene_id=f"image{image_id}", rgb=rgb)


def category_pairs(categories: list[dict]) -> list[tuple[int, str]]:
    """(id, name) of COCO category entries, in their order."""
    return [(int(c["id"]), str(c["name"])) for c in categories]


def coco_categories(json_path: str | Path) -> list[tuple[int, str]]:
    """(id, name) of the categories of a COCO instances JSON, in file order."""
    import json

    try:
        return category_pairs(json.loads(Path(json_path).read_text())["categories"])
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise InputError(f"COCO instances {str(json_path)!r}: cannot read its categories ({error})") from None


def collate(samples: list[Sample]) -> TrainBatch:
    """Samples -> one TrainBatch (all 3D or all 2D)."""
    from odinseg.model.batch import ImageBatch, SceneBatch

    targets = [s.targets for s in samples]
    seeds = [s.seed for s in samples]
    ids = [s.scene_id for s in samples]
    if all(s.scene is not None for s in samples):
        return TrainBatch("3d", SceneBatch.from_scenes([s.scene for s in samples]), targets, seeds, ids)
    if all(s.rgb is not None for s in samples):
        return TrainBatch("2d", ImageBatch(torch.stack([s.rgb for s in samples])), targets, seeds, ids)
    raise InputError("batch: expected all 3D or all 2D samples")

"""2D instance data in the COCO format: export of posed RGB-D frames, and a reader.

Export (the built-in 2D set of joint 2D+3D training, issue 9): every frame of a labelled
:class:`~odinseg.data.Scene` becomes a COCO image, each instance id > 0 of its ``instance``
map one annotation whose category is the majority non-void ``semantic`` id under the mask
(ScanNet's ``label-filt`` / ``instance-filt``); instances of classes outside
``classes.instance_ids`` (wall, floor, unknown ids) are skipped. Masks are compressed RLE with
``area`` = pixel count and ``bbox`` = [x, y, w, h] of the mask. Needs pycocotools (the
``coco`` extra).

Reader: :class:`CocoInstances` yields ``(rgb [3,H,W] uint8, masks [K,H,W] bool,
category_ids [K] int64, image_id)`` from any COCO instances JSON (polygons or RLE).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from odinseg.data.classes import ClassList
from odinseg.data.scene import Scene
from odinseg.errors import InputError


def _mask_utils():
    try:
        from pycocotools import mask as mask_utils
    except ImportError:
        raise InputError("COCO export/reading needs pycocotools: pip install 'odinseg[coco]'") from None
    return mask_utils


def frame_instances(semantic: np.ndarray, instance: np.ndarray,
                    classes: ClassList) -> list[tuple[np.ndarray, int]]:
    """(mask [H,W] bool, category id) of each instance of one frame, in ascending instance id.

    semantic, instance: [H,W] int (0 = void / none). The category is the most frequent non-void
    semantic id under the mask (ties: the smallest id); instances whose category is not in
    ``classes.instance_ids`` (or that only cover void) are left out.
    """
    keep = set(classes.instance_ids)
    out = []
    for inst in np.unique(instance):
        if inst <= 0:
            continue
        mask = instance == inst
        labels = semantic[mask]
        labels = labels[labels > 0]
        if labels.size == 0:
            continue
        values, counts = np.unique(labels, return_counts=True)
        category = int(values[np.argmax(counts)])
        if category in keep:
            out.append((mask, category))
    return out


def _coco_frames(scenes: Iterable[Scene], classes: ClassList, image_format: str):
    """Per frame: (COCO image entry, its annotations, rgb [3,H,W] uint8); ids count from 1."""
    mask_utils = _mask_utils()
    image_id = annotation_id = 0
    for index, scene in enumerate(scenes):
        if scene.semantic is None or scene.instance is None:
            raise InputError(f"scene {scene.scene_id or index}: expected per-frame semantic and instance "
                             "labels (label-filt / instance-filt)")
        name = scene.scene_id or f"scene{index:04d}"
        frame_ids = scene.frame_ids or list(range(scene.num_views))
        semantic, instance = scene.semantic.cpu().numpy(), scene.instance.cpu().numpy()
        for view in range(scene.num_views):
            image_id += 1
            image = {"id": image_id, "file_name": f"{name}_{frame_ids[view]:06d}.{image_format}",
                     "height": scene.height, "width": scene.width}
            annotations = []
            for mask, category in frame_instances(semantic[view], instance[view], classes):
                annotation_id += 1
                rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
                rows, cols = np.nonzero(mask)
                x0, y0 = int(cols.min()), int(rows.min())
                annotations.append({
                    "id": annotation_id, "image_id": image_id, "category_id": category,
                    "segmentation": {"size": [int(v) for v in rle["size"]],
                                     "counts": rle["counts"].decode("ascii")},
                    "area": int(mask.sum()), "iscrowd": 0,
                    "bbox": [x0, y0, int(cols.max()) + 1 - x0, int(rows.max()) + 1 - y0]})
            yield image, annotations, scene.rgb[view].cpu()


def _categories(classes: ClassList) -> list[dict]:
    return [{"id": int(i), "name": classes.name_of(i)} for i in classes.instance_ids]


def scenes_to_coco_annotations(scenes: Iterable[Scene], classes: ClassList) -> tuple[dict, list[torch.Tensor]]:
    """The COCO instances dataset of every frame's labels (as :func:`scenes_to_coco`, nothing
    written) and the frames' colour images ``[3,H,W] uint8`` in ``images`` order."""
    images, annotations, rgbs = [], [], []
    for image, frame_annotations, rgb in _coco_frames(scenes, classes, "png"):
        images.append(image)
        annotations.extend(frame_annotations)
        rgbs.append(rgb)
    return {"images": images, "annotations": annotations, "categories": _categories(classes)}, rgbs


def scenes_to_coco(scenes: Iterable[Scene], classes: ClassList, image_dir: str | Path, *,
                   image_format: str = "png") -> dict:
    """Writes every frame's colour to ``image_dir`` (``<scene_id>_<frame>.<format>``) and
    returns the COCO instances dataset (images, annotations, categories) of their labels."""
    import cv2

    if image_format not in ("png", "jpg"):
        raise InputError(f"image_format: expected 'png' or 'jpg', got {image_format!r}")
    image_dir = Path(image_dir)
    image_dir.mkdir(parents=True, exist_ok=True)
    images, annotations = [], []
    for image, frame_annotations, rgb in _coco_frames(scenes, classes, image_format):
        path = image_dir / image["file_name"]
        if not cv2.imwrite(str(path), rgb.permute(1, 2, 0).numpy()[:, :, ::-1]):
            raise OSError(f"cannot write {path}")
        images.append(image)
        annotations.extend(frame_annotations)
    return {"images": images, "annotations": annotations, "categories": _categories(classes)}


def export_coco(scenes: Iterable[Scene], classes: ClassList, folder: str | Path, *,
                image_format: str = "png") -> Path:
    """``folder/images/*`` + ``folder/instances.json``; returns the JSON path."""
    folder = Path(folder)
    dataset = scenes_to_coco(scenes, classes, folder / "images", image_format=image_format)
    path = folder / "instances.json"
    path.write_text(json.dumps(dataset))
    return path


class CocoInstances:
    """A COCO instances JSON as a 2D dataset; ``image_root`` defaults to ``<json dir>/images``.

    ``dataset[i] -> (rgb [3,H,W] uint8, masks [K,H,W] bool, category_ids [K] int64, image_id)``;
    crowd annotations are left out (COCO training convention)."""

    def __init__(self, json_path: str | Path, image_root: str | Path | None = None) -> None:
        json_path = Path(json_path)
        try:
            data = json.loads(json_path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise InputError(f"json_path: cannot read COCO instances {str(json_path)!r}: {error}") from None
        if not isinstance(data, dict) or not {"images", "annotations", "categories"} <= data.keys():
            raise InputError(f"json_path: {str(json_path)!r} is not a COCO instances file "
                             "(needs images, annotations, categories)")
        self.image_root = Path(image_root) if image_root is not None else json_path.parent / "images"
        self.images = sorted(data["images"], key=lambda image: image["id"])
        self.categories = data["categories"]
        self._annotations: dict[int, list[dict]] = {image["id"]: [] for image in self.images}
        for ann in data["annotations"]:
            if ann["image_id"] not in self._annotations:
                raise InputError(f"json_path: annotation {ann.get('id')} names unknown image {ann['image_id']}")
            if not ann.get("iscrowd", 0):
                self._annotations[ann["image_id"]].append(ann)

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
        import cv2

        mask_utils = _mask_utils()
        image = self.images[index]
        path = self.image_root / image["file_name"]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"image {image['id']}: cannot read {str(path)!r}")
        height, width = image["height"], image["width"]
        if bgr.shape[:2] != (height, width):
            raise InputError(f"image {image['id']}: {str(path)!r} is {bgr.shape[1]}x{bgr.shape[0]}, the JSON "
                             f"says {width}x{height}")
        masks, category_ids = [], []
        for ann in self._annotations[image["id"]]:
            segmentation = ann["segmentation"]
            if isinstance(segmentation, list):  # polygons
                rle = mask_utils.merge(mask_utils.frPyObjects(segmentation, height, width))
            elif isinstance(segmentation["counts"], list):  # uncompressed RLE
                rle = mask_utils.frPyObjects(segmentation, height, width)
            else:
                rle = segmentation
            masks.append(mask_utils.decode(rle).astype(bool))
            category_ids.append(int(ann["category_id"]))
        rgb = torch.from_numpy(np.ascontiguousarray(bgr[:, :, ::-1])).permute(2, 0, 1).contiguous()
        mask_tensor = torch.from_numpy(np.stack(masks)) if masks else torch.zeros(0, height, width, dtype=torch.bool)
        return rgb, mask_tensor, torch.tensor(category_ids, dtype=torch.int64), int(image["id"])


__all__ = ["CocoInstances", "export_coco", "frame_instances", "scenes_to_coco", "scenes_to_coco_annotations"]

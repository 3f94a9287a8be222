"""Label spaces. NYU40 ids are used everywhere (docs/design.md#label-spaces).

These are facts transcribed from the ScanNet benchmark: the 20 semantic classes of
ScanNet-20 (``VALID_CLASS_IDS`` of the benchmark scripts) and its 18 instance classes (the
same without wall and floor). COCO: the 80 thing categories of the COCO instances JSON
(original category ids), in ascending id order, the class order of Mask2Former's COCO models.
"""

from __future__ import annotations

import functools
import importlib.resources
import json
from dataclasses import dataclass

# ScanNet-20 semantic classes, NYU40 id -> name (the names are the result JSON keys).
SCANNET20: dict[int, str] = {
    1: "wall",
    2: "floor",
    3: "cabinet",
    4: "bed",
    5: "chair",
    6: "sofa",
    7: "table",
    8: "door",
    9: "window",
    10: "bookshelf",
    11: "picture",
    12: "counter",
    14: "desk",
    16: "curtain",
    24: "refrigerator",
    28: "shower curtain",
    33: "toilet",
    34: "sink",
    36: "bathtub",
    39: "otherfurniture",
}

# Predicted (semantic needs them) but ignored by instance evaluation.
STUFF_IDS: tuple[int, ...] = (1, 2)

# Benchmark ground truth per point: label id * LABEL_DIVISOR + instance id (0 = unannotated).
LABEL_DIVISOR = 1000

# All 40 NYU40 class names, id -> name (ScanNet's nyu40 label map).
NYU40: dict[int, str] = {
    1: "wall", 2: "floor", 3: "cabinet", 4: "bed", 5: "chair", 6: "sofa", 7: "table",
    8: "door", 9: "window", 10: "bookshelf", 11: "picture", 12: "counter", 13: "blinds",
    14: "desk", 15: "shelves", 16: "curtain", 17: "dresser", 18: "pillow", 19: "mirror",
    20: "floor mat", 21: "clothes", 22: "ceiling", 23: "books", 24: "refrigerator",
    25: "television", 26: "paper", 27: "towel", 28: "shower curtain", 29: "box",
    30: "whiteboard", 31: "person", 32: "night stand", 33: "toilet", 34: "sink", 35: "lamp",
    36: "bathtub", 37: "bag", 38: "otherstructure", 39: "otherfurniture", 40: "otherprop",
}  # fmt: skip


@dataclass(frozen=True)
class ClassList:
    """An ordered label space: ``ids[i]`` is the dataset label of model class ``i``.

    ``instance_ids`` are the classes evaluated as instances (e.g. ScanNet-20 without wall and
    floor). The model predicts ``len(ids)`` classes plus no-object.
    """

    name: str
    ids: tuple[int, ...]
    names: tuple[str, ...]
    instance_ids: tuple[int, ...]

    def __post_init__(self) -> None:
        if len(self.ids) != len(self.names):
            raise ValueError(f"class list {self.name!r}: {len(self.ids)} ids but {len(self.names)} names")
        if len(set(self.ids)) != len(self.ids):
            raise ValueError(f"class list {self.name!r}: duplicate ids")
        unknown = set(self.instance_ids) - set(self.ids)
        if unknown:
            raise ValueError(f"class list {self.name!r}: instance ids {sorted(unknown)} not in ids")

    def __len__(self) -> int:
        return len(self.ids)

    def name_of(self, label_id: int) -> str:
        return self.names[self.index_of(label_id)]

    def index_of(self, label_id: int) -> int:
        try:
            return self.ids.index(int(label_id))
        except ValueError:
            raise ValueError(
                f"label id {label_id} is not in class list {self.name!r} (valid: {list(self.ids)})"
            ) from None

    @property
    def stuff_classes(self) -> tuple[int, ...]:
        """Model class indices that are not instance classes (e.g. wall and floor): predicted
        for the semantic map, never as instances."""
        return tuple(i for i, label in enumerate(self.ids) if label not in self.instance_ids)

    def to_json(self) -> dict:
        return {"name": self.name, "ids": list(self.ids), "names": list(self.names),
                "instance_ids": list(self.instance_ids)}

    @classmethod
    def from_json(cls, data: dict) -> ClassList:
        return cls(name=str(data["name"]), ids=tuple(int(i) for i in data["ids"]),
                   names=tuple(str(n) for n in data["names"]),
                   instance_ids=tuple(int(i) for i in data["instance_ids"]))


def scannet20() -> ClassList:
    """ScanNet-20: 20 semantic classes, 18 instance classes (all but wall and floor)."""
    ids = tuple(SCANNET20)
    return ClassList(
        name="scannet20",
        ids=ids,
        names=tuple(SCANNET20[i] for i in ids),
        instance_ids=tuple(i for i in ids if i not in STUFF_IDS),
    )


# ScanNet200: ids are ScanNet raw category ids (the tsv's ``id`` column), not NYU40 ids. The
# ids, names and head/common/tail splits are transcribed from ScanNet's ScanNet200 constants
# into odinseg/resources/scannet200.json.
SCANNET200_SPLITS: tuple[str, ...] = ("head", "common", "tail")


@functools.lru_cache(maxsize=1)
def _scannet200_table() -> dict:
    text = importlib.resources.files("odinseg").joinpath("resources/scannet200.json").read_text()
    return json.loads(text)


def scannet200() -> ClassList:
    """ScanNet200: 200 semantic classes; instance classes are all but wall (1) and floor (3)."""
    table = _scannet200_table()
    ids = tuple(int(row["id"]) for row in table["classes"])
    stuff = set(table["stuff_ids"])
    return ClassList(
        name="scannet200",
        ids=ids,
        names=tuple(str(row["name"]) for row in table["classes"]),
        instance_ids=tuple(i for i in ids if i not in stuff),
    )


def scannet200_splits() -> dict[str, tuple[int, ...]]:
    """ScanNet200 frequency splits ``{"head", "common", "tail"} -> class ids`` (66/68/66).

    Wall and floor are in ``head``; instance evaluation drops them (64 head classes).
    """
    rows = _scannet200_table()["classes"]
    return {split: tuple(int(r["id"]) for r in rows if r["split"] == split)
            for split in SCANNET200_SPLITS}


# COCO's 80 thing categories, original category id -> name (instances_val2017.json).
COCO80: dict[int, str] = {
    1: "person", 2: "bicycle", 3: "car", 4: "motorcycle", 5: "airplane", 6: "bus", 7: "train",
    8: "truck", 9: "boat", 10: "traffic light", 11: "fire hydrant", 13: "stop sign",
    14: "parking meter", 15: "bench", 16: "bird", 17: "cat", 18: "dog", 19: "horse", 20: "sheep",
    21: "cow", 22: "elephant", 23: "bear", 24: "zebra", 25: "giraffe", 27: "backpack",
    28: "umbrella", 31: "handbag", 32: "tie", 33: "suitcase", 34: "frisbee", 35: "skis",
    36: "snowboard", 37: "sports ball", 38: "kite", 39: "baseball bat", 40: "baseball glove",
    41: "skateboard", 42: "surfboard", 43: "tennis racket", 44: "bottle", 46: "wine glass",
    47: "cup", 48: "fork", 49: "knife", 50: "spoon", 51: "bowl", 52: "banana", 53: "apple",
    54: "sandwich", 55: "orange", 56: "broccoli", 57: "carrot", 58: "hot dog", 59: "pizza",
    60: "donut", 61: "cake", 62: "chair", 63: "couch", 64: "potted plant", 65: "bed",
    67: "dining table", 70: "toilet", 72: "tv", 73: "laptop", 74: "mouse", 75: "remote",
    76: "keyboard", 77: "cell phone", 78: "microwave", 79: "oven", 80: "toaster", 81: "sink",
    82: "refrigerator", 84: "book", 85: "clock", 86: "vase", 87: "scissors", 88: "teddy bear",
    89: "hair drier", 90: "toothbrush",
}  # fmt: skip


def coco() -> ClassList:
    """COCO instances: 80 classes (original category ids, ascending), all instance classes;
    model class i is Mask2Former's contiguous class i."""
    ids = tuple(sorted(COCO80))
    return ClassList(name="coco", ids=ids, names=tuple(COCO80[i] for i in ids), instance_ids=ids)


# The paper's other 3D datasets, with ODIN's own class ids (odinseg/resources/*.json and
# S3DIS below transcribe the official lists; the model's class i is id i + 1 in each).
S3DIS: dict[int, str] = {
    1: "ceiling", 2: "floor", 3: "wall", 4: "beam", 5: "column", 6: "window", 7: "door",
    8: "table", 9: "chair", 10: "sofa", 11: "bookcase", 12: "board", 13: "clutter",
}  # fmt: skip


@functools.cache
def _resource_table(name: str) -> dict:
    return json.loads(importlib.resources.files("odinseg").joinpath(f"resources/{name}.json").read_text())


def s3dis() -> ClassList:
    """S3DIS: 13 classes (ODIN's ``S3DIS_NAME_MAP``: Mask3D's class index + 1; stairs are
    clutter); the official evaluation scores every class as instances, ceiling to clutter."""
    ids = tuple(S3DIS)
    return ClassList(name="s3dis", ids=ids, names=tuple(S3DIS[i] for i in ids), instance_ids=ids)


def matterport3d() -> ClassList:
    """Matterport3D: ODIN's 160 classes (ids 1..160); every class is an instance class in the
    official evaluation (wall, floor and ceiling included)."""
    rows = _resource_table("matterport3d")["classes"]
    ids = tuple(int(r["id"]) for r in rows)
    return ClassList(name="matterport3d", ids=ids, names=tuple(str(r["name"]) for r in rows), instance_ids=ids)


def matterport3d_to_nyu40() -> dict[int, int]:
    """Matterport3D class id -> NYU40 id of the 21 benchmark classes (0: none of them), the
    official ``MATTERPORT_ALL_CLASSES_TO_21``."""
    return {int(r["id"]): int(r["nyu40id"]) for r in _resource_table("matterport3d")["classes"]}


def matterport3d_houses(split: str) -> tuple[str, ...]:
    """The houses of a Matterport3D split (``train`` / ``val``) as ODIN's split lists hold them."""
    return tuple(_resource_table("matterport3d")[f"{split}_houses"])


def matterport3d21() -> ClassList:
    """Matterport3D's 21 ScanNet-style benchmark classes (ScanNet-20 + ceiling), NYU40 ids, all
    of them instance classes as in the official evaluation."""
    ids = tuple(sorted({*SCANNET20, 22}))
    return ClassList(name="matterport3d21", ids=ids, names=tuple(NYU40[i] for i in ids), instance_ids=ids)


def ai2thor() -> ClassList:
    """AI2THOR: ODIN's 117 object types (ids 1..117); instance evaluation drops Wall and Floor."""
    table = _resource_table("ai2thor")
    ids = tuple(int(r["id"]) for r in table["classes"])
    stuff = set(table["stuff_ids"])
    return ClassList(name="ai2thor", ids=ids, names=tuple(str(r["name"]) for r in table["classes"]),
                     instance_ids=tuple(i for i in ids if i not in stuff))


CLASS_LISTS = {"scannet20": scannet20, "scannet200": scannet200, "coco": coco, "matterport3d": matterport3d,
               "matterport3d21": matterport3d21, "s3dis": s3dis, "ai2thor": ai2thor}


def benchmark_gt_values(semantic, instance):
    """The ScanNet benchmark's instance ground truth per point: ``semantic * LABEL_DIVISOR +
    instance`` where ``instance > 0``, else 0. semantic, instance: [M] int arrays (instance
    ids below LABEL_DIVISOR; callers check, naming their input) -> [M]."""
    import numpy as np

    semantic, instance = np.asarray(semantic), np.asarray(instance)
    return np.where(instance > 0, semantic * LABEL_DIVISOR + instance, 0)

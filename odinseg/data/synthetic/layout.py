"""Procedural rooms: walls, floor and ScanNet-20 objects built from boxes and vertical cylinders.

World frame: z up, the room spans [0, Lx] x [0, Ly] x [0, Lz]. Walls and floor are solid slabs
just outside that box; every object is a few primitives with class-typical proportions and
random dimensions, placed without interpenetration (touching is allowed and used on purpose:
chair sets, cabinet and bookshelf rows). A room has a type (bedroom, office, ...) that decides
which classes co-occur.

Object-local frame of a builder: footprint centred on the origin, bottom at z = 0, the front
facing +y, the back (the side that goes against a wall) at y = -depth/2.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from odinseg.data.classes import SCANNET20
from odinseg.data.synthetic.appearance import Material, slot_material
from odinseg.data.synthetic.detail import IlluminationField, SurfaceDetail

CLASS_ID: dict[str, int] = {name: label for label, name in SCANNET20.items()}
ROOM_TYPES = ("bedroom", "living", "office", "kitchen", "bathroom", "conference")
# What a balanced room of each type holds besides SHELL_CLASSES: every labelled class its recipe
# can place. Bathrooms and kitchens hold the classes no other room does (toilet, bathtub, shower
# curtain, counter, refrigerator), so cycling the types spreads them over every split.
SHELL_CLASSES = ("wall", "floor", "door", "window", "curtain", "picture")
ROOM_CLASSES: dict[str, tuple[str, ...]] = {
    "bedroom": ("bed", "otherfurniture", "cabinet", "desk", "chair", "bookshelf"),
    "living": ("sofa", "table", "cabinet", "bookshelf", "chair"),
    "office": ("desk", "chair", "cabinet", "bookshelf", "table"),
    "kitchen": ("counter", "sink", "refrigerator", "cabinet", "table", "chair"),
    "bathroom": ("bathtub", "shower curtain", "toilet", "sink"),
    "conference": ("table", "chair", "cabinet"),
}
# A balanced room is re-drawn (from the same stream) until it holds all its classes.
BALANCE_ATTEMPTS = 40
WALL_THICKNESS = 0.1
# Touching within this (m) is not an overlap.
_TOLERANCE = 1e-6


@dataclass
class Primitive:
    """A box (``half`` = half extents along its local axes) or a vertical cylinder (``half`` =
    (radius, radius, half height)), rotated by ``yaw`` about +z around ``center``.
    ``faces``: which surfaces go into the target point cloud: box (-x, +x, -y, +y, -z, +z),
    cylinder (side, bottom, top)."""

    kind: str
    center: np.ndarray
    half: np.ndarray
    yaw: float
    object_index: int
    material: Material
    texture_offset: np.ndarray
    faces: tuple[bool, ...] = (True,) * 6
    # a wall inside the room box (apartment partitions, walls between rooms): rendered and
    # sampled like any object, not one of the room box's shell slabs
    interior: bool = False
    # procedural layer over the material (SynthConfig.surface_detail; None: the material alone)
    detail: SurfaceDetail | None = None

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """World points [N,3] -> this primitive's frame (centre at the origin)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        d = points - self.center
        return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)

    def corners(self) -> np.ndarray:
        """The 8 corners [8,3] of its bounding box (world)."""
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        local = signs * self.half
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        rotated = np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1],
                            local[:, 2]], axis=1)
        return rotated + self.center

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Points [N,3] strictly inside the solid grown by ``margin`` -> bool [N]."""
        local = self.to_local(points)
        h = self.half + margin
        if self.kind == "box":
            return np.all(np.abs(local) < h, axis=1)
        radial = local[:, 0] ** 2 + local[:, 1] ** 2
        return (radial < h[0] ** 2) & (np.abs(local[:, 2]) < h[2])


@dataclass
class SceneObject:
    """One labelled thing: ``semantic`` NYU40 id (0 = void), ``instance`` objectId + 1 (0 =
    none), ``group`` the touching set it was placed in (-1: none). ``box`` = (cx, cy, hx, hy,
    yaw, z0, z1): its footprint rectangle and height range."""

    label: str
    semantic: int
    instance: int
    group: int
    box: tuple[float, float, float, float, float, float, float]
    primitives: list[int] = field(default_factory=list)


@dataclass
class Layout:
    """A room: ``size`` (Lx, Ly, Lz), its primitives and objects, one point light."""

    size: np.ndarray
    room_type: str
    primitives: list[Primitive]
    objects: list[SceneObject]
    light: np.ndarray
    ambient: float
    # apartments (odinseg.data.synthetic.apartment): per room {"box": (x0, y0, x1, y1),
    # "type"}; doorways {"center": (x, y), "normal": axis 0/1, "width", "height", "rooms": (a, b)}
    rooms: list[dict] = field(default_factory=list)
    doorways: list[dict] = field(default_factory=list)
    # smooth light variation over the room (SynthConfig.surface_detail; None: the point light alone)
    illumination: IlluminationField | None = None

    @property
    def num_instances(self) -> int:
        """Labelled instances (walls and floor included)."""
        return sum(1 for o in self.objects if o.instance > 0)

    @cached_property
    def geometry(self) -> dict[str, np.ndarray]:
        """Stacked primitive geometry for the renderer, computed once (a layout is not
        modified after it is built): corners [P,8,3], center [P,3], half [P,3], yaw [P]."""
        return {"corners": np.stack([p.corners() for p in self.primitives]),
                "center": np.stack([p.center for p in self.primitives]),
                "half": np.stack([p.half for p in self.primitives]),
                "yaw": np.array([p.yaw for p in self.primitives])}


@dataclass
class LayoutConfig:
    """Room generation: sizes in metres, object counts exclude walls, floor and clutter."""

    room_size: tuple[float, float] = (3.0, 8.0)
    room_height: tuple[float, float] = (2.5, 3.0)
    min_objects: int = 8
    max_objects: int = 25
    objects_per_m2: float = 0.75
    ceiling: bool = False
    clutter: bool = True
    # every class the room type can hold (ROOM_CLASSES) is placed; see balanced_room_type
    balance: bool = False


# ------------------------------------------------------------------------ object builders

Part = tuple[str, tuple[float, float, float], tuple[float, float, float], str]


@dataclass
class Built:
    """A builder's result: parts (kind, centre, full size, material slot) in the object frame;
    for cylinders size = (diameter, diameter, height)."""

    parts: list[Part]
    width: float
    depth: float
    height: float


def _box(parts: list[Part], x: float, y: float, z0: float, sx: float, sy: float, sz: float,
         slot: str = "main") -> None:
    parts.append(("box", (x, y, z0 + sz / 2), (sx, sy, sz), slot))


def _cyl(parts: list[Part], x: float, y: float, z0: float, radius: float, height: float,
         slot: str = "main") -> None:
    parts.append(("cylinder", (x, y, z0 + height / 2), (2 * radius, 2 * radius, height), slot))


def _legs(parts: list[Part], w: float, d: float, height: float, size: float, inset: float = 0.0,
          slot: str = "main") -> None:
    for sx in (-1, 1):
        for sy in (-1, 1):
            _box(parts, sx * (w / 2 - size / 2 - inset), sy * (d / 2 - size / 2 - inset), 0.0,
                 size, size, height, slot)


def build_chair(rng: np.random.Generator) -> Built:
    variant = rng.choice(5, p=[0.45, 0.22, 0.1, 0.13, 0.1])
    if variant == 3:  # armchair: upholstered, low and wide
        w, d = rng.uniform(0.6, 0.9), rng.uniform(0.65, 0.9)
        seat_h, total_h = rng.uniform(0.36, 0.45), rng.uniform(0.7, 1.0)
        arm_w, back_t = rng.uniform(0.08, 0.16), rng.uniform(0.1, 0.18)
        parts: list[Part] = []
        _box(parts, 0, 0, 0, w - 2 * arm_w, d, seat_h)
        _box(parts, 0, -d / 2 + back_t / 2, seat_h, w - 2 * arm_w, back_t, total_h - seat_h)
        for sx in (-1, 1):
            _box(parts, sx * (w / 2 - arm_w / 2), 0, 0, arm_w, d, seat_h + rng.uniform(0.15, 0.25))
        return Built(parts, w, d, total_h)
    if variant == 4:  # bar chair: high round seat, low back
        r, seat_h = rng.uniform(0.17, 0.22), rng.uniform(0.6, 0.8)
        parts = []
        _cyl(parts, 0, 0, 0, r * 1.1, 0.03, "second")
        _cyl(parts, 0, 0, 0.03, 0.025, seat_h - 0.08, "second")
        _cyl(parts, 0, 0, seat_h - 0.05, r, 0.05)
        back_h = rng.uniform(0.0, 0.3)
        if back_h > 0.08:
            _box(parts, 0, -r + 0.02, seat_h, 2 * r * 0.8, 0.03, back_h)
        return Built(parts, 2 * r * 1.1, 2 * r * 1.1, seat_h + max(back_h, 0.0))
    w, d = rng.uniform(0.4, 0.6), rng.uniform(0.4, 0.58)
    seat_h, seat_t = rng.uniform(0.4, 0.52), rng.uniform(0.03, 0.08)
    back_h, back_t = rng.uniform(0.25, 0.6), rng.uniform(0.03, 0.07)
    parts = []
    if variant == 1:  # office chair: column on a round base
        base_r = min(w, d) / 2
        _cyl(parts, 0, 0, 0, base_r, 0.04, "second")
        _cyl(parts, 0, 0, 0.04, 0.03, seat_h - seat_t - 0.04, "second")
    else:
        _legs(parts, w, d, seat_h - seat_t, rng.uniform(0.025, 0.045), slot="second")
    _box(parts, 0, 0, seat_h - seat_t, w, d, seat_t)
    _box(parts, 0, -d / 2 + back_t / 2, seat_h, w, back_t, back_h)
    if variant == 2:  # armrests on posts
        arm_w, arm_h = 0.05, rng.uniform(0.18, 0.25)
        for sx in (-1, 1):
            _box(parts, sx * (w / 2 - arm_w / 2), d / 2 - 0.04, seat_h, arm_w, 0.04, arm_h - 0.03, "second")
            _box(parts, sx * (w / 2 - arm_w / 2), back_t / 2, seat_h + arm_h - 0.03, arm_w,
                 d - back_t, 0.03)
    return Built(parts, w, d, seat_h + back_h)


def build_table(rng: np.random.Generator, coffee: bool = False) -> Built:
    h = rng.uniform(0.38, 0.5) if coffee else rng.uniform(0.7, 0.78)
    top_t = rng.uniform(0.03, 0.06)
    parts: list[Part] = []
    if not coffee and rng.random() < 0.2:  # round pedestal table
        r = rng.uniform(0.4, 0.6)
        _cyl(parts, 0, 0, h - top_t, r, top_t)
        _cyl(parts, 0, 0, 0.03, rng.uniform(0.04, 0.07), h - top_t - 0.03, "second")
        _cyl(parts, 0, 0, 0, rng.uniform(0.2, 0.3), 0.03, "second")
        return Built(parts, 2 * r, 2 * r, h)
    if coffee:
        w, d = rng.uniform(0.7, 1.3), rng.uniform(0.45, 0.7)
    else:
        w, d = rng.uniform(0.6, 2.4), rng.uniform(0.5, 1.2)
    leg = rng.uniform(0.04, 0.08)
    _box(parts, 0, 0, h - top_t, w, d, top_t)
    inset = rng.uniform(0.0, 0.06)
    _legs(parts, w, d, h - top_t, leg, inset, "second")
    if rng.random() < 0.4:  # apron under the top
        apron = rng.uniform(0.06, 0.12)
        for sy in (-1, 1):
            _box(parts, 0, sy * (d / 2 - inset - 0.01), h - top_t - apron, w - 2 * inset - 2 * leg,
                 0.02, apron, "second")
    return Built(parts, w, d, h)


def build_desk(rng: np.random.Generator) -> Built:
    w, d, h = rng.uniform(0.8, 1.8), rng.uniform(0.5, 0.8), rng.uniform(0.7, 0.78)
    top_t = rng.uniform(0.025, 0.04)
    parts: list[Part] = []
    _box(parts, 0, 0, h - top_t, w, d, top_t)
    leg = rng.uniform(0.04, 0.06)
    if rng.random() < 0.6:  # drawer pedestal on one side
        pw = rng.uniform(0.35, 0.45)
        side = rng.choice([-1, 1])
        _box(parts, side * (w / 2 - pw / 2), 0, 0, pw, d - 0.04, h - top_t, "second")
        for k in range(3):
            _box(parts, side * (w / 2 - pw / 2), d / 2 - 0.02 + 0.005, 0.05 + k * (h - 0.1) / 3,
                 pw - 0.04, 0.01, (h - 0.1) / 3 - 0.02, "main")
        for sy in (-1, 1):
            _box(parts, -side * (w / 2 - leg / 2), sy * (d / 2 - leg / 2), 0, leg, leg, h - top_t, "second")
    else:
        _legs(parts, w, d, h - top_t, leg, slot="second")
    if rng.random() < 0.5:  # modesty panel at the back
        _box(parts, 0, -d / 2 + 0.03, h - top_t - 0.35, w * 0.6, 0.015, 0.35, "second")
    return Built(parts, w, d, h)


def build_bed(rng: np.random.Generator) -> Built:
    length, w = rng.uniform(1.9, 2.15), rng.choice([rng.uniform(0.9, 1.1), rng.uniform(1.35, 1.9)])
    frame_h, mattress_h = rng.uniform(0.2, 0.38), rng.uniform(0.15, 0.25)
    head_t, head_h = rng.uniform(0.04, 0.08), rng.uniform(0.8, 1.2)
    parts: list[Part] = []
    body = length - head_t
    _box(parts, 0, head_t / 2, 0, w, body, frame_h)
    _box(parts, 0, head_t / 2, frame_h, w - 0.04, body - 0.04, mattress_h, "bedding")
    _box(parts, 0, -length / 2 + head_t / 2, 0, w, head_t, head_h)
    num_pillows = 1 if w < 1.2 else 2
    for k in range(num_pillows):
        px = 0 if num_pillows == 1 else (k - 0.5) * w / 2
        _box(parts, px, -length / 2 + head_t + 0.22, frame_h + mattress_h,
             min(0.55, w / num_pillows - 0.08), 0.35, rng.uniform(0.08, 0.14), "bedding")
    if rng.random() < 0.35:
        _box(parts, 0, length / 2 - 0.02, 0, w, 0.04, frame_h + mattress_h + 0.1)
    return Built(parts, w, length, head_h)


def build_sofa(rng: np.random.Generator) -> Built:
    w, d = rng.uniform(1.4, 2.4), rng.uniform(0.8, 1.0)
    seat_h, total_h = rng.uniform(0.38, 0.46), rng.uniform(0.75, 0.95)
    back_t, arm_w, arm_h = rng.uniform(0.15, 0.25), rng.uniform(0.12, 0.25), rng.uniform(0.55, 0.68)
    parts: list[Part] = []
    base_h = seat_h - 0.12
    _box(parts, 0, 0, 0, w - 2 * arm_w, d, base_h)
    cushions = int(rng.integers(2, 4))
    inner = w - 2 * arm_w
    for k in range(cushions):
        cw = inner / cushions
        _box(parts, -inner / 2 + (k + 0.5) * cw, back_t / 2, base_h, cw - 0.01, d - back_t, 0.12)
    _box(parts, 0, -d / 2 + back_t / 2, base_h, inner, back_t, total_h - base_h)
    for sx in (-1, 1):
        _box(parts, sx * (w / 2 - arm_w / 2), 0, 0, arm_w, d, arm_h)
    return Built(parts, w, d, total_h)


def build_cabinet(rng: np.random.Generator, height: float | None = None,
                  depth: float | None = None) -> Built:
    w = rng.uniform(0.3, 1.2)
    d = depth if depth is not None else rng.uniform(0.3, 0.65)
    h = height if height is not None else (rng.uniform(0.4, 1.0) if rng.random() < 0.6
                                           else rng.uniform(1.0, 2.2))
    parts: list[Part] = []
    plinth = 0.06
    _box(parts, 0, -0.01, plinth, w, d - 0.02, h - plinth)
    _box(parts, 0, -0.03, 0, w - 0.04, d - 0.06, plinth, "handle")
    doors = 1 if w < 0.6 else 2
    border = 0.02
    dw = (w - 2 * border - (doors - 1) * 0.01) / doors
    for k in range(doors):
        x = -w / 2 + border + dw / 2 + k * (dw + 0.01)
        _box(parts, x, d / 2 - 0.01, plinth + border, dw, 0.02, h - plinth - 2 * border)
        hx = x + (dw / 2 - 0.05) * (1 if k == doors - 1 and doors > 1 else -1 if doors > 1 else 1)
        _box(parts, hx, d / 2 + 0.01, plinth + (h - plinth) * 0.55, 0.02, 0.02, 0.12, "handle")
    return Built(parts, w, d, h)


def build_bookshelf(rng: np.random.Generator, height: float | None = None) -> Built:
    w, d = rng.uniform(0.6, 1.6), rng.uniform(0.25, 0.45)
    h = height if height is not None else (rng.uniform(0.6, 1.0) if rng.random() < 0.3 else rng.uniform(1.0, 2.1))
    t = rng.uniform(0.018, 0.03)
    parts: list[Part] = []
    for sx in (-1, 1):
        _box(parts, sx * (w / 2 - t / 2), 0, 0, t, d, h)
    _box(parts, 0, -d / 2 + 0.005, 0, w - 2 * t, 0.01, h, "second")
    shelves = max(2, int(h / rng.uniform(0.3, 0.4)))
    for k in range(shelves + 1):
        z = min(k * (h - t) / shelves, h - t)
        _box(parts, 0, 0.005, z, w - 2 * t, d - 0.01, t)
    return Built(parts, w, d, h)


def build_refrigerator(rng: np.random.Generator) -> Built:
    if rng.random() < 0.3:  # under-counter / mini fridge
        w, d, h = rng.uniform(0.45, 0.6), rng.uniform(0.5, 0.6), rng.uniform(0.6, 0.9)
    else:
        w, d, h = rng.uniform(0.6, 0.9), rng.uniform(0.6, 0.75), rng.uniform(1.5, 1.9)
    parts: list[Part] = []
    _box(parts, 0, -0.02, 0, w, d - 0.04, h)
    split = h * rng.uniform(0.3, 0.4)
    freezer_top = rng.random() < 0.5
    lower = h - split if freezer_top else split
    _box(parts, 0, d / 2 - 0.02, 0.01, w - 0.01, 0.04, lower - 0.015)
    _box(parts, 0, d / 2 - 0.02, lower + 0.005, w - 0.01, 0.04, h - lower - 0.015)
    hx = w / 2 - 0.06
    _box(parts, hx, d / 2 + 0.02, lower - 0.45 if lower > 0.6 else 0.1, 0.025, 0.03, 0.35, "handle")
    _box(parts, hx, d / 2 + 0.02, lower + 0.08, 0.025, 0.03, min(0.35, h - lower - 0.15), "handle")
    return Built(parts, w, d, h)


def build_toilet(rng: np.random.Generator) -> Built:
    tank_w, tank_d, tank_h = rng.uniform(0.36, 0.48), rng.uniform(0.15, 0.22), rng.uniform(0.32, 0.42)
    r, bowl_h = rng.uniform(0.17, 0.21), rng.uniform(0.38, 0.42)
    parts: list[Part] = []
    depth = tank_d + 2 * r + 0.04
    y_tank = -depth / 2 + tank_d / 2
    _box(parts, 0, y_tank, bowl_h - 0.05, tank_w, tank_d, tank_h)
    _box(parts, 0, y_tank + 0.01, 0, tank_w * 0.5, tank_d, bowl_h - 0.05)
    y_bowl = -depth / 2 + tank_d + 0.02 + r
    _cyl(parts, 0, y_bowl, 0, r * 0.6, 0.15)
    _cyl(parts, 0, y_bowl, 0.15, r, bowl_h - 0.15)
    _cyl(parts, 0, y_bowl, bowl_h, r + 0.01, 0.025, "second")
    return Built(parts, max(tank_w, 2 * r + 0.02), depth, bowl_h - 0.05 + tank_h)


def build_sink(rng: np.random.Generator) -> Built:
    parts: list[Part] = []
    w, d = rng.uniform(0.45, 0.65), rng.uniform(0.38, 0.5)
    variant = rng.random()
    if variant < 0.3:  # wall-hung basin (placed with its bottom above the floor)
        h = rng.uniform(0.16, 0.25)
        _box(parts, 0, 0, 0, w, d, h)
    elif variant < 0.65:  # pedestal
        h = rng.uniform(0.8, 0.88)
        _cyl(parts, 0, -d / 2 + 0.12, 0, rng.uniform(0.07, 0.1), h - 0.18)
        _box(parts, 0, 0, h - 0.18, w, d, 0.18)
    else:  # vanity unit
        h = rng.uniform(0.8, 0.9)
        _box(parts, 0, -0.01, 0, w, d - 0.02, h - 0.05, "second")
        _box(parts, 0, 0, h - 0.05, w + 0.02, d, 0.05)
    _box(parts, 0, 0.02, h - 0.005, w * 0.6, d * 0.55, 0.01, "handle")
    _cyl(parts, 0, -d / 2 + 0.06, h, 0.015, rng.uniform(0.15, 0.25), "handle")
    return Built(parts, w + 0.02, d, h + 0.2)


def build_kitchen_sink(rng: np.random.Generator) -> Built:
    """A basin set into a counter top: sits on the counter (z = 0 is the top surface)."""
    parts: list[Part] = []
    w, d = rng.uniform(0.5, 0.8), rng.uniform(0.4, 0.48)
    _box(parts, 0, 0, 0, w, d, 0.02)
    _box(parts, 0, 0.01, 0.02, w - 0.06, d - 0.08, 0.005, "handle")
    _cyl(parts, 0, -d / 2 + 0.05, 0.02, 0.018, rng.uniform(0.2, 0.32), "handle")
    return Built(parts, w, d, 0.34)


def build_bathtub(rng: np.random.Generator) -> Built:
    length, w, h = rng.uniform(1.2, 1.9), rng.uniform(0.65, 0.85), rng.uniform(0.4, 0.65)
    rim, bottom = rng.uniform(0.06, 0.1), rng.uniform(0.1, 0.15)
    parts: list[Part] = []
    # long axis along x so that it can go against a wall with its long side
    _box(parts, 0, 0, 0, length, w, bottom)
    for sy in (-1, 1):
        _box(parts, 0, sy * (w / 2 - rim / 2), bottom, length, rim, h - bottom)
    for sx in (-1, 1):
        _box(parts, sx * (length / 2 - rim / 2), 0, bottom, rim, w - 2 * rim, h - bottom)
    return Built(parts, length, w, h)


def build_counter(rng: np.random.Generator, length: float | None = None) -> Built:
    length = length if length is not None else rng.uniform(1.2, 3.0)
    d, h = rng.uniform(0.55, 0.65), rng.uniform(0.86, 0.92)
    top_t = rng.uniform(0.03, 0.05)
    parts: list[Part] = []
    _box(parts, 0, -0.02, 0, length, d - 0.04, h - top_t, "second")
    _box(parts, 0, 0, h - top_t, length, d, top_t)
    panels = max(1, int(length / 0.5))
    pw = length / panels
    for k in range(panels):
        _box(parts, -length / 2 + (k + 0.5) * pw, d / 2 - 0.02 + 0.005, 0.1, pw - 0.02, 0.01,
             h - top_t - 0.15, "second")
    return Built(parts, length, d, h)


def build_otherfurniture(rng: np.random.Generator) -> Built:
    parts: list[Part] = []
    variant = rng.choice(["nightstand", "stool", "ottoman", "dresser", "rack", "side table", "bin"])
    if variant == "nightstand":
        w, d, h = rng.uniform(0.38, 0.55), rng.uniform(0.35, 0.5), rng.uniform(0.45, 0.65)
        _box(parts, 0, -0.01, 0, w, d - 0.02, h)
        for k in range(2):
            _box(parts, 0, d / 2 - 0.01, 0.05 + k * h / 2, w - 0.04, 0.02, h / 2 - 0.08, "second")
        return Built(parts, w, d, h)
    if variant == "stool":
        r, h = rng.uniform(0.15, 0.2), rng.uniform(0.45, 0.75)
        _cyl(parts, 0, 0, h - 0.04, r, 0.04)
        _cyl(parts, 0, 0, 0, r * 0.8, 0.025, "second")
        _cyl(parts, 0, 0, 0.025, 0.025, h - 0.065, "second")
        return Built(parts, 2 * r, 2 * r, h)
    if variant == "ottoman":
        w, d, h = rng.uniform(0.4, 0.9), rng.uniform(0.4, 0.6), rng.uniform(0.35, 0.45)
        _box(parts, 0, 0, 0, w, d, h)
        return Built(parts, w, d, h)
    if variant == "dresser":
        w, d, h = rng.uniform(0.8, 1.4), rng.uniform(0.4, 0.55), rng.uniform(0.75, 1.1)
        _box(parts, 0, -0.01, 0, w, d - 0.02, h)
        rows = int(rng.integers(3, 5))
        for k in range(rows):
            _box(parts, 0, d / 2 - 0.01, 0.04 + k * (h - 0.06) / rows, w - 0.04, 0.02,
                 (h - 0.06) / rows - 0.02, "second")
        return Built(parts, w, d, h)
    if variant == "rack":
        r, h = rng.uniform(0.2, 0.28), rng.uniform(1.6, 1.85)
        _cyl(parts, 0, 0, 0, r, 0.03, "second")
        _cyl(parts, 0, 0, 0.03, 0.02, h - 0.03)
        for k in range(2):
            _box(parts, 0, 0, h - 0.12 - 0.1 * k, 0.35, 0.02, 0.02)
        return Built(parts, 2 * r, 2 * r, h)
    if variant == "side table":
        r, h = rng.uniform(0.2, 0.32), rng.uniform(0.45, 0.65)
        _cyl(parts, 0, 0, h - 0.03, r, 0.03)
        _cyl(parts, 0, 0, 0.02, 0.025, h - 0.05, "second")
        _cyl(parts, 0, 0, 0, r * 0.7, 0.02, "second")
        return Built(parts, 2 * r, 2 * r, h)
    r, h = rng.uniform(0.12, 0.2), rng.uniform(0.3, 0.6)
    _cyl(parts, 0, 0, 0, r, h)
    return Built(parts, 2 * r, 2 * r, h)


def build_door(rng: np.random.Generator) -> Built:
    w, h, t = rng.uniform(0.7, 1.2), rng.uniform(1.95, 2.3), rng.uniform(0.03, 0.05)
    trim_w = rng.uniform(0.05, 0.09)
    parts: list[Part] = []
    _box(parts, 0, -0.05 + t / 2, 0, w, t, h)
    for sx in (-1, 1):
        _box(parts, sx * (w / 2 + trim_w / 2), -0.05 + (t + 0.015) / 2, 0, trim_w, t + 0.015, h + trim_w,
             "second")
    _box(parts, 0, -0.05 + (t + 0.015) / 2, h, w, t + 0.015, trim_w, "second")
    side = rng.choice([-1, 1])
    _box(parts, side * (w / 2 - 0.08), -0.05 + t + 0.03, rng.uniform(0.95, 1.05), 0.11, 0.05, 0.025,
         "handle")
    return Built(parts, w + 2 * trim_w, 0.1, h + trim_w)


def _shifted(parts: list[Part], dy: float, dz: float = 0.0) -> list[Part]:
    return [(k, (x, y + dy, z + dz), size, slot) for k, (x, y, z), size, slot in parts]


def build_window(rng: np.random.Generator) -> Built:
    """Frame, glass and bars; built with the back at y = 0, then centred."""
    if rng.random() < 0.3:  # small window
        w, h = rng.uniform(0.4, 1.0), rng.uniform(0.4, 0.9)
    else:
        w, h = rng.uniform(0.6, 1.8), rng.uniform(0.8, 1.6)
    depth, bar = rng.uniform(0.04, 0.08), rng.uniform(0.04, 0.07)
    parts: list[Part] = []
    sill = rng.random() < 0.5
    z = 0.03 if sill else 0.0
    _box(parts, 0, 0.005, z + bar, w - 2 * bar, 0.01, h - 2 * bar, "glass")
    for sx in (-1, 1):
        _box(parts, sx * (w / 2 - bar / 2), depth / 2, z, bar, depth, h)
    for zb in (z, z + h - bar):
        _box(parts, 0, depth / 2, zb, w - 2 * bar, depth, bar)
    if rng.random() < 0.6:
        _box(parts, 0, 0.01 + depth / 4, z + bar, 0.03, depth / 2, h - 2 * bar)
    if rng.random() < 0.4:
        _box(parts, 0, 0.01 + depth / 4, z + h / 2 - 0.015, w - 2 * bar, depth / 2, 0.03)
    total = depth
    if sill:
        total = depth + 0.04
        _box(parts, 0, total / 2, 0.0, w + 0.08, total, 0.03)
    return Built(_shifted(parts, -total / 2), w + 0.08 if sill else w, total, h + z)


def build_picture(rng: np.random.Generator) -> Built:
    w, h, t = rng.uniform(0.2, 1.4), rng.uniform(0.2, 1.1), rng.uniform(0.015, 0.04)
    frame = rng.uniform(0.01, 0.05)
    parts: list[Part] = []
    _box(parts, 0, t / 2, 0, w, t, h, "frame")
    _box(parts, 0, t + 0.0025, frame, w - 2 * frame, 0.005, h - 2 * frame, "canvas")
    return Built(_shifted(parts, -(t + 0.005) / 2), w, t + 0.005, h)


def _folds(parts: list[Part], rng: np.random.Generator, width: float, height: float,
           radius: float, y_back: float) -> None:
    """A hanging fabric: overlapping vertical cylinders whose union forms the folds."""
    count = max(2, int(math.ceil(width / (1.4 * radius))))
    pitch = (width - 2 * radius) / (count - 1)
    for k in range(count):
        y = y_back + radius + (rng.uniform(0.0, 0.02) if k % 2 else 0.0)
        _cyl(parts, -width / 2 + radius + k * pitch, y, 0.0, radius, height)


def build_curtain(rng: np.random.Generator, height: float) -> Built:
    """A curtain panel hanging 2 cm in front of the wall (placed at its bottom height)."""
    w, r = rng.uniform(0.5, 1.4), rng.uniform(0.035, 0.07)
    parts: list[Part] = []
    depth = 2 * r + 0.04
    _folds(parts, rng, w, height, r, -depth / 2 + 0.02)
    return Built(parts, w, depth, height)


def build_shower_curtain(rng: np.random.Generator, length: float, height: float) -> Built:
    r = rng.uniform(0.025, 0.045)
    parts: list[Part] = []
    depth = 2 * r + 0.02
    _folds(parts, rng, length, height, r, -depth / 2)
    return Built(parts, length, depth, height)


def build_clutter(rng: np.random.Generator) -> Built:
    """Unlabelled small things (boxes, books, bottles) on surfaces: void in the labels."""
    parts: list[Part] = []
    if rng.random() < 0.5:
        w, d, h = rng.uniform(0.1, 0.4), rng.uniform(0.1, 0.3), rng.uniform(0.03, 0.25)
        _box(parts, 0, 0, 0, w, d, h)
        return Built(parts, w, d, h)
    r, h = rng.uniform(0.03, 0.08), rng.uniform(0.08, 0.3)
    _cyl(parts, 0, 0, 0, r, h)
    return Built(parts, 2 * r, 2 * r, h)


# ----------------------------------------------------------------------------- placement


def _overlap_1d(a0: float, a1: float, b0: float, b1: float) -> bool:
    return min(a1, b1) - max(a0, b0) > _TOLERANCE


def _rect_corners(box: tuple) -> np.ndarray:
    cx, cy, hx, hy, yaw = box[:5]
    c, s = math.cos(yaw), math.sin(yaw)
    lx, ly = np.array([-hx, hx, hx, -hx]), np.array([-hy, -hy, hy, hy])
    return np.stack([cx + c * lx - s * ly, cy + s * lx + c * ly], axis=1)


def boxes_overlap(a: tuple, b: tuple) -> bool:
    """Do two objects' boxes (cx, cy, hx, hy, yaw, z0, z1) overlap in volume (touching is not
    overlap)? Separating-axis test on the footprints plus the height ranges."""
    if not _overlap_1d(a[5], a[6], b[5], b[6]):
        return False
    ca, cb = _rect_corners(a), _rect_corners(b)
    for yaw in (a[4], b[4]):
        for axis in (np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])):
            pa = ca[:, 0] * axis[0] + ca[:, 1] * axis[1]
            pb = cb[:, 0] * axis[0] + cb[:, 1] * axis[1]
            if not _overlap_1d(pa.min(), pa.max(), pb.min(), pb.max()):
                return False
    return True


class _Builder:
    """Accumulates primitives and objects, and checks placements for collisions."""

    def __init__(self, rng: np.random.Generator, size: np.ndarray, config: LayoutConfig) -> None:
        self.rng = rng
        self.size = size
        self.config = config
        self.primitives: list[Primitive] = []
        self.objects: list[SceneObject] = []
        self.keep_out: list[tuple] = []  # free space in front of doors
        self.solid: list[tuple] = []  # boxes no object may overlap (partitions, doorways)
        self.outer_walls: tuple[int, ...] = (0, 1, 2, 3)  # walls that may hold windows
        self.next_instance = 1
        self.next_group = 0

    # -- random choices that decide which classes a room holds
    def chance(self, p: float) -> bool:
        """``rng.random() < p``, always true in a balanced room; the draw is made either way, so
        an unbalanced room is drawn as it always was."""
        return bool(self.rng.random() < p) or self.config.balance

    def at_least_one(self, count: int) -> int:
        """``count``, raised to 1 in a balanced room."""
        return max(count, 1) if self.config.balance else count

    # -- geometry helpers
    def wall_length(self, wall: int) -> float:
        return float(self.size[0] if wall % 2 == 0 else self.size[1])

    def wall_pose(self, wall: int, s: float, offset: float) -> tuple[float, float, float]:
        """World (x, y, yaw) of a point ``s`` along wall ``wall`` and ``offset`` into the room;
        local +x runs along the wall, +y into the room."""
        lx, ly = float(self.size[0]), float(self.size[1])
        if wall == 0:
            return s, offset, 0.0
        if wall == 1:
            return lx - offset, s, math.pi / 2
        if wall == 2:
            return lx - s, ly - offset, math.pi
        return offset, ly - s, -math.pi / 2

    def inside_room(self, box: tuple) -> bool:
        corners = _rect_corners(box)
        eps = 1e-6
        return bool((corners >= -eps).all() and (corners[:, 0] <= self.size[0] + eps).all()
                    and (corners[:, 1] <= self.size[1] + eps).all() and box[6] <= self.size[2])

    def free(self, box: tuple, ignore: tuple[int, ...] = (), floor_object: bool = True) -> bool:
        if not self.inside_room(box):
            return False
        for index, obj in enumerate(self.objects):
            if index in ignore or obj.label in ("wall", "floor", "ceiling"):
                continue
            if boxes_overlap(box, obj.box):
                return False
        for zone in self.solid:
            if boxes_overlap(box, zone):
                return False
        if floor_object:
            for zone in self.keep_out:
                if boxes_overlap(box, zone):
                    return False
        return True

    # -- adding things
    def add(self, built: Built, label: str, x: float, y: float, yaw: float, z0: float = 0.0,
            group: int = -1, materials: dict[str, Material] | None = None,
            jitter: float = 0.0) -> int:
        """Add ``built`` at (x, y, z0) rotated by yaw; returns the object index."""
        rng = self.rng
        semantic = CLASS_ID.get(label, 0)
        instance = 0
        if semantic:
            instance = self.next_instance
            self.next_instance += 1
        index = len(self.objects)
        base = dict(materials or {})
        for _, _, _, slot in built.parts:
            if slot not in base:
                base[slot] = slot_material(rng, _slot_family(label, slot))
        if jitter:
            base = {k: m.jittered(rng, jitter) for k, m in base.items()}
        c, s = math.cos(yaw), math.sin(yaw)
        obj = SceneObject(label, semantic, instance, group,
                          (x, y, built.width / 2, built.depth / 2, yaw, z0, z0 + built.height))
        for kind, center, full, slot in built.parts:
            cx, cy, cz = center
            world = np.array([x + c * cx - s * cy, y + s * cx + c * cy, z0 + cz])
            half = np.array(full, dtype=np.float64) / 2
            faces = (True,) * 6 if kind == "box" else (True,) * 3
            obj.primitives.append(len(self.primitives))
            self.primitives.append(Primitive(kind, world, half, yaw, index, base[slot],
                                             rng.uniform(-5, 5, 3), faces))
        self.objects.append(obj)
        return index

    def box_of(self, built: Built, x: float, y: float, yaw: float, z0: float = 0.0) -> tuple:
        return (x, y, built.width / 2, built.depth / 2, yaw, z0, z0 + built.height)

    def new_group(self) -> int:
        self.next_group += 1
        return self.next_group - 1


def _slot_family(label: str, slot: str) -> str:
    """The material-family table row for a part slot of an object class."""
    if slot == "main":
        return label
    if slot == "second":
        return {"chair": "chair", "table": "table", "desk": "desk", "sink": "cabinet",
                "counter": "cabinet", "bookshelf": "bookshelf", "door": "door",
                "otherfurniture": "otherfurniture"}.get(label, "handle")
    return slot


# --------------------------------------------------------------------------- room recipes


def _against_wall(b: _Builder, built: Built, label: str, *, tries: int = 30,
                  walls: tuple[int, ...] = (0, 1, 2, 3), offset: float = 0.0, z0: float = 0.0,
                  group: int = -1, materials: dict | None = None, jitter: float = 0.0,
                  floor_object: bool = True) -> int | None:
    for _ in range(tries):
        wall = int(b.rng.choice(walls))
        length = b.wall_length(wall)
        if built.width > length - 0.02:
            continue
        s = b.rng.uniform(built.width / 2 + 0.01, length - built.width / 2 - 0.01)
        x, y, yaw = b.wall_pose(wall, s, offset + built.depth / 2)
        box = b.box_of(built, x, y, yaw, z0)
        if b.free(box, floor_object=floor_object):
            return b.add(built, label, x, y, yaw, z0, group, materials, jitter)
    return None


def _free_standing(b: _Builder, built: Built, label: str, *, tries: int = 30, margin: float = 0.3,
                   group: int = -1, materials: dict | None = None, jitter: float = 0.0,
                   yaw: float | None = None) -> int | None:
    lx, ly = float(b.size[0]), float(b.size[1])
    for _ in range(tries):
        r = max(built.width, built.depth) / 2
        if lx - 2 * (margin + r) <= 0 or ly - 2 * (margin + r) <= 0:
            return None
        x = b.rng.uniform(margin + r, lx - margin - r)
        y = b.rng.uniform(margin + r, ly - margin - r)
        angle = yaw if yaw is not None else (b.rng.integers(0, 4) * math.pi / 2
                                             + b.rng.normal(0, 0.15))
        box = b.box_of(built, x, y, angle)
        if b.free(box):
            return b.add(built, label, x, y, angle, 0.0, group, materials, jitter)
    return None


def _row_against_wall(b: _Builder, builds: list[Built], label: str, *, gap: float = 0.0,
                      jitter: float = 0.08, tries: int = 30, z0: float = 0.0) -> list[int]:
    """Several objects of one class side by side along a wall, touching when gap = 0."""
    total = sum(bt.width for bt in builds) + gap * (len(builds) - 1)
    materials = {slot: slot_material(b.rng, _slot_family(label, slot))
                 for slot in sorted({p[3] for bt in builds for p in bt.parts})}  # sorted: no hash order
    group = b.new_group()
    for _ in range(tries):
        wall = int(b.rng.integers(0, 4))
        length = b.wall_length(wall)
        if total > length - 0.02:
            continue
        s0 = b.rng.uniform(0.01, length - total - 0.01)
        boxes, s = [], s0
        for bt in builds:
            x, y, yaw = b.wall_pose(wall, s + bt.width / 2, bt.depth / 2)
            boxes.append((bt, x, y, yaw))
            s += bt.width + gap
        if all(b.free(b.box_of(bt, x, y, yaw, z0), floor_object=z0 < 0.5) for bt, x, y, yaw in boxes):
            return [b.add(bt, label, x, y, yaw, z0, group, materials, jitter)
                    for bt, x, y, yaw in boxes]
    return []


def _chairs_around(b: _Builder, table: int, count: int) -> list[int]:
    """Chairs facing the table's sides; neighbours often touch."""
    obj = b.objects[table]
    cx, cy, hx, hy, yaw = obj.box[:5]
    rng = b.rng
    template = build_chair(rng)
    materials = {slot: slot_material(rng, _slot_family("chair", slot)) for slot in ("main", "second")}
    touching = rng.random() < 0.7
    gap_side = 0.0 if touching else rng.uniform(0.03, 0.25)
    gap_table = 0.0 if rng.random() < 0.4 else rng.uniform(0.02, 0.2)
    group = b.new_group()
    slots = []
    for side, half_len, half_off, turn in ((1, hx, hy, math.pi), (-1, hx, hy, 0.0),
                                          (2, hy, hx, math.pi / 2), (-2, hy, hx, -math.pi / 2)):
        fit = max(1, int((2 * half_len + 0.1 + gap_side) / (template.width + gap_side)))
        span = fit * template.width + (fit - 1) * gap_side
        for k in range(fit):
            along = -span / 2 + template.width / 2 + k * (template.width + gap_side)
            off = half_off + gap_table + template.depth / 2
            if abs(side) == 1:
                local = (along, side * off)
            else:
                local = (np.sign(side) * off, along)
            slots.append((abs(side), local, yaw + turn))
    order = rng.permutation(len(slots))
    # prefer the long sides so that chairs come in rows
    order = sorted(order, key=lambda i: 0 if slots[i][0] == 1 else 1)
    placed: list[int] = []
    c, s = math.cos(yaw), math.sin(yaw)
    for i in order:
        if len(placed) >= count:
            break
        _, (lx, ly), angle = slots[i]
        x, y = cx + c * lx - s * ly, cy + s * lx + c * ly
        box = b.box_of(template, x, y, angle)
        if b.free(box):
            placed.append(b.add(template, "chair", x, y, angle, 0.0, group, materials, 0.08))
    return placed


def _door(b: _Builder) -> None:
    built = build_door(b.rng)
    if built.height > b.size[2] - 0.05:
        return
    index = _against_wall(b, built, "door", tries=40, floor_object=True)
    if index is not None:
        x, y, _, _, yaw = b.objects[index].box[:5]
        c, s = math.cos(yaw), math.sin(yaw)
        depth = 0.8
        zx, zy = x - s * (built.depth / 2 + depth / 2), y + c * (built.depth / 2 + depth / 2)
        b.keep_out.append((zx, zy, built.width / 2, depth / 2, yaw, 0.0, 2.2))


def _window_with_curtains(b: _Builder, curtains: bool) -> None:
    rng = b.rng
    built = build_window(rng)
    lz = float(b.size[2])
    sill = rng.uniform(0.6, 1.0) if built.height > 0.9 else rng.uniform(0.8, 1.7)
    if sill + built.height > lz - 0.1:
        sill = lz - 0.1 - built.height
    if sill < 0.3:
        return
    index = _against_wall(b, built, "window", z0=sill, floor_object=False, walls=b.outer_walls)
    if index is None or not curtains:
        return
    x, y, hx, hy, yaw = b.objects[index].box[:5]
    c, s = math.cos(yaw), math.sin(yaw)
    top = min(lz - 0.05, sill + built.height + rng.uniform(0.05, 0.35))
    bottom = rng.uniform(0.0, 0.05) if rng.random() < 0.5 else max(0.0, sill - rng.uniform(0.0, 0.3))
    materials = {"main": slot_material(rng, "curtain")}
    group = b.new_group()
    for side in (-1, 1):
        if rng.random() < 0.25:
            continue
        curtain = build_curtain(rng, top - bottom)
        along = side * (hx - curtain.width * rng.uniform(0.2, 0.5))
        off = -hy + 2 * hy + 0.01 + curtain.depth / 2
        cx, cy = x + c * along - s * off, y + s * along + c * off
        box = b.box_of(curtain, cx, cy, yaw, bottom)
        if b.free(box, floor_object=bottom < 0.5):
            b.add(curtain, "curtain", cx, cy, yaw, bottom, group, materials, 0.05)


def _pictures(b: _Builder, count: int) -> None:
    for _ in range(count):
        built = build_picture(b.rng)
        z0 = max(0.5, b.rng.uniform(1.0, 2.0) - built.height / 2)
        if z0 + built.height < b.size[2] - 0.1:
            _against_wall(b, built, "picture", z0=z0, floor_object=False)


def _bathroom(b: _Builder) -> None:
    rng = b.rng
    tub = build_bathtub(rng)
    # in a corner: long side against a wall, one end against the next wall
    for _ in range(20):
        wall = int(rng.integers(0, 4))
        length = b.wall_length(wall)
        if tub.width > length - 0.05:
            continue
        s = tub.width / 2 if rng.random() < 0.5 else length - tub.width / 2
        x, y, yaw = b.wall_pose(wall, s, tub.depth / 2)
        box = b.box_of(tub, x, y, yaw)
        if not b.free(box):
            continue
        b.add(tub, "bathtub", x, y, yaw)
        if b.chance(0.85):
            bottom = tub.height + rng.uniform(0.02, 0.15)
            top = min(float(b.size[2]) - 0.1, rng.uniform(1.85, 2.05))
            curtain = build_shower_curtain(rng, tub.width - 0.02, top - bottom)
            c, sn = math.cos(yaw), math.sin(yaw)
            off = tub.depth / 2 - curtain.depth / 2 - 0.01
            cx, cy = x - sn * off, y + c * off
            if b.free(b.box_of(curtain, cx, cy, yaw, bottom), floor_object=False):
                b.add(curtain, "shower curtain", cx, cy, yaw, bottom)
        break
    _against_wall(b, build_toilet(rng), "toilet")
    sink = build_sink(rng)
    _against_wall(b, sink, "sink", z0=rng.uniform(0.62, 0.72) if sink.height < 0.5 else 0.0,
                  floor_object=sink.height > 0.5)
    if b.chance(0.6):
        _against_wall(b, build_cabinet(rng), "cabinet")
    if rng.random() < 0.3:
        _wall_cabinets(b)


def _kitchen(b: _Builder) -> None:
    rng = b.rng
    counter = build_counter(rng, min(rng.uniform(1.2, 3.0), float(b.size.min()) - 0.7))
    index = _against_wall(b, counter, "counter")
    if index is not None and b.chance(0.8):
        x, y, hx, hy, yaw, _, z1 = b.objects[index].box
        sink = build_kitchen_sink(rng)
        c, s = math.cos(yaw), math.sin(yaw)
        along = rng.uniform(-hx + sink.width / 2 + 0.05, hx - sink.width / 2 - 0.05) \
            if hx * 2 > sink.width + 0.1 else 0.0
        b.add(sink, "sink", x + c * along, y + s * along, yaw, z1)
    if b.chance(0.8):
        _against_wall(b, build_refrigerator(rng), "refrigerator")
    height, depth = rng.uniform(0.6, 0.9), rng.uniform(0.4, 0.6)
    _row_against_wall(b, [build_cabinet(rng, height, depth) for _ in range(int(rng.integers(2, 5)))],
                      "cabinet")
    if rng.random() < 0.7:
        _wall_cabinets(b)
    table = _free_standing(b, build_table(rng), "table")
    if table is not None:
        _chairs_around(b, table, int(rng.integers(2, 5)))


def _wall_cabinets(b: _Builder) -> None:
    """A row of upper cabinets hung on a wall (kitchens, bathrooms, offices)."""
    rng = b.rng
    height, depth = rng.uniform(0.5, 0.8), rng.uniform(0.3, 0.38)
    z0 = min(rng.uniform(1.35, 1.6), float(b.size[2]) - height - 0.1)
    _row_against_wall(b, [build_cabinet(rng, height, depth) for _ in range(int(rng.integers(1, 4)))],
                      "cabinet", z0=z0)


def _bedroom(b: _Builder) -> None:
    rng = b.rng
    bed = _against_wall(b, build_bed(rng), "bed")
    if bed is not None:
        x, y, hx, hy, yaw = b.objects[bed].box[:5]
        c, s = math.cos(yaw), math.sin(yaw)
        for side in (-1, 1):
            if b.chance(0.6):
                stand = build_otherfurniture(rng)
                gap = 0.0 if rng.random() < 0.5 else rng.uniform(0.02, 0.1)
                along = side * (hx + gap + stand.width / 2)
                off = -hy + stand.depth / 2
                sx, sy = x + c * along - s * off, y + s * along + c * off
                if b.free(b.box_of(stand, sx, sy, yaw)):
                    b.add(stand, "otherfurniture", sx, sy, yaw)
    if b.chance(0.7):
        _against_wall(b, build_cabinet(rng, rng.uniform(1.6, 2.0)), "cabinet")
    if b.chance(0.5):
        _desk_with_chair(b)
    if b.chance(0.4):
        _against_wall(b, build_bookshelf(rng), "bookshelf")


def _desk_with_chair(b: _Builder) -> None:
    rng = b.rng
    desk = _against_wall(b, build_desk(rng), "desk")
    if desk is None:
        return
    x, y, hx, hy, yaw = b.objects[desk].box[:5]
    chair = build_chair(rng)
    c, s = math.cos(yaw), math.sin(yaw)
    off = hy + (0.0 if rng.random() < 0.3 else rng.uniform(0.02, 0.3)) + chair.depth / 2
    angle = yaw + math.pi + rng.normal(0, 0.2)
    cx, cy = x - s * off, y + c * off
    if b.free(b.box_of(chair, cx, cy, angle)):
        b.add(chair, "chair", cx, cy, angle)


def _living(b: _Builder) -> None:
    rng = b.rng
    sofa = _against_wall(b, build_sofa(rng), "sofa")
    if sofa is not None:
        x, y, hx, hy, yaw = b.objects[sofa].box[:5]
        table = build_table(rng, coffee=True)
        c, s = math.cos(yaw), math.sin(yaw)
        off = hy + rng.uniform(0.3, 0.5) + table.depth / 2
        tx, ty = x - s * off, y + c * off
        if b.free(b.box_of(table, tx, ty, yaw)):
            b.add(table, "table", tx, ty, yaw)
    if rng.random() < 0.5:
        _free_standing(b, build_sofa(rng), "sofa")
    if b.chance(0.6):
        _against_wall(b, build_cabinet(rng, rng.uniform(0.45, 0.7)), "cabinet")
    if b.chance(0.6):
        _row_against_wall(b, [build_bookshelf(rng, rng.uniform(1.6, 2.0))
                              for _ in range(int(rng.integers(1, 3)))], "bookshelf")
    for _ in range(b.at_least_one(int(rng.integers(0, 3)))):
        _free_standing(b, build_chair(rng), "chair")


def _desk_row(b: _Builder) -> None:
    """Two or three desks side by side along a wall, a chair at each."""
    rng = b.rng
    depth, height = rng.uniform(0.6, 0.8), rng.uniform(0.72, 0.76)
    desks = []
    for _ in range(int(rng.integers(2, 4))):
        desk = build_desk(rng)
        parts = [(k, (x, y * depth / desk.depth, z * height / desk.height), (sx, sy * depth / desk.depth,
                  sz * height / desk.height), slot) for k, (x, y, z), (sx, sy, sz), slot in desk.parts]
        desks.append(Built(parts, desk.width, depth, height))
    for index in _row_against_wall(b, desks, "desk"):
        x, y, hx, hy, yaw = b.objects[index].box[:5]
        chair = build_chair(rng)
        c, s = math.cos(yaw), math.sin(yaw)
        off = hy + rng.uniform(0.0, 0.3) + chair.depth / 2
        angle = yaw + math.pi + rng.normal(0, 0.2)
        cx, cy = x - s * off, y + c * off
        if b.free(b.box_of(chair, cx, cy, angle)):
            b.add(chair, "chair", cx, cy, angle)


def _office(b: _Builder) -> None:
    rng = b.rng
    if rng.random() < 0.5:
        _desk_row(b)
    for _ in range(int(rng.integers(1, 3))):
        _desk_with_chair(b)
    if b.chance(0.7):
        height = rng.uniform(0.7, 1.4)
        _row_against_wall(b, [build_cabinet(rng, height, 0.5) for _ in range(int(rng.integers(2, 4)))],
                          "cabinet")
    if b.chance(0.6):
        _row_against_wall(b, [build_bookshelf(rng, rng.uniform(1.5, 2.0))
                              for _ in range(int(rng.integers(1, 4)))], "bookshelf")
    if b.chance(0.5):
        table = _free_standing(b, build_table(rng), "table")
        if table is not None:
            _chairs_around(b, table, int(rng.integers(2, 5)))
    if rng.random() < 0.25:
        _wall_cabinets(b)


def _conference(b: _Builder) -> None:
    rng = b.rng
    table = _free_standing(b, build_table(rng), "table", margin=0.8)
    if table is not None:
        _chairs_around(b, table, int(rng.integers(4, 9)))
    if rng.random() < 0.7:
        template = build_chair(rng)
        _row_against_wall(b, [template] * int(rng.integers(2, 6)), "chair", jitter=0.08)
    if b.chance(0.5):
        _against_wall(b, build_cabinet(rng), "cabinet")


_RECIPES: dict[str, Callable[[_Builder], None]] = {
    "bedroom": _bedroom, "living": _living, "office": _office, "kitchen": _kitchen,
    "bathroom": _bathroom, "conference": _conference,
}
_FILLERS: tuple[tuple[str, float], ...] = (
    ("chair", 0.22), ("otherfurniture", 0.28), ("cabinet", 0.15), ("picture", 0.15),
    ("table", 0.08), ("bookshelf", 0.07), ("desk", 0.05),
)


def _filler(b: _Builder) -> None:
    rng = b.rng
    names = [n for n, _ in _FILLERS]
    p = np.array([w for _, w in _FILLERS])
    name = names[int(rng.choice(len(names), p=p / p.sum()))]
    if name == "picture":
        _pictures(b, 1)
    elif name == "chair" and rng.random() < 0.4:  # a set of touching chairs
        template = build_chair(rng)
        _row_against_wall(b, [template] * int(rng.integers(2, 5)), "chair")
    elif name == "cabinet" and rng.random() < 0.4:  # a row of cabinets of one height
        height, depth = rng.uniform(0.5, 1.2), rng.uniform(0.4, 0.6)
        _row_against_wall(b, [build_cabinet(rng, height, depth) for _ in range(int(rng.integers(2, 4)))],
                          "cabinet")
    elif name == "chair":
        _free_standing(b, build_chair(rng), "chair")
    elif name == "table":
        _free_standing(b, build_table(rng), "table")
    elif name == "desk":
        _desk_with_chair(b)
    else:
        builder = {"otherfurniture": build_otherfurniture, "cabinet": build_cabinet,
                   "bookshelf": build_bookshelf}[name]
        if rng.random() < 0.7:
            _against_wall(b, builder(rng), name)
        else:
            _free_standing(b, builder(rng), name)


def _clutter_on_surfaces(b: _Builder) -> None:
    """Unlabelled things on tables, desks, counters and shelves (void in the labels)."""
    rng = b.rng
    hosts = [i for i, o in enumerate(b.objects) if o.label in ("table", "desk", "counter", "otherfurniture")]
    for host in hosts:
        if rng.random() > 0.6:
            continue
        x, y, hx, hy, yaw, _, z1 = b.objects[host].box
        # only flat tops: a box part reaching the object's top and spanning most of it
        flat = [b.primitives[p] for p in b.objects[host].primitives
                if b.primitives[p].kind == "box" and b.primitives[p].half[0] > 0.8 * hx
                and abs(b.primitives[p].center[2] + b.primitives[p].half[2] - z1) < 1e-6]
        if not flat:
            continue
        top = z1
        for _ in range(int(rng.integers(1, 4))):
            item = build_clutter(rng)
            if item.width > 2 * hx - 0.05 or item.depth > 2 * hy - 0.05:
                continue
            c, s = math.cos(yaw), math.sin(yaw)
            lx_ = rng.uniform(-hx + item.width / 2, hx - item.width / 2)
            ly_ = rng.uniform(-hy + item.depth / 2, hy - item.depth / 2)
            px, py = x + c * lx_ - s * ly_, y + s * lx_ + c * ly_
            box = b.box_of(item, px, py, yaw, top)
            if b.free(box, ignore=(host,), floor_object=False):
                b.add(item, "clutter", px, py, yaw, top)


def _room_shell(b: _Builder) -> None:
    """Floor, four walls (and the ceiling) as slabs outside the room box."""
    rng = b.rng
    lx, ly, lz = (float(v) for v in b.size)
    t = WALL_THICKNESS
    wall_material = slot_material(rng, "wall")
    shells = [
        ("floor", (lx / 2, ly / 2, -t / 2), (lx / 2 + t, ly / 2 + t, t / 2), 5, slot_material(rng, "floor")),
        ("wall", (lx / 2, -t / 2, lz / 2), (lx / 2 + t, t / 2, lz / 2), 3, None),
        ("wall", (lx + t / 2, ly / 2, lz / 2), (t / 2, ly / 2 + t, lz / 2), 0, None),
        ("wall", (lx / 2, ly + t / 2, lz / 2), (lx / 2 + t, t / 2, lz / 2), 2, None),
        ("wall", (-t / 2, ly / 2, lz / 2), (t / 2, ly / 2 + t, lz / 2), 1, None),
    ]
    if b.config.ceiling:
        shells.append(("ceiling", (lx / 2, ly / 2, lz + t / 2), (lx / 2 + t, ly / 2 + t, t / 2), 4,
                       slot_material(rng, "ceiling")))
    for label, center, half, face, material in shells:
        if material is None:
            material = wall_material.jittered(rng, 0.03) if rng.random() < 0.8 else slot_material(rng, "wall")
        semantic = CLASS_ID.get(label, 0)
        instance = 0
        if semantic:
            instance = b.next_instance
            b.next_instance += 1
        faces = tuple(i == face for i in range(6))
        index = len(b.objects)
        obj = SceneObject(label, semantic, instance, -1, (center[0], center[1], half[0], half[1], 0.0,
                                                          center[2] - half[2], center[2] + half[2]))
        obj.primitives.append(len(b.primitives))
        b.primitives.append(Primitive("box", np.array(center), np.array(half), 0.0, index, material,
                                      rng.uniform(-5, 5, 3), faces))
        b.objects.append(obj)


def balanced_room_type(index: int) -> str:
    """The room type of scene ``index`` in a balanced dataset: the types in turn, so any six
    consecutive scenes (any split of six or more) hold one room of each type."""
    return ROOM_TYPES[int(index) % len(ROOM_TYPES)]


def required_classes(room_type: str) -> frozenset[str]:
    """The classes a balanced room of ``room_type`` holds."""
    return frozenset(SHELL_CLASSES + ROOM_CLASSES[room_type])


def generate_layout(rng: np.random.Generator, config: LayoutConfig | None = None,
                    room_type: str | None = None) -> Layout:
    """A random furnished room (see the module docstring). With ``config.balance`` the room
    holds every class of ``required_classes(room_type)``: it is drawn again until it does (a
    placement can fail in a small room), keeping the fullest of ``BALANCE_ATTEMPTS`` draws."""
    config = config or LayoutConfig()
    if room_type is None:
        room_type = ROOM_TYPES[int(rng.choice(len(ROOM_TYPES), p=[0.22, 0.2, 0.2, 0.14, 0.12, 0.12]))]
    if room_type not in ROOM_CLASSES:
        raise ValueError(f"room type: expected one of {', '.join(ROOM_TYPES)}, got {room_type!r}")
    if not config.balance:
        return _furnished_room(rng, config, room_type)
    required = required_classes(room_type)
    best, best_missing = None, None
    for _ in range(BALANCE_ATTEMPTS):
        layout = _furnished_room(rng, config, room_type)
        missing = len(required - {o.label for o in layout.objects})
        if best is None or missing < best_missing:
            best, best_missing = layout, missing
        if missing == 0:
            break
    return best


def _furnished_room(rng: np.random.Generator, config: LayoutConfig, room_type: str) -> Layout:
    lo, hi = config.room_size
    if room_type == "bathroom":
        hi = min(hi, max(lo, 4.5))
    size = np.array([rng.uniform(lo, hi), rng.uniform(lo, hi), rng.uniform(*config.room_height)])
    b = _Builder(rng, size, config)
    _room_shell(b)
    num_shell = len(b.objects)
    target = int(np.clip(round(size[0] * size[1] * config.objects_per_m2), config.min_objects,
                         config.max_objects))
    _door(b)
    if rng.random() < 0.25:
        _door(b)
    for _ in range(int(rng.integers(1, 3))):
        _window_with_curtains(b, curtains=b.chance(0.6))
    _RECIPES[room_type](b)
    _pictures(b, b.at_least_one(int(rng.integers(0, 3))))

    def count() -> int:
        return sum(1 for o in b.objects[num_shell:] if o.semantic)

    attempts = 0
    while count() < target and attempts < 60:
        _filler(b)
        attempts += 1
    # Enforce the cap by dropping the most recent objects (never the shell).
    while count() > config.max_objects:
        _drop_last_labelled(b, num_shell)
    if config.clutter:
        _clutter_on_surfaces(b)
    light = np.array([rng.uniform(0.3, 0.7) * size[0], rng.uniform(0.3, 0.7) * size[1], size[2] - 0.05])
    return _renumber(Layout(size, room_type, b.primitives, b.objects, light, float(rng.uniform(0.3, 0.45))))


def _drop_last_labelled(b: _Builder, num_shell: int) -> None:
    index = max(i for i, o in enumerate(b.objects) if i >= num_shell and o.semantic)
    keep_prims = [p for i, o in enumerate(b.objects) if i != index for p in o.primitives]
    remap_obj = {old: new for new, old in enumerate(i for i in range(len(b.objects)) if i != index)}
    primitives = []
    for p in sorted(keep_prims):
        prim = b.primitives[p]
        prim.object_index = remap_obj[prim.object_index]
        primitives.append(prim)
    objects = [o for i, o in enumerate(b.objects) if i != index]
    cursor = 0
    for o in objects:
        o.primitives = list(range(cursor, cursor + len(o.primitives)))
        cursor += len(o.primitives)
    b.primitives, b.objects = primitives, objects


def _renumber(layout: Layout) -> Layout:
    """Instance ids 1..N in object order (contiguous after any removal)."""
    next_id = 1
    for obj in layout.objects:
        if obj.semantic:
            obj.instance = next_id
            next_id += 1
        else:
            obj.instance = 0
    return layout

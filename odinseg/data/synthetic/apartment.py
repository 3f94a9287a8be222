"""The ``apartment`` scene family: multi-room apartments scanned at close range.

A single view cannot settle most objects here (docs/synthetic.md#scene-families):

- 2-4 rooms on a grid (2x1, 3x1 or 2x2), each furnished by the same room recipes as the
  default family (same classes, materials, touching sets, clutter), joined by doorways:
  the walls between rooms are ``interior`` wall objects (both faces in the target cloud)
  with an opening (two side pieces and a lintel);
- occluders inside the rooms: free-standing partitions (label ``wall``) and tall
  free-standing bookshelves / cabinets that stand between the camera and other objects;
- a sweep trajectory (:func:`sweep_trajectory`): an open path that walks the rooms in turn
  through the doorways, passing 0.3-0.8 m from each object's footprint (large objects get
  two viewpoints along their length), used with a narrow field of view (``SynthConfig.fov``,
  45 degrees by default for this family against ScanNet's 58).

World frame as in :mod:`layout`: z up, the apartment spans [0, Lx] x [0, Ly]; the outer
walls and the floor are the usual shell slabs, so the renderer and the cloud sampler treat
the apartment like one big room whose inner walls are ordinary primitives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from odinseg.data.synthetic.appearance import slot_material
from odinseg.data.synthetic.layout import (
    _RECIPES,
    CLASS_ID,
    ROOM_TYPES,
    Built,
    Layout,
    LayoutConfig,
    Primitive,
    SceneObject,
    _box,
    _Builder,
    _clutter_on_surfaces,
    _door,
    _drop_last_labelled,
    _filler,
    _free_standing,
    _pictures,
    _renumber,
    _room_shell,
    _window_with_curtains,
    build_bookshelf,
    build_cabinet,
)


@dataclass
class ApartmentConfig:
    """Apartment generation (metres). ``grids``: (columns, rows) choices with ``grid_p``."""

    grids: tuple[tuple[int, int], ...] = ((2, 1), (3, 1), (2, 2))
    grid_p: tuple[float, ...] = (0.5, 0.3, 0.2)
    room_size: tuple[float, float] = (3.2, 5.0)
    wall_thickness: float = 0.12
    door_width: tuple[float, float] = (0.85, 1.0)
    door_height: tuple[float, float] = (2.0, 2.15)
    objects_per_room: tuple[int, int] = (5, 10)
    partitions: tuple[int, int] = (0, 2)  # free-standing partitions per room (inclusive)
    tall_shelves: tuple[int, int] = (1, 2)  # free-standing tall bookshelves/cabinets per room
    # sweep trajectory
    clearance: tuple[float, float] = (0.4, 0.9)  # camera to the object's footprint
    height: tuple[float, float] = (1.0, 1.7)
    wall_margin: float = 0.3
    obstacle_margin: float = 0.3
    shake: float = 0.015
    roll_deg: float = 3.0
    pitch_deg: tuple[float, float] = (-75.0, 5.0)

    def validate(self) -> None:
        from odinseg.errors import InputError

        lo, hi = self.room_size
        if not 2.5 <= lo <= hi <= 12.0:
            raise InputError(f"apartment room size: expected 2.5 <= min <= max <= 12 m, got {lo}-{hi}")
        if len(self.grids) != len(self.grid_p) or not self.grids:
            raise InputError("apartment grids: expected one probability per (columns, rows) choice")


# ----------------------------------------------------------------------------- layout


def _room_types(rng: np.random.Generator, count: int, first: str | None) -> list[str]:
    """Room types of an apartment: ``first`` and the types after it in turn (balanced), or
    distinct random types."""
    if first is not None:
        start = ROOM_TYPES.index(first)
        return [ROOM_TYPES[(start + k) % len(ROOM_TYPES)] for k in range(count)]
    order = rng.permutation(len(ROOM_TYPES))
    return [ROOM_TYPES[int(i)] for i in order[:count]]


def _partition(rng: np.random.Generator, lz: float) -> Built:
    length, height = rng.uniform(1.0, 2.0), min(rng.uniform(1.6, 2.3), lz - 0.1)
    parts = []
    _box(parts, 0, 0, 0, length, 0.1, height)
    return Built(parts, length, 0.1, height)


def _occluders(b: _Builder, config: ApartmentConfig) -> None:
    """Partitions and tall free-standing shelves in the room's interior."""
    rng = b.rng
    lz = float(b.size[2])
    for _ in range(int(rng.integers(config.partitions[0], config.partitions[1] + 1))):
        index = _free_standing(b, _partition(rng, lz), "wall", margin=0.7)
        if index is not None:
            b.solid.append(b.objects[index].box)
            for p in b.objects[index].primitives:
                b.primitives[p].interior = True
    for _ in range(int(rng.integers(config.tall_shelves[0], config.tall_shelves[1] + 1))):
        if rng.random() < 0.6:
            _free_standing(b, build_bookshelf(rng, height=min(rng.uniform(1.7, 2.2), lz - 0.1)),
                           "bookshelf", margin=0.6)
        else:
            _free_standing(b, build_cabinet(rng, height=min(rng.uniform(1.6, 2.1), lz - 0.1)),
                           "cabinet", margin=0.6)


def _furnish(rng: np.random.Generator, layout_config: LayoutConfig, config: ApartmentConfig,
             room_type: str, size: np.ndarray, doors: list[tuple[int, float, float]],
             outer: tuple[int, ...]) -> _Builder:
    """One room in its own frame: ``doors`` (wall, position along it, width) keep their
    doorway free; windows only on the ``outer`` walls."""
    b = _Builder(rng, size, layout_config)
    b.outer_walls = outer
    _room_shell(b)
    num_shell = len(b.objects)
    for wall, s, width in doors:
        x, y, yaw = b.wall_pose(wall, s, 0.45)
        b.solid.append((x, y, width / 2 + 0.1, 0.45, yaw, 0.0, float(size[2])))
    area = float(size[0] * size[1])
    target = int(np.clip(round(area * layout_config.objects_per_m2), *config.objects_per_room))
    if rng.random() < 0.5:
        _door(b)
    if outer:
        for _ in range(int(rng.integers(0, 2)) + 1):
            _window_with_curtains(b, curtains=b.chance(0.6))
    _RECIPES[room_type](b)
    _occluders(b, config)
    _pictures(b, b.at_least_one(int(rng.integers(0, 3))))

    def count() -> int:
        return sum(1 for o in b.objects[num_shell:] if o.semantic)

    attempts = 0
    while count() < target and attempts < 40:
        _filler(b)
        attempts += 1
    while count() > config.objects_per_room[1]:
        _drop_last_labelled(b, num_shell)
    if layout_config.clutter:
        _clutter_on_surfaces(b)
    b.num_shell = num_shell
    return b


def _wall_with_opening(axis: int, fixed: tuple[float, float], span: tuple[float, float],
                       opening: tuple[float, float] | None, height: float, lz: float
                       ) -> list[tuple[np.ndarray, np.ndarray, tuple[bool, ...]]]:
    """Boxes (centre, half, faces) of a wall whose thickness runs along ``axis`` over
    ``fixed`` and whose length runs along the other axis over ``span``, with a doorway
    ``opening`` (along-wall interval) up to ``height``."""
    pieces = []
    a0, a1 = span
    intervals = [(a0, a1, 0.0, lz)] if opening is None else [
        (a0, opening[0], 0.0, lz), (opening[1], a1, 0.0, lz), (opening[0], opening[1], height, lz)]
    for s0, s1, z0, z1 in intervals:
        if s1 - s0 < 1e-3 or z1 - z0 < 1e-3:
            continue
        center_t, half_t = 0.5 * (fixed[0] + fixed[1]), 0.5 * (fixed[1] - fixed[0])
        center_s, half_s = 0.5 * (s0 + s1), 0.5 * (s1 - s0)
        if axis == 0:
            center, half = [center_t, center_s, 0.5 * (z0 + z1)], [half_t, half_s, 0.5 * (z1 - z0)]
            faces = (True, True, True, True, z0 > 0, False)
        else:
            center, half = [center_s, center_t, 0.5 * (z0 + z1)], [half_s, half_t, 0.5 * (z1 - z0)]
            faces = (True, True, True, True, z0 > 0, False)
        pieces.append((np.array(center), np.array(half), faces))
    return pieces


def generate_apartment(rng: np.random.Generator, layout_config: LayoutConfig | None = None,
                       config: ApartmentConfig | None = None, first_room: str | None = None) -> Layout:
    """A random apartment (see the module docstring); ``first_room`` fixes the first room's
    type and the others follow in ``ROOM_TYPES`` order (balanced datasets)."""
    layout_config = layout_config or LayoutConfig()
    config = config or ApartmentConfig()
    cols, rows = config.grids[int(rng.choice(len(config.grids), p=np.asarray(config.grid_p) / sum(config.grid_p)))]
    t = float(config.wall_thickness)
    widths = rng.uniform(*config.room_size, size=cols)
    depths = rng.uniform(*config.room_size, size=rows)
    lz = float(rng.uniform(*layout_config.room_height))
    x0 = np.concatenate([[0.0], np.cumsum(widths + t)[:-1]])
    y0 = np.concatenate([[0.0], np.cumsum(depths + t)[:-1]])
    size = np.array([x0[-1] + widths[-1], y0[-1] + depths[-1], lz])
    # rooms in snake order (the path walks them in this order)
    cells = [(c if r % 2 == 0 else cols - 1 - c, r) for r in range(rows) for c in range(cols)]
    types = _room_types(rng, len(cells), first_room)
    # doorways between every pair of neighbouring rooms
    doorways, room_doors = [], {cell: [] for cell in cells}
    for c in range(cols):
        for r in range(rows):
            for dc, dr in ((1, 0), (0, 1)):
                if c + dc >= cols or r + dr >= rows:
                    continue
                width = float(rng.uniform(*config.door_width))
                height = float(min(rng.uniform(*config.door_height), lz - 0.2))
                if dc:  # wall x in [x0[c] + widths[c], x0[c + 1]], opening along y
                    lo, hi = y0[r] + 0.3 + width / 2, y0[r] + depths[r] - 0.3 - width / 2
                    along = float(rng.uniform(lo, hi))
                    center = (float(x0[c] + widths[c] + t / 2), along)
                    room_doors[(c, r)].append((1, along - y0[r], width))
                    room_doors[(c + 1, r)].append((3, depths[r] - (along - y0[r]), width))
                    normal = 0
                else:  # wall y in [y0[r] + depths[r], y0[r + 1]], opening along x
                    lo, hi = x0[c] + 0.3 + width / 2, x0[c] + widths[c] - 0.3 - width / 2
                    along = float(rng.uniform(lo, hi))
                    center = (along, float(y0[r] + depths[r] + t / 2))
                    room_doors[(c, r)].append((2, widths[c] - (along - x0[c]), width))
                    room_doors[(c, r + 1)].append((0, along - x0[c], width))
                    normal = 1
                doorways.append({"center": center, "normal": normal, "width": width, "height": height,
                                 "rooms": (cells.index((c, r)), cells.index((c + dc, r + dr)))})
    shell = _Builder(rng, size, layout_config)
    _room_shell(shell)
    primitives, objects = list(shell.primitives), list(shell.objects)
    wall_material = slot_material(rng, "wall")

    def add_wall(pieces) -> None:
        index = len(objects)
        obj = SceneObject("wall", CLASS_ID["wall"], 1, -1, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, lz))
        corners = []
        for center, half, faces in pieces:
            obj.primitives.append(len(primitives))
            primitives.append(Primitive("box", center, half, 0.0, index, wall_material.jittered(rng, 0.03),
                                        rng.uniform(-5, 5, 3), faces, interior=True))
            corners += [center[:2] - half[:2], center[:2] + half[:2]]
        lo, hi = np.min(corners, axis=0), np.max(corners, axis=0)
        obj.box = (float(lo[0] + hi[0]) / 2, float(lo[1] + hi[1]) / 2, float(hi[0] - lo[0]) / 2,
                   float(hi[1] - lo[1]) / 2, 0.0, 0.0, lz)
        objects.append(obj)

    for c in range(cols - 1):  # walls between columns, one piece per row
        xa = float(x0[c] + widths[c])
        for r in range(rows):
            span = (float(y0[r]), float(y0[r] + depths[r] + (t if r < rows - 1 else 0.0)))
            door = next((d for d in doorways if d["normal"] == 0 and abs(d["center"][0] - xa - t / 2) < 1e-9
                         and span[0] <= d["center"][1] <= span[1]), None)
            opening = None if door is None else (door["center"][1] - door["width"] / 2,
                                                 door["center"][1] + door["width"] / 2)
            add_wall(_wall_with_opening(0, (xa, xa + t), span, opening,
                                        door["height"] if door else lz, lz))
    for r in range(rows - 1):  # walls between rows, one piece per column
        ya = float(y0[r] + depths[r])
        for c in range(cols):
            span = (float(x0[c]), float(x0[c] + widths[c]))
            door = next((d for d in doorways if d["normal"] == 1 and abs(d["center"][1] - ya - t / 2) < 1e-9
                         and span[0] <= d["center"][0] <= span[1]), None)
            opening = None if door is None else (door["center"][0] - door["width"] / 2,
                                                 door["center"][0] + door["width"] / 2)
            add_wall(_wall_with_opening(1, (ya, ya + t), span, opening,
                                        door["height"] if door else lz, lz))
    rooms, group_offset = [], 0
    for (c, r), room_type in zip(cells, types):
        outer = tuple(w for w, edge in ((0, r == 0), (1, c == cols - 1), (2, r == rows - 1), (3, c == 0)) if edge)
        b = _furnish(rng, layout_config, config, room_type, np.array([widths[c], depths[r], lz]),
                     room_doors[(c, r)], outer)
        ox, oy = float(x0[c]), float(y0[r])
        skip = set(range(b.num_shell))
        for o_index, obj in enumerate(b.objects):
            if o_index in skip:
                continue
            new_index = len(objects)
            cx, cy, hx, hy, yaw, z0, z1 = obj.box
            moved = SceneObject(obj.label, obj.semantic, 1 if obj.semantic else 0,
                                obj.group + group_offset if obj.group >= 0 else -1,
                                (cx + ox, cy + oy, hx, hy, yaw, z0, z1))
            for p in obj.primitives:
                prim = b.primitives[p]
                prim.center = prim.center + np.array([ox, oy, 0.0])
                prim.object_index = new_index
                moved.primitives.append(len(primitives))
                primitives.append(prim)
            objects.append(moved)
        group_offset += b.next_group
        rooms.append({"box": (ox, oy, ox + float(widths[c]), oy + float(depths[r])), "type": room_type})
    light = np.array([rng.uniform(0.4, 0.6) * size[0], rng.uniform(0.4, 0.6) * size[1], lz - 0.05])
    layout = Layout(size, "apartment", primitives, objects, light, float(rng.uniform(0.38, 0.48)),
                    rooms=rooms, doorways=doorways)
    return _renumber(layout)


# ----------------------------------------------------------------------------- trajectory


def _catmull_rom_open(points: np.ndarray, samples_per_segment: int) -> np.ndarray:
    """Open uniform Catmull-Rom curve through points [K,D] (ends repeated) -> [(K-1)*S+1,D]."""
    if points.shape[0] == 1:
        return points.copy()
    padded = np.concatenate([points[:1], points, points[-1:]])
    t = (np.arange(samples_per_segment) / samples_per_segment)[:, None]
    out = []
    for i in range(1, padded.shape[0] - 2):
        p0, p1, p2, p3 = padded[i - 1], padded[i], padded[i + 1], padded[i + 2]
        out.append(0.5 * (2 * p1 + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2
                          + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3))
    out.append(points[-1:])
    return np.concatenate(out)


def _room_of(box: tuple, rooms: list[dict]) -> int:
    for k, room in enumerate(rooms):
        x0, y0, x1, y1 = room["box"]
        if x0 <= box[0] <= x1 and y0 <= box[1] <= y1:
            return k
    return -1


def sweep_trajectory(layout: Layout, num_poses: int, rng: np.random.Generator,
                     config: ApartmentConfig | None = None) -> np.ndarray:
    """``num_poses`` camera-to-world poses [N,4,4] walking the rooms in order through the
    doorways, close to every labelled object (see the module docstring)."""
    from odinseg.data.synthetic.trajectory import _smooth_wave, look_at, push_out_of_boxes

    config = config or ApartmentConfig()
    rooms = layout.rooms or [{"box": (0.0, 0.0, float(layout.size[0]), float(layout.size[1]))}]
    per_room: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in rooms]
    obstacles: list[list[tuple]] = [[] for _ in rooms]
    for obj in layout.objects:
        if obj.label in ("floor", "ceiling"):
            continue
        k = _room_of(obj.box, rooms)
        if k < 0:
            continue
        interior_wall = obj.label == "wall" and all(layout.primitives[p].interior for p in obj.primitives)
        if obj.box[6] > 0.95 and (obj.label != "wall" or interior_wall):
            obstacles[k].append(obj.box)
        if not obj.semantic or obj.label in ("wall", "floor"):
            continue
        x0, y0, x1, y1 = rooms[k]["box"]
        centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        cx, cy, hx, hy, yaw, z0, z1 = obj.box
        inward = centre - [cx, cy]
        norm = np.linalg.norm(inward)
        inward = inward / norm if norm > 0.2 else np.array([math.cos(yaw + math.pi / 2), math.sin(yaw + math.pi / 2)])
        ex, ey = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
        reach = abs(inward @ ex) * hx + abs(inward @ ey) * hy
        lateral = np.array([-inward[1], inward[0]])
        extent = abs(lateral @ ex) * hx + abs(lateral @ ey) * hy
        offsets = [0.0] if extent < 0.6 else [-0.6 * extent, 0.6 * extent]
        aim_z = float(np.clip(0.5 * (z0 + z1), 0.2, 1.5))
        for off in offsets:
            base = np.array([cx, cy]) + lateral * off
            view = base + inward * (reach + rng.uniform(*config.clearance)) + lateral * rng.uniform(-0.2, 0.2)
            per_room[k].append((np.array([view[0], view[1], rng.uniform(*config.height)]),
                                np.array([base[0], base[1], aim_z])))
    # the doorway joining consecutive rooms (rooms are listed in walking order)
    doors = {}
    for d in layout.doorways:
        doors[tuple(sorted(d["rooms"]))] = d

    def door_points(d: dict, room: int) -> tuple[np.ndarray, np.ndarray]:
        """The point 0.6 m inside ``room`` in front of doorway ``d`` and the unit normal into it."""
        axis = d["normal"]
        x0, y0, x1, y1 = rooms[room]["box"]
        centre = np.array(d["center"], float)
        sign = 1.0 if (x0 + x1) / 2 > centre[0] and axis == 0 or (y0 + y1) / 2 > centre[1] and axis == 1 else -1.0
        normal = np.zeros(2)
        normal[axis] = sign
        return centre + normal * (config.wall_margin + 0.35 + config.wall_thickness / 2), normal

    positions, aims = [], []
    for k in range(len(rooms)):
        way, look = [], []
        entry = exit_ = None
        if k > 0 and (min(k - 1, k), max(k - 1, k)) in doors:
            entry = doors[(k - 1, k)]
            point, normal = door_points(entry, k)
            way.append(np.array([*point, rng.uniform(*config.height)]))
            look.append(np.array([*(point + 2.0 * normal), 1.1]))
        stops = per_room[k]
        if not stops:  # an empty room: look at its centre
            x0, y0, x1, y1 = rooms[k]["box"]
            stops = [(np.array([x0 + 0.5, y0 + 0.5, 1.4]), np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.8]))]
        current = way[-1][:2] if way else stops[int(rng.integers(len(stops)))][0][:2]
        left = list(range(len(stops)))
        while left:  # greedy nearest-neighbour tour of the viewpoints
            nearest = min(left, key=lambda i: float(np.linalg.norm(stops[i][0][:2] - current)))
            left.remove(nearest)
            way.append(stops[nearest][0])
            look.append(stops[nearest][1])
            current = stops[nearest][0][:2]
        if k + 1 < len(rooms) and (k, k + 1) in doors:
            exit_ = doors[(k, k + 1)]
            point, normal = door_points(exit_, k)
            way.append(np.array([*point, rng.uniform(*config.height)]))
            look.append(np.array([*(point - 2.5 * normal), 1.1]))
        x0, y0, x1, y1 = rooms[k]["box"]
        path = _catmull_rom_open(np.array(way), 24)
        aim = _catmull_rom_open(np.array(look), 24)
        path[:, :2] = push_out_of_boxes(path[:, :2], obstacles[k], np.array([x0, y0]), np.array([x1, y1]),
                                     config.obstacle_margin, config.wall_margin)
        positions.append(path)
        aims.append(aim)
    path, aim = np.concatenate(positions), np.concatenate(aims)
    step = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(step)])
    s = (np.arange(num_poses) + 0.5) / num_poses
    dense = np.arange(path.shape[0])
    index = np.interp(s * arc[-1], arc, dense)
    where = np.stack([np.interp(index, dense, path[:, d]) for d in range(3)], axis=1)
    looks = np.stack([np.interp(index, dense, aim[:, d]) for d in range(3)], axis=1)
    where += config.shake * _smooth_wave(rng, s, 3, (8.0, 25.0))
    looks += 0.08 * _smooth_wave(rng, s, 3, (3.0, 10.0))
    margin = 0.05
    where[:, 0] = np.clip(where[:, 0], margin, layout.size[0] - margin)
    where[:, 1] = np.clip(where[:, 1], margin, layout.size[1] - margin)
    where[:, 2] = np.clip(where[:, 2], config.height[0] - 0.05, config.height[1] + 0.05)
    roll = math.radians(config.roll_deg) * _smooth_wave(rng, s, 1, (2.0, 6.0))[:, 0]
    limits = (math.radians(config.pitch_deg[0]), math.radians(config.pitch_deg[1]))
    return np.stack([look_at(p, q, r, limits) for p, q, r in zip(where, looks, roll)])

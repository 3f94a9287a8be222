"""Surface detail over the material bank (``SynthConfig.surface_detail``, off by default).

Real rooms are busier than single-material primitives: floors are laid in tiles or planks,
carpets are speckled, shelves hold books, desks and counters carry papers, walls meet the
floor at a skirting board, and indirect light makes whole walls brighter or darker. Each is a
procedural albedo layer in the primitive's own frame (so every view and the target cloud see
the same surface) plus one smooth illumination field in world coordinates. Colour only: no
geometry, depth or label changes.

The detail of every primitive is drawn from the scene's own stream (``add_surface_detail``);
per-cell randomness (each tile's tone, each book's colour and height) comes from an integer
hash of the cell index and the primitive's seed, so a surface looks the same from every view.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

KINDS = ("tiles", "planks", "speckle", "books", "papers", "baseboard")
# labels whose largest top face gets papers, books and magazines lying on it
_TOPS = ("desk", "table", "counter", "otherfurniture", "cabinet")
_MASK64 = (1 << 64) - 1


@dataclass
class SurfaceDetail:
    """One procedural layer over a primitive's material.

    ``kind`` (:data:`KINDS`); ``seed``: the hash key of its cells; ``axes``: the primitive-local
    axes (across, along) of the face the layout runs on (tiles, planks); ``cell``: cell size
    (m) along them (tile sides; plank width and length; speckle cell; book width);
    ``line``: grout / seam / gap width (m); ``line_color`` [3]; ``variation``: the spread of
    each cell's brightness (1 +- variation); ``half`` [3]: the primitive's half extents;
    ``rects`` [K,4] (centre u, v, half u, v) and ``colors`` [K,3]: papers on the top face;
    ``shelf_z`` [S]: the tops of the boards books stand on (local z, ascending);
    ``height``: skirting board height (m); ``offset`` [3]: added to the local point for tiles
    (a checker material's texture offset, so that the grout runs along its cells)."""

    kind: str
    seed: int
    axes: tuple[int, int] = (0, 1)
    cell: tuple[float, float] = (0.3, 0.3)
    line: float = 0.005
    line_color: np.ndarray = field(default_factory=lambda: np.zeros(3))
    variation: float = 0.1
    half: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rects: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    shelf_z: np.ndarray = field(default_factory=lambda: np.zeros(0))
    height: float = 0.08
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class IlluminationField:
    """Smooth multiplicative light variation over the room (indirect light, lamp falloff):
    factor(p) = exp(amplitude * mean_k sin(waves_k . p + phases_k)); ``waves`` [K,3] (rad/m)."""

    waves: np.ndarray
    phases: np.ndarray
    amplitude: float

    def factor(self, points: np.ndarray) -> np.ndarray:
        """points: world [N,3] -> factor [N] (elementwise: no BLAS rounding differences)."""
        phase = (points[:, 0:1] * self.waves[:, 0] + points[:, 1:2] * self.waves[:, 1]
                 + points[:, 2:3] * self.waves[:, 2])
        return np.exp(self.amplitude * np.sin(phase + self.phases).mean(axis=1))


def cell_random(seed: int, *indices: np.ndarray) -> np.ndarray:
    """Uniform [0, 1) per integer cell: a splitmix64 hash of ``seed`` and the cell's integer
    indices (arrays of one shape); the same cell always gets the same number."""
    h = np.full(np.shape(indices[0]), np.uint64(seed & _MASK64), dtype=np.uint64)
    for index in indices:
        h = _mix(h ^ (np.asarray(index).astype(np.int64).astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)))
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def _hsv(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectorised HSV [N] each -> linear RGB [N,3]."""
    i = np.floor(h * 6.0).astype(np.int64) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = np.stack([np.stack(c, axis=1) for c in
                      ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))])
    return table[i, np.arange(h.shape[0])]


def _edge_distance(coordinate: np.ndarray, size: float) -> np.ndarray:
    """Distance (m) from each coordinate to the nearest multiple of ``size``."""
    frac = coordinate / size - np.floor(coordinate / size)
    return np.minimum(frac, 1.0 - frac) * size


def detail_albedo(detail: SurfaceDetail, base: np.ndarray, local: np.ndarray) -> np.ndarray:
    """The albedo [N,3] of ``base`` [N,3] with ``detail`` applied at primitive-local points [N,3]
    (the primitive's own frame, before its texture offset)."""
    if local.shape[0] == 0:
        return base
    a, b = detail.axes
    u, v = local[:, a], local[:, b]
    if detail.kind == "tiles":
        su, sv = detail.cell
        u, v = u + detail.offset[a], v + detail.offset[b]
        tone = 1.0 + detail.variation * (2 * cell_random(detail.seed, np.floor(u / su), np.floor(v / sv)) - 1)
        grout = (_edge_distance(u, su) < detail.line / 2) | (_edge_distance(v, sv) < detail.line / 2)
        return np.where(grout[:, None], detail.line_color[None], np.clip(base * tone[:, None], 0, 1))
    if detail.kind == "planks":
        width, length = detail.cell
        row = np.floor(v / width)
        shifted = u + length * cell_random(detail.seed, row)  # staggered plank ends
        plank = np.floor(shifted / length)
        tone = 1.0 + detail.variation * (2 * cell_random(detail.seed + 1, row, plank) - 1)
        seam = (_edge_distance(v, width) < detail.line / 2) | (_edge_distance(shifted, length) < detail.line / 2)
        return np.where(seam[:, None], detail.line_color[None], np.clip(base * tone[:, None], 0, 1))
    if detail.kind == "speckle":
        # two octaves of cell noise in 3D cells: a woven or tufted surface seen at arm's length
        size = detail.cell[0]
        coarse = cell_random(detail.seed, *np.floor(local / size).T)
        fine = cell_random(detail.seed + 1, *np.floor(local / (0.43 * size)).T)
        tone = 1.0 + detail.variation * (coarse + fine - 1.0)
        return np.clip(base * tone[:, None], 0, 1)
    if detail.kind == "books":
        return _books(detail, base, local)
    if detail.kind == "papers":
        out = base.copy()
        on_top = local[:, 2] >= detail.half[2] - 1e-6
        for (cu, cv, hu, hv), color in zip(detail.rects, detail.colors):
            inside = on_top & (np.abs(local[:, 0] - cu) <= hu) & (np.abs(local[:, 1] - cv) <= hv)
            out[inside] = color
        return out
    if detail.kind == "baseboard":
        low = local[:, 2] < -detail.half[2] + detail.height
        return np.where(low[:, None], detail.line_color[None], base)
    raise ValueError(f"unknown surface detail {detail.kind!r}")


def _books(detail: SurfaceDetail, base: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Book spines standing on each shelf board, seen on the front (+y) face of the shelf's back
    panel: one book per ``cell[0]``-wide column of a bay, its colour, height (55-95% of the bay)
    and presence (80%) hashed from (bay, column); gaps of ``line`` between spines."""
    x, z = local[:, 0], local[:, 2]
    front = local[:, 1] >= detail.half[1] - 1e-6
    tops = detail.shelf_z
    bay = np.searchsorted(tops, z, side="right") - 1
    usable = (bay >= 0) & (bay < tops.shape[0] - 1)
    bay_c = np.clip(bay, 0, max(tops.shape[0] - 2, 0))
    floor_z = tops[bay_c]
    gap = tops[np.minimum(bay_c + 1, tops.shape[0] - 1)] - floor_z
    width = detail.cell[0]
    column = np.floor(x / width)
    key = bay_c * 100003 + column
    height = (0.55 + 0.4 * cell_random(detail.seed, key)) * gap
    present = cell_random(detail.seed + 1, key) < 0.8
    spine = front & usable & present & (z - floor_z < height) & (_edge_distance(x, width) >= detail.line / 2)
    hue = cell_random(detail.seed + 2, key)
    sat = 0.25 + 0.6 * cell_random(detail.seed + 3, key)
    val = 0.15 + 0.75 * cell_random(detail.seed + 4, key)
    colors = _hsv(hue, sat, val) ** 2.2  # display colours -> linear albedo
    return np.where(spine[:, None], colors, base)


def _face_axes(half: np.ndarray) -> tuple[int, int]:
    """The two local axes of a slab's large faces (the thin axis is its normal), ascending."""
    thin = int(np.argmin(half))
    a, b = (i for i in range(3) if i != thin)
    return a, b


def _display(h: float, s: float, v: float) -> np.ndarray:
    """An HSV display colour as linear albedo [3]."""
    return _hsv(np.array([h % 1.0]), np.array([float(s)]), np.array([float(v)]))[0] ** 2.2


def add_surface_detail(layout, rng: np.random.Generator) -> None:
    """Give every primitive of ``layout`` (odinseg.data.synthetic.layout.Layout) its detail
    (``Primitive.detail``) and the room its illumination field (``Layout.illumination``),
    drawn from ``rng`` in primitive order: the same scene stream gives the same surfaces."""
    for p, prim in enumerate(layout.primitives):
        obj = layout.objects[prim.object_index]
        seed = int(rng.integers(0, 2**62))
        prim.detail = _choose_detail(layout, p, obj, prim, seed, rng)
    directions = rng.normal(size=(4, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    waves = directions * rng.uniform(0.6, 2.5, size=(4, 1))  # wavelengths of 2.5-10 m
    layout.illumination = IlluminationField(waves, rng.uniform(0, 2 * np.pi, 4), float(rng.uniform(0.35, 0.6)))


def _choose_detail(layout, p: int, obj, prim, seed: int, rng: np.random.Generator) -> SurfaceDetail | None:
    label, half, pattern = obj.label, prim.half, prim.material.pattern
    if prim.kind != "box":
        if pattern != "noise":
            return None
        return SurfaceDetail("speckle", seed, cell=(0.02, 0.02), variation=float(rng.uniform(0.15, 0.3)))
    if label == "floor":
        if pattern == "wood" or (pattern == "plain" and rng.random() < 0.5):
            return SurfaceDetail("planks", seed, axes=(0, 1) if rng.random() < 0.5 else (1, 0),
                                 cell=(float(rng.uniform(0.09, 0.2)), float(rng.uniform(0.6, 1.5))),
                                 line=float(rng.uniform(0.003, 0.006)), line_color=0.3 * prim.material.color2,
                                 variation=float(rng.uniform(0.1, 0.25)), half=half)
        if pattern in ("noise", "stripes"):  # carpets
            return SurfaceDetail("speckle", seed, cell=(float(rng.uniform(0.015, 0.03)),) * 2,
                                 variation=float(rng.uniform(0.3, 0.5)), half=half)
        # tiles; a checker floor is laid in tiles of its cells
        checker = pattern == "checker"
        side = prim.material.scale if checker else float(rng.uniform(0.25, 0.6))
        return SurfaceDetail("tiles", seed, cell=(side, side), line=float(rng.uniform(0.004, 0.01)),
                             line_color=_display(0.08, 0.1, float(rng.uniform(0.25, 0.8))),
                             variation=float(rng.uniform(0.03, 0.1)), half=half,
                             offset=prim.texture_offset if checker else np.zeros(3))
    if label == "wall":
        if prim.center[2] - half[2] > 1e-6:  # a lintel: not on the floor
            return None
        if layout.room_type in ("bathroom", "kitchen") and rng.random() < 0.5:
            side = float(rng.uniform(0.1, 0.3))
            return SurfaceDetail("tiles", seed, axes=_face_axes(half), cell=(side, side),
                                 line=float(rng.uniform(0.003, 0.006)),
                                 line_color=_display(0.1, 0.05, float(rng.uniform(0.5, 0.9))),
                                 variation=0.04, half=half)
        dark = rng.random() < 0.4
        return SurfaceDetail("baseboard", seed, half=half, height=float(rng.uniform(0.06, 0.12)),
                             line_color=_display(0.07, 0.5, 0.25) if dark else _display(0.1, 0.03, 0.92))
    if label == "bookshelf" and half[1] < 0.01 and half[2] > 0.2:  # the back panel
        boards = [layout.primitives[q] for q in obj.primitives if layout.primitives[q].half[2] < 0.02]
        tops = np.sort([q.center[2] + q.half[2] - prim.center[2] for q in boards])
        return SurfaceDetail("books", seed, cell=(float(rng.uniform(0.02, 0.045)),) * 2, line=0.003,
                             shelf_z=np.asarray(tops, dtype=np.float64), half=half)
    if label in _TOPS and half[0] > 0.15 and half[1] > 0.15 and prim is _top_primitive(layout, obj):
        count = int(rng.integers(2, 9))
        size = rng.uniform([0.04, 0.05], [0.15, 0.15], size=(count, 2))  # half sizes: notes to open books
        centre = rng.uniform(-1, 1, size=(count, 2)) * np.maximum(half[:2] - size, 0.0)
        white = rng.random(count) < 0.5
        colors = np.array([_display(0.12, 0.03, 0.95) if w else
                           _display(rng.uniform(), rng.uniform(0.3, 0.9), rng.uniform(0.2, 0.9)) for w in white])
        return SurfaceDetail("papers", seed, rects=np.concatenate([centre, size], axis=1), colors=colors, half=half)
    if pattern == "noise" and prim.material.amplitude >= 0.06:  # fabric
        return SurfaceDetail("speckle", seed, cell=(0.02, 0.02), variation=float(rng.uniform(0.15, 0.3)), half=half)
    return None


def _top_primitive(layout, obj):
    """The primitive of ``obj`` whose top face is highest (its work surface)."""
    return max((layout.primitives[q] for q in obj.primitives), key=lambda q: q.center[2] + q.half[2])

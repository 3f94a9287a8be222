"""Exact vectorised ray caster for layouts of boxes and vertical cylinders (numpy).

Each pixel (u, v) casts the ray through its centre, ``d = R @ K^-1 [u, v, 1]`` from the camera
centre, so the ray parameter of a hit is the pixel's z-depth. Hits are analytic (slab test for
boxes, quadratic + caps for cylinders); the nearest hit wins, ties go to the primitive listed
first. Pixels whose ray leaves the room (no ceiling) have no hit.

``cast_rays_reference`` tests every ray against every primitive. ``cast_view`` (the fast path)
tests each primitive only against the pixels inside the image rectangle that bounds the
projection of its corners; a convex solid in front of the camera projects inside that
rectangle, so the result is identical (tested).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from odinseg.data.synthetic.appearance import albedo, shade
from odinseg.data.synthetic.detail import detail_albedo
from odinseg.data.synthetic.layout import Layout

_EPS = 1e-9


def pixel_rays(intrinsics: np.ndarray, cam_to_world: np.ndarray, height: int, width: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """Ray origin [3] and directions [H*W,3] (world; camera-frame z component 1), row-major."""
    fx, skew, cx = (float(x) for x in intrinsics[0])
    fy, cy = float(intrinsics[1, 1]), float(intrinsics[1, 2])
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64),
                       indexing="ij")
    y = ((v - cy) / fy).ravel()
    x = ((u.ravel() - cx) - skew * y) / fx
    rotation = np.asarray(cam_to_world[:3, :3], dtype=np.float64)
    dirs = x[:, None] * rotation[:, 0] + y[:, None] * rotation[:, 1] + rotation[:, 2]
    return np.asarray(cam_to_world[:3, 3], dtype=np.float64), dirs


def _slab(o: np.ndarray | float, d: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit parameters of rays o + t d with the slab |x| <= h. A ray parallel to the
    slab has (-inf, inf) inside it and an empty interval outside."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1, t2 = (-h - o) * inv, (h - o) * inv
    low, high = np.minimum(t1, t2), np.maximum(t1, t2)
    if np.ndim(o) or abs(o) == h:  # per-ray origins, or an origin on a slab plane: 0 * inf
        parallel = d == 0
        if parallel.any():
            inside = np.broadcast_to(np.abs(o) < h, d.shape)
            low = np.where(parallel, np.where(inside, -np.inf, np.inf), low)
            high = np.where(parallel, np.where(inside, np.inf, -np.inf), high)
    return low, high


def ray_box(origin: np.ndarray, dirs: np.ndarray, center: np.ndarray, half: np.ndarray, yaw: float,
            normals: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Entry hits of rays (origin [3] or [N,3], dirs [N,3]) with a yawed box.

    Returns t [N] (inf = miss, or the origin is inside) and, with ``normals``, the outward
    world normal of the entry face [N,3].
    """
    c, s = math.cos(yaw), math.sin(yaw)
    o = np.asarray(origin, dtype=np.float64) - center
    ox, oy, oz = (o[0], o[1], o[2]) if o.ndim == 1 else (o[:, 0], o[:, 1], o[:, 2])
    dx = c * dirs[:, 0] + s * dirs[:, 1]
    dy = c * dirs[:, 1] - s * dirs[:, 0]
    dz = dirs[:, 2]
    lx, hx = _slab(c * ox + s * oy, dx, float(half[0]))
    ly, hy = _slab(c * oy - s * ox, dy, float(half[1]))
    lz, hz = _slab(oz, dz, float(half[2]))
    t_near = np.maximum(np.maximum(lx, ly), lz)
    t_far = np.minimum(np.minimum(hx, hy), hz)
    t = np.where((t_near <= t_far) & (t_near > _EPS), t_near, np.inf)
    if not normals:
        return t, None
    on_x = lx >= np.maximum(ly, lz)  # the entry face is the slab entered last
    on_y = ~on_x & (ly >= lz)
    nx = np.where(on_x, -np.sign(dx), 0.0)
    ny = np.where(on_y, -np.sign(dy), 0.0)
    nz = np.where(~on_x & ~on_y, -np.sign(dz), 0.0)
    return t, np.stack([c * nx - s * ny, s * nx + c * ny, nz], axis=1)


def ray_cylinder(origin: np.ndarray, dirs: np.ndarray, center: np.ndarray, radius: float,
                 half_height: float, normals: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Entry hits of rays with a vertical (z-axis) capped cylinder: t [N] (and normals [N,3])."""
    o = np.asarray(origin, dtype=np.float64) - center
    ox, oy, oz = (o[0], o[1], o[2]) if o.ndim == 1 else (o[:, 0], o[:, 1], o[:, 2])
    dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy  # half of the usual b
    cc = ox * ox + oy * oy - radius * radius
    disc = b * b - a * cc
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        t_cap = (-np.sign(dz) * half_height - oz) / dz
    z_side = oz + t_side * dz
    side_ok = (disc >= 0) & (a > 0) & (t_side > _EPS) & (np.abs(z_side) <= half_height) & (cc > 0)
    px, py = ox + t_cap * dx, oy + t_cap * dy
    cap_ok = (dz != 0) & (t_cap > _EPS) & (px * px + py * py <= radius * radius) \
        & (np.abs(oz) >= half_height)
    t_side = np.where(side_ok, t_side, np.inf)
    t_cap = np.where(cap_ok, t_cap, np.inf)
    t = np.minimum(t_side, t_cap)
    if not normals:
        return t, None
    use_side = t_side <= t_cap
    hx, hy = ox + t_side * dx, oy + t_side * dy
    with np.errstate(invalid="ignore"):
        normal = np.where(use_side[:, None],
                          np.stack([hx / radius, hy / radius, np.zeros_like(hx)], axis=1),
                          np.stack([np.zeros_like(dz), np.zeros_like(dz), -np.sign(dz)], axis=1))
    return t, np.where(np.isfinite(t)[:, None], normal, 0.0)


def _intersect(primitive, origin: np.ndarray, dirs: np.ndarray, normals: bool = False
               ) -> tuple[np.ndarray, np.ndarray | None]:
    if primitive.kind == "box":
        return ray_box(origin, dirs, primitive.center, primitive.half, primitive.yaw, normals)
    return ray_cylinder(origin, dirs, primitive.center, float(primitive.half[0]),
                        float(primitive.half[2]), normals)


@dataclass
class Hits:
    """Per ray: ``t [N]`` (inf = no hit; the z-depth for pixel rays), ``primitive [N]`` (-1 = none),
    ``normal [N,3]`` (world, outward; 0 where no hit)."""

    t: np.ndarray
    primitive: np.ndarray
    normal: np.ndarray


def _keep_nearer(t_best: np.ndarray, p_best: np.ndarray, index: np.ndarray | None, t: np.ndarray,
                 p: int) -> None:
    """Keep the nearer hit; equal depths go to the lower primitive index."""
    current_t = t_best if index is None else t_best[index]
    current_p = p_best if index is None else p_best[index]
    better = (t < current_t) | ((t == current_t) & np.isfinite(t) & (p < current_p))
    chosen = np.flatnonzero(better) if index is None else index[better]
    t_best[chosen] = t[better]
    p_best[chosen] = p


def _with_normals(layout: Layout, origin: np.ndarray, dirs: np.ndarray, t: np.ndarray,
                  primitive: np.ndarray) -> Hits:
    """Normals of the winning hits, by intersecting each ray once more with its primitive."""
    normal = np.zeros_like(dirs)
    for p, chunk in _chunks(primitive):
        o = origin if origin.ndim == 1 else origin[chunk]
        _, normal[chunk] = _intersect(layout.primitives[p], o, dirs[chunk], True)
    return Hits(np.where(primitive >= 0, t, np.inf), primitive, normal)


def cast_rays_reference(layout: Layout, origin: np.ndarray, dirs: np.ndarray) -> Hits:
    """Every ray against every primitive, in index order (the reference)."""
    t_best = np.full(dirs.shape[0], np.inf)
    p_best = np.full(dirs.shape[0], -1, dtype=np.int64)
    for p, primitive in enumerate(layout.primitives):
        t, _ = _intersect(primitive, origin, dirs)
        _keep_nearer(t_best, p_best, None, t, p)
    return _with_normals(layout, origin, dirs, t_best, p_best)


def shell_primitives(layout: Layout) -> dict[int, int]:
    """Which primitive is each face of the room box: face (0..5 = -x,+x,-y,+y,-z,+z) ->
    primitive index (the wall/floor/ceiling slab whose inner face it is)."""
    faces = {}
    for p, prim in enumerate(layout.primitives):
        if layout.objects[prim.object_index].label in ("wall", "floor", "ceiling") and not prim.interior:
            inner = prim.faces.index(True)
            faces[inner ^ 1] = p  # the slab's inner face is the room's opposite face
    return faces


def _room_exit(layout: Layout, origin: np.ndarray, dirs: np.ndarray, faces: dict[int, int]
               ) -> tuple[np.ndarray, np.ndarray]:
    """Where rays from inside the room box leave it: (t [N], shell primitive [N]); the nearest
    of the six boundary planes (the shell slabs' inner faces), no hit through a face without
    a slab (an open ceiling)."""
    best_t = np.full(dirs.shape[0], np.inf)
    best_face = np.full(dirs.shape[0], -1, dtype=np.int64)
    for axis in range(3):
        d = dirs[:, axis]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_low = np.where(d < 0, (0.0 - origin[axis]) / d, np.inf)
            t_high = np.where(d > 0, (layout.size[axis] - origin[axis]) / d, np.inf)
        for face, t in ((2 * axis, t_low), (2 * axis + 1, t_high)):
            better = t < best_t
            best_t = np.where(better, t, best_t)
            best_face = np.where(better, face, best_face)
    lookup = np.full(7, -1, dtype=np.int64)
    for face, p in faces.items():
        lookup[face] = p
    primitive = lookup[best_face]
    return np.where(primitive >= 0, best_t, np.inf), primitive


# Box edges as corner index pairs (corners are ordered x-major, then y, then z).
_EDGES = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]


def _pixels(camera: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Camera-frame points [...,3] (z > 0) -> pixel coordinates [...,2]."""
    x, y = camera[..., 0] / camera[..., 2], camera[..., 1] / camera[..., 2]
    return np.stack([intrinsics[0, 0] * x + intrinsics[0, 1] * y + intrinsics[0, 2],
                     intrinsics[1, 1] * y + intrinsics[1, 2]], axis=-1)


def _clipped_rect(corners: np.ndarray, near: float, intrinsics: np.ndarray, height: int,
                  width: int) -> tuple[int, int, int, int]:
    """Pixel rectangle bounding the projection of a box (camera-frame corners [8,3]) clipped
    to z >= near: the clipped convex polytope's vertices are the corners in front and the
    edge crossings of the plane."""
    z = corners[:, 2]
    points = [corners[z >= near]]
    for i, j in _EDGES:
        if (z[i] - near) * (z[j] - near) < 0:
            f = (near - z[i]) / (z[j] - z[i])
            points.append((corners[i] + f * (corners[j] - corners[i]))[None])
    clipped = np.concatenate(points)
    if clipped.shape[0] == 0:
        return 0, -1, 0, -1
    uv = _pixels(clipped, intrinsics)
    u0, u1 = max(0, math.floor(uv[:, 0].min())), min(width - 1, math.ceil(uv[:, 0].max()))
    v0, v1 = max(0, math.floor(uv[:, 1].min())), min(height - 1, math.ceil(uv[:, 1].max()))
    return u0, u1, v0, v1


def screen_rects(layout: Layout, cam_to_world: np.ndarray, intrinsics: np.ndarray, height: int,
                 width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every primitive: whether it can be seen at all [P], the nearest corner depth [P]
    and the pixel rectangle (u0, u1, v0, v1) [P,4] that contains every pixel whose ray can
    hit it ((0, W-1, 0, H-1) when it may come closer than the clipping distance).

    A convex solid entirely behind the image plane cannot meet rays (z > 0). Otherwise its
    bounding box is clipped to z >= near, with near small enough that no point of the box
    lies in the frustum in front of the near plane (such a point would be closer to the
    camera than the box's distance), and the projection of the clipped polytope is bounded
    by its projected vertices.
    """
    g = layout.geometry
    rotation, center = cam_to_world[:3, :3], cam_to_world[:3, 3]
    # camera frame [P,8,3], elementwise (no BLAS: its rounding may depend on threading)
    corners = sum((g["corners"][..., i:i + 1] - center[i]) * rotation[i] for i in range(3))
    z = corners[..., 2]
    visible = (z > 0).any(axis=1)
    # distance from the camera centre to each bounding box
    c, s = np.cos(g["yaw"]), np.sin(g["yaw"])
    d = center - g["center"]
    local = np.stack([c * d[:, 0] + s * d[:, 1], c * d[:, 1] - s * d[:, 0], d[:, 2]], axis=1)
    distance = np.linalg.norm(np.maximum(np.abs(local) - g["half"], 0.0), axis=1)
    image_corners = np.array([[-0.5, -0.5, 1.0], [width - 0.5, height - 0.5, 1.0],
                              [-0.5, height - 0.5, 1.0], [width - 0.5, -0.5, 1.0]])
    reach = float(np.linalg.norm(image_corners @ np.linalg.inv(intrinsics).T, axis=1).max())
    near = 0.999 * distance / reach  # frustum points nearer than this are nearer than the box
    rects = np.tile(np.array([0, width - 1, 0, height - 1]), (len(z), 1))
    simple = visible & (z >= near[:, None]).all(axis=1) & (near > 1e-9)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = _pixels(corners, intrinsics)
    lo, hi = np.floor(uv.min(axis=1)), np.ceil(uv.max(axis=1))
    rects[simple, 0] = np.maximum(0, lo[simple, 0])
    rects[simple, 1] = np.minimum(width - 1, hi[simple, 0])
    rects[simple, 2] = np.maximum(0, lo[simple, 1])
    rects[simple, 3] = np.minimum(height - 1, hi[simple, 1])
    for p in np.flatnonzero(visible & ~simple & (near > 1e-9)).tolist():
        rects[p] = _clipped_rect(corners[p], float(near[p]), intrinsics, height, width)
    return visible, z.min(axis=1), rects


def cast_view(layout: Layout, intrinsics: np.ndarray, cam_to_world: np.ndarray, height: int,
              width: int, rays: tuple[np.ndarray, np.ndarray] | None = None) -> Hits:
    """Hits of the pixel rays of one view [H*W] (the fast path, :func:`_cast`)."""
    origin, dirs = rays if rays is not None else pixel_rays(intrinsics, cam_to_world, height, width)
    t, primitive = _cast(layout, intrinsics, cam_to_world, height, width, origin, dirs)
    return _with_normals(layout, origin, dirs, t, primitive)


def _cast(layout: Layout, intrinsics: np.ndarray, cam_to_world: np.ndarray, height: int,
          width: int, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit (t [N], primitive [N]) of the pixel rays of one view.

    The camera must be inside the room box: the shell hit is where the ray leaves the box;
    objects are tested front to back (by their nearest corner depth), each against the
    pixels of its screen rectangle (:func:`screen_rects`) whose current hit is not nearer
    than that corner depth (nothing of the object can be nearer). Same hits as
    :func:`cast_rays_reference` up to rounding.
    """
    if not ((origin > 0).all() and (origin < layout.size).all()):
        raise ValueError(f"camera centre {origin.tolist()} is outside the room box")
    faces = shell_primitives(layout)
    t_best, p_best = _room_exit(layout, origin, dirs, faces)
    visible, z_min, rects = screen_rects(layout, cam_to_world, intrinsics, height, width)
    visible[list(faces.values())] = False
    order = np.flatnonzero(visible)
    order = order[np.lexsort((order, z_min[order]))]
    for p in order.tolist():
        u0, u1, v0, v1 = rects[p].tolist()
        if u0 > u1 or v0 > v1:
            continue
        index = (np.arange(v0, v1 + 1)[:, None] * width + np.arange(u0, u1 + 1)[None, :]).ravel()
        index = index[t_best[index] >= z_min[p]]
        if index.shape[0] == 0:
            continue
        t, _ = _intersect(layout.primitives[p], origin, dirs[index])
        _keep_nearer(t_best, p_best, index, t, p)
    return np.where(p_best >= 0, t_best, np.inf), p_best


@dataclass
class ViewRender:
    """One rendered view: ``depth [H,W]`` (0 = no hit), ``radiance [H,W,3]`` linear,
    ``semantic``/``instance [H,W]`` int64, ``normal [H,W,3]``, ``incidence [H,W]`` = |cos| of the
    angle between the ray and the surface normal (0 where no hit)."""

    depth: np.ndarray
    radiance: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    normal: np.ndarray
    incidence: np.ndarray


def _chunks(primitive: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """(primitive, row indices) for every primitive present in ``primitive [N]`` (-1 skipped)."""
    order = np.argsort(primitive, kind="stable")
    bounds = np.flatnonzero(np.diff(primitive[order])) + 1
    return [(int(primitive[c[0]]), c) for c in np.split(order, bounds) if c.shape[0] and primitive[c[0]] >= 0]


def _radiance(layout: Layout, p: int, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    prim = layout.primitives[p]
    local = prim.to_local(points)
    color = albedo(prim.material, local + prim.texture_offset)
    if prim.detail is not None:
        color = detail_albedo(prim.detail, color, local)
    radiance = shade(color, points, normals, layout.light, layout.ambient, prim.material.emission)
    if layout.illumination is not None:
        radiance *= layout.illumination.factor(points)[:, None]
    return radiance


def surface_radiance(layout: Layout, points: np.ndarray, normals: np.ndarray,
                     primitive: np.ndarray) -> np.ndarray:
    """Lambertian radiance [N,3] of surface points on the given primitives (-1: black)."""
    radiance = np.zeros_like(points)
    for p, chunk in _chunks(primitive):
        radiance[chunk] = _radiance(layout, p, points[chunk], normals[chunk])
    return radiance


def render_view(layout: Layout, intrinsics: np.ndarray, cam_to_world: np.ndarray, height: int,
                width: int) -> ViewRender:
    """Render depth, labels and linear radiance of one view (no sensor effects)."""
    origin, dirs = pixel_rays(intrinsics, cam_to_world, height, width)
    t, primitive = _cast(layout, intrinsics, cam_to_world, height, width, origin, dirs)
    valid = primitive >= 0
    t = np.where(valid, t, 0.0)
    normal = np.zeros_like(dirs)
    radiance = np.zeros_like(dirs)
    for p, chunk in _chunks(primitive):
        # the entry face's normal: the ray meets its own primitive once more
        _, normal[chunk] = _intersect(layout.primitives[p], origin, dirs[chunk], True)
        radiance[chunk] = _radiance(layout, p, origin + dirs[chunk] * t[chunk, None], normal[chunk])
    object_of = np.array([p.object_index for p in layout.primitives] + [-1])
    semantic_of = np.array([o.semantic for o in layout.objects] + [0])
    instance_of = np.array([o.instance for o in layout.objects] + [0])
    obj = object_of[primitive]  # -1 -> the appended void entry
    unit_dot = np.abs(np.einsum("ij,ij->i", dirs, normal)) / np.linalg.norm(dirs, axis=1)
    incidence = np.where(valid, unit_dot, 0.0)
    shape = (height, width)
    return ViewRender(t.reshape(shape), radiance.reshape(shape + (3,)),
                      semantic_of[obj].reshape(shape), instance_of[obj].reshape(shape),
                      normal.reshape(shape + (3,)), incidence.reshape(shape))

"""The target point cloud of a synthetic room: a ScanNet-mesh-like surface sampling.

Every surface of every primitive is sampled on a jittered grid at about ``spacing`` metres
(at least two samples across each side, so thin parts keep their faces), with exact outward
normals. Samples strictly inside another solid (grown by ``_HIDDEN_MARGIN``) are removed:
faces that touch another object, the floor or a wall, and the parts of walls and floor
covered by objects, are not part of a scanned surface. Colours are the canonical (unit
exposure, noise-free) shaded albedo.
"""

from __future__ import annotations

import math

import numpy as np

from odinseg.data.synthetic.appearance import tone_map
from odinseg.data.synthetic.layout import Layout, Primitive
from odinseg.data.synthetic.render import surface_radiance

_HIDDEN_MARGIN = 1e-3


def _grid(rng: np.random.Generator, length_a: float, length_b: float, spacing: float
          ) -> tuple[np.ndarray, np.ndarray]:
    """Jittered cell centres of an a x b rectangle centred on 0: (a [n], b [n])."""
    na = max(2, math.ceil(length_a / spacing))
    nb = max(2, math.ceil(length_b / spacing))
    ia, ib = np.meshgrid(np.arange(na), np.arange(nb), indexing="ij")
    ja = rng.uniform(-0.3, 0.3, ia.shape)
    jb = rng.uniform(-0.3, 0.3, ib.shape)
    a = ((ia + 0.5 + ja) / na - 0.5) * length_a
    b = ((ib + 0.5 + jb) / nb - 0.5) * length_b
    return a.ravel(), b.ravel()


def _box_samples(rng: np.random.Generator, prim: Primitive, spacing: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Local points and normals of the box faces flagged in ``prim.faces``."""
    points, normals = [], []
    h = prim.half
    for face in range(6):
        if not prim.faces[face]:
            continue
        axis, sign = face // 2, (-1.0 if face % 2 == 0 else 1.0)
        others = [i for i in range(3) if i != axis]
        a, b = _grid(rng, 2 * h[others[0]], 2 * h[others[1]], spacing)
        local = np.zeros((a.shape[0], 3))
        local[:, axis] = sign * h[axis]
        local[:, others[0]], local[:, others[1]] = a, b
        normal = np.zeros_like(local)
        normal[:, axis] = sign
        points.append(local)
        normals.append(normal)
    return np.concatenate(points), np.concatenate(normals)


def _cylinder_samples(rng: np.random.Generator, prim: Primitive, spacing: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    radius, half_height = float(prim.half[0]), float(prim.half[2])
    points, normals = [], []
    if prim.faces[0]:
        na = max(8, math.ceil(2 * math.pi * radius / spacing))
        nz = max(2, math.ceil(2 * half_height / spacing))
        ia, iz = np.meshgrid(np.arange(na), np.arange(nz), indexing="ij")
        angle = ((ia + 0.5 + rng.uniform(-0.3, 0.3, ia.shape)) / na * 2 * math.pi).ravel()
        z = (((iz + 0.5 + rng.uniform(-0.3, 0.3, iz.shape)) / nz - 0.5) * 2 * half_height).ravel()
        points.append(np.stack([radius * np.cos(angle), radius * np.sin(angle), z], axis=1))
        normals.append(np.stack([np.cos(angle), np.sin(angle), np.zeros_like(z)], axis=1))
    for face, sign in ((1, -1.0), (2, 1.0)):
        if not prim.faces[face]:
            continue
        rings = max(1, math.ceil(radius / spacing))
        disc = []
        for k in range(rings):
            r = (k + 0.5 + rng.uniform(-0.2, 0.2)) / rings * radius
            count = max(3, math.ceil(2 * math.pi * r / spacing))
            angle = (np.arange(count) + rng.uniform(0, 1)) / count * 2 * math.pi
            disc.append(np.stack([r * np.cos(angle), r * np.sin(angle)], axis=1))
        xy = np.concatenate(disc)
        points.append(np.concatenate([xy, np.full((xy.shape[0], 1), sign * half_height)], axis=1))
        normals.append(np.tile([0.0, 0.0, sign], (xy.shape[0], 1)))
    return np.concatenate(points), np.concatenate(normals)


def _rotate_z(xyz: np.ndarray, yaw: float) -> np.ndarray:
    """Rotate [N,3] about +z, elementwise (a BLAS product's rounding may depend on threading)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([c * xyz[:, 0] - s * xyz[:, 1], s * xyz[:, 0] + c * xyz[:, 1], xyz[:, 2]], axis=1)


def _to_world(prim: Primitive, local: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return _rotate_z(local, prim.yaw) + prim.center, _rotate_z(normal, prim.yaw)


def sample_surfaces(layout: Layout, spacing: float, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All flagged surfaces: points [M,3], unit normals [M,3], primitive index [M]."""
    points, normals, owner = [], [], []
    for p, prim in enumerate(layout.primitives):
        sampler = _box_samples if prim.kind == "box" else _cylinder_samples
        local, local_normal = sampler(rng, prim, spacing)
        world, world_normal = _to_world(prim, local, local_normal)
        points.append(world)
        normals.append(world_normal)
        owner.append(np.full(world.shape[0], p, dtype=np.int64))
    return np.concatenate(points), np.concatenate(normals), np.concatenate(owner)


def hidden_mask(layout: Layout, points: np.ndarray, owner: np.ndarray,
                margin: float = _HIDDEN_MARGIN) -> np.ndarray:
    """Points strictly inside another primitive grown by ``margin`` -> bool [M].

    The shell slabs (walls, floor, ceiling) cover everything beyond the room box's faces, so
    for them "inside the grown slab" is one coordinate comparison per face.
    """
    from odinseg.data.synthetic.render import shell_primitives

    hidden = np.zeros(points.shape[0], dtype=bool)
    faces = shell_primitives(layout)
    for face, p in faces.items():
        axis = face // 2
        beyond = points[:, axis] < margin if face % 2 == 0 else points[:, axis] > layout.size[axis] - margin
        hidden |= beyond & (owner != p)
    shell = set(faces.values())
    order = np.argsort(points[:, 0], kind="stable")
    xs = points[order, 0]
    for p, prim in enumerate(layout.primitives):
        if p in shell:
            continue
        corners = prim.corners()
        lo, hi = corners.min(axis=0) - margin, corners.max(axis=0) + margin
        start, stop = np.searchsorted(xs, lo[0]), np.searchsorted(xs, hi[0], side="right")
        candidates = order[start:stop]
        box = candidates[np.all((points[candidates] > lo) & (points[candidates] < hi), axis=1)
                         & (owner[candidates] != p)]
        if box.shape[0]:
            hidden[box[prim.contains(points[box], margin)]] = True
    return hidden


def hidden_mask_reference(layout: Layout, points: np.ndarray, owner: np.ndarray,
                          margin: float = _HIDDEN_MARGIN) -> np.ndarray:
    """Every point against every other primitive's grown solid (the reference)."""
    hidden = np.zeros(points.shape[0], dtype=bool)
    for p, prim in enumerate(layout.primitives):
        hidden |= prim.contains(points, margin) & (owner != p)
    return hidden


def build_point_cloud(layout: Layout, spacing: float, rng: np.random.Generator
                      ) -> dict[str, np.ndarray]:
    """The target cloud: points, normals (float32), colors (uint8), primitive, semantic and
    instance labels."""
    points, normals, owner = sample_surfaces(layout, spacing, rng)
    keep = ~hidden_mask(layout, points, owner)
    points, normals, owner = points[keep], normals[keep], owner[keep]
    radiance = surface_radiance(layout, points, normals, owner)
    colors = np.round(tone_map(radiance) * 255.0).astype(np.uint8)
    object_of = np.array([prim.object_index for prim in layout.primitives])
    semantic_of = np.array([o.semantic for o in layout.objects])
    instance_of = np.array([o.instance for o in layout.objects])
    obj = object_of[owner]
    return {"points": points.astype(np.float32), "normals": normals.astype(np.float32),
            "colors": colors, "primitive": owner, "semantic": semantic_of[obj].astype(np.int64),
            "instance": instance_of[obj].astype(np.int64)}

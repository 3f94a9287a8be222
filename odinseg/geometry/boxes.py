"""Gravity-aligned oriented 3D boxes of point sets (world z up).

The footprint is the minimum-area rectangle of the points' xy (exact: one side of the optimal
rectangle lies on an edge of the convex hull, so every hull edge direction is tried); the
box spans the points' z range. Conventions: ``length`` is the longer horizontal side, along
the box's x axis; ``width`` the shorter; ``yaw`` is the angle (radians, about +z,
counter-clockwise from world +x) of the length axis, in (-pi/2, pi/2].
"""

from __future__ import annotations

import math

import numpy as np


def unique_rows(xy: np.ndarray) -> np.ndarray:
    """The distinct rows of xy [N,2] in ascending (x, y) order: ``np.unique(xy, axis=0)``'s
    result, from one lexsort instead of its structured-array sort (several times faster)."""
    if xy.shape[0] == 0:
        return xy.copy()
    ordered = xy[np.lexsort((xy[:, 1], xy[:, 0]))]
    first = np.ones(ordered.shape[0], dtype=bool)
    first[1:] = (ordered[1:] != ordered[:-1]).any(axis=1)
    return ordered[first]


def convex_hull_2d(xy: np.ndarray) -> np.ndarray:
    """Convex hull of xy [N,2] (qhull, float64): [H,2] counter-clockwise vertices; for
    degenerate input the distinct point (H = 1) or the two ends of the segment (H = 2)."""
    from scipy.spatial import ConvexHull, QhullError

    points = unique_rows(np.asarray(xy, dtype=np.float64).reshape(-1, 2))
    if points.shape[0] <= 2:
        return points
    try:
        return points[ConvexHull(points).vertices]
    except QhullError:  # collinear: the extremes along the line
        along = (points - points[0]) @ (points[-1] - points[0])
        return points[[int(np.argmin(along)), int(np.argmax(along))]]


def _wrap_yaw(yaw: float) -> float:
    """Angle of an undirected axis, in (-pi/2, pi/2]."""
    yaw = math.fmod(yaw, math.pi)
    if yaw <= -math.pi / 2:
        yaw += math.pi
    elif yaw > math.pi / 2:
        yaw -= math.pi
    return yaw


def min_area_rectangle(xy: np.ndarray) -> tuple[float, float, float, float, float]:
    """Minimum-area enclosing rectangle of xy [N,2] (N >= 1): (cx, cy, length, width, yaw)
    in the module's conventions. Degenerate sets give zero width (and length)."""
    hull = convex_hull_2d(xy)
    if hull.shape[0] == 1:
        return float(hull[0, 0]), float(hull[0, 1]), 0.0, 0.0, 0.0
    edges = np.roll(hull, -1, axis=0) - hull if hull.shape[0] > 2 else hull[1:] - hull[:1]
    angles = np.arctan2(edges[:, 1], edges[:, 0])
    best = None
    for angle in angles:
        c, s = math.cos(angle), math.sin(angle)
        u = hull @ np.array([c, s])  # along the edge
        v = hull @ np.array([-s, c])  # across it
        area = (u.max() - u.min()) * (v.max() - v.min())
        if best is None or area < best[0] - 1e-12:
            best = (area, angle, u.min(), u.max(), v.min(), v.max())
    _, angle, u0, u1, v0, v1 = best
    c, s = math.cos(angle), math.sin(angle)
    um, vm = (u0 + u1) / 2, (v0 + v1) / 2
    cx, cy = um * c - vm * s, um * s + vm * c
    along, across = u1 - u0, v1 - v0
    if across > along:
        along, across, angle = across, along, angle + math.pi / 2
    return float(cx), float(cy), float(along), float(across), _wrap_yaw(angle)


def oriented_box(xyz: np.ndarray) -> tuple[float, float, float, float, float, float, float]:
    """Gravity-aligned box of xyz [N,3] (N >= 1): (cx, cy, cz, length, width, height, yaw)."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if xyz.shape[0] == 0:
        raise ValueError("oriented_box: expected at least one point, got none")
    cx, cy, length, width, yaw = min_area_rectangle(xyz[:, :2])
    z0, z1 = float(xyz[:, 2].min()), float(xyz[:, 2].max())
    return cx, cy, (z0 + z1) / 2, length, width, z1 - z0, yaw


def box_corners(box) -> np.ndarray:
    """The 8 corners [8,3] of a box (cx, cy, cz, length, width, height, yaw): bottom face
    counter-clockwise, then the top face."""
    cx, cy, cz, length, width, height, yaw = (float(v) for v in box)
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64) * [length / 2, width / 2]
    xy = local @ np.array([[c, s], [-s, c]]) + [cx, cy]
    bottom = np.column_stack([xy, np.full(4, cz - height / 2)])
    top = np.column_stack([xy, np.full(4, cz + height / 2)])
    return np.concatenate([bottom, top])

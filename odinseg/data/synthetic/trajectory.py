"""Handheld-scan camera paths: a smooth loop through close-range viewpoints of the contents.

Each labelled object gets a viewpoint 0.9-1.8 m from it on the room side, at 1.2-1.8 m
height; the viewpoints (ordered around the room centre) and the objects they look at are
joined by closed Catmull-Rom splines and sampled at equal arc length, with small
hand-shake, roll, and pitch limited to looking down. Cameras are kept off the walls and out
of tall furniture. Poses are camera-to-world in the OpenCV convention (x right, y down,
z forward).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from odinseg.data.synthetic.layout import Layout


@dataclass
class TrajectoryConfig:
    """Camera path parameters (metres, degrees)."""

    height: tuple[float, float] = (1.2, 1.8)
    distance: tuple[float, float] = (0.9, 1.8)
    wall_margin: float = 0.35
    obstacle_margin: float = 0.3
    shake: float = 0.02
    roll_deg: float = 3.0
    pitch_deg: tuple[float, float] = (-70.0, -8.0)


def look_at(position: np.ndarray, target: np.ndarray, roll: float = 0.0,
            pitch_limits: tuple[float, float] | None = None) -> np.ndarray:
    """Camera-to-world [4,4] (OpenCV axes) at ``position`` looking at ``target``; world z up.

    ``pitch_limits`` (radians) clamp the elevation of the viewing direction; ``roll`` (radians)
    turns the camera about its viewing axis.
    """
    forward = np.asarray(target, float) - np.asarray(position, float)
    yaw = math.atan2(forward[1], forward[0])
    pitch = math.atan2(forward[2], math.hypot(forward[0], forward[1]))
    if pitch_limits is not None:
        pitch = min(max(pitch, pitch_limits[0]), pitch_limits[1])
    forward = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    right, down = math.cos(roll) * right + math.sin(roll) * down, -math.sin(roll) * right + math.cos(roll) * down
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, position
    return pose


def _catmull_rom_loop(points: np.ndarray, samples_per_segment: int) -> np.ndarray:
    """Closed uniform Catmull-Rom curve through points [K,D] -> [K*S,D]."""
    k = points.shape[0]
    t = (np.arange(samples_per_segment) / samples_per_segment)[:, None]
    out = []
    for i in range(k):
        p0, p1, p2, p3 = points[(i - 1) % k], points[i], points[(i + 1) % k], points[(i + 2) % k]
        out.append(0.5 * (2 * p1 + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2
                          + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3))
    return np.concatenate(out)


def _push_out(xy: np.ndarray, layout: Layout, config: TrajectoryConfig) -> np.ndarray:
    """Move camera positions [N,2] out of tall objects' footprints (grown by the margin) and
    inside the room's wall margin."""
    obstacles = [o.box for o in layout.objects
                 if o.label not in ("wall", "floor", "ceiling") and o.box[6] > 0.95]
    return push_out_of_boxes(xy, obstacles, np.zeros(2), np.asarray(layout.size[:2], dtype=np.float64),
                             config.obstacle_margin, config.wall_margin)


def push_out_of_boxes(xy: np.ndarray, obstacles: list[tuple], lo: np.ndarray, hi: np.ndarray,
                      obstacle_margin: float, wall_margin: float) -> np.ndarray:
    """Camera positions xy [N,2] moved out of obstacle footprints (``(cx, cy, hx, hy, yaw, z0,
    z1)`` boxes grown by ``obstacle_margin``, each point to its nearest side) and into the
    rectangle [lo, hi] shrunk by ``wall_margin``; three passes -> [N,2]."""
    xy = xy.copy()
    for _ in range(3):
        for cx, cy, hx, hy, yaw, _, _ in obstacles:
            c, s = math.cos(yaw), math.sin(yaw)
            d = xy - [cx, cy]
            lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
            gx, gy = hx + obstacle_margin, hy + obstacle_margin
            inside = (np.abs(lx) < gx) & (np.abs(ly) < gy)
            if not inside.any():
                continue
            along_x = (gx - np.abs(lx)) < (gy - np.abs(ly))
            lx = np.where(inside & along_x, np.sign(lx + 1e-12) * gx, lx)
            ly = np.where(inside & ~along_x, np.sign(ly + 1e-12) * gy, ly)
            xy[:, 0], xy[:, 1] = cx + c * lx - s * ly, cy + s * lx + c * ly
        xy[:, 0] = np.clip(xy[:, 0], lo[0] + wall_margin, hi[0] - wall_margin)
        xy[:, 1] = np.clip(xy[:, 1], lo[1] + wall_margin, hi[1] - wall_margin)
    return xy


def _smooth_wave(rng: np.random.Generator, s: np.ndarray, dims: int, cycles: tuple[float, float]
                 ) -> np.ndarray:
    """A smooth random signal [N,dims] in [-1, 1] over the loop parameter s in [0, 1)."""
    out = np.zeros((s.shape[0], dims))
    for d in range(dims):
        for _ in range(2):
            f = rng.uniform(*cycles)
            out[:, d] += 0.5 * np.sin(2 * math.pi * f * s + rng.uniform(0, 2 * math.pi))
    return out


def handheld_trajectory(layout: Layout, num_poses: int, rng: np.random.Generator,
                        config: TrajectoryConfig | None = None) -> np.ndarray:
    """``num_poses`` camera-to-world poses [N,4,4] along a handheld-like loop."""
    config = config or TrajectoryConfig()
    size = layout.size
    center = np.array([size[0] / 2, size[1] / 2])
    anchors, targets = [], []
    for obj in layout.objects:
        if not obj.semantic or obj.label in ("wall", "floor"):
            continue
        cx, cy, _, _, _, z0, z1 = obj.box
        anchors.append([cx, cy])
        targets.append([cx, cy, float(np.clip(0.5 * (z0 + z1), 0.3, 1.5))])
    while len(anchors) < 4:  # an almost empty room: look at the walls
        angle = 2 * math.pi * len(anchors) / 4
        point = center + 0.45 * size[:2] * np.array([math.cos(angle), math.sin(angle)])
        anchors.append(point.tolist())
        targets.append([point[0], point[1], 1.0])
    anchors_xy, targets_xyz = np.array(anchors), np.array(targets)
    angle = np.arctan2(anchors_xy[:, 1] - center[1], anchors_xy[:, 0] - center[0])
    order = np.argsort(angle, kind="stable")
    if rng.random() < 0.5:
        order = order[::-1]
    anchors_xy, targets_xyz = anchors_xy[order], targets_xyz[order]
    inward = center - anchors_xy
    norm = np.linalg.norm(inward, axis=1, keepdims=True)
    random_dir = rng.normal(size=inward.shape)
    inward = np.where(norm > 0.2, inward / np.maximum(norm, 1e-9),
                      random_dir / np.linalg.norm(random_dir, axis=1, keepdims=True))
    lateral = np.stack([-inward[:, 1], inward[:, 0]], axis=1)
    distance = rng.uniform(*config.distance, size=(len(anchors_xy), 1))
    viewpoints = anchors_xy + inward * distance + lateral * rng.uniform(-0.4, 0.4, (len(anchors_xy), 1))
    heights = rng.uniform(*config.height, size=(len(anchors_xy), 1))
    path = _catmull_rom_loop(np.concatenate([viewpoints, heights], axis=1), 64)
    aims = _catmull_rom_loop(targets_xyz, 64)
    step = np.linalg.norm(np.diff(np.concatenate([path, path[:1]]), axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(step)])
    total = arc[-1]
    s = (rng.uniform(0, 1) + np.arange(num_poses) / num_poses) % 1.0
    dense = np.arange(path.shape[0] + 1)
    position_index = np.interp(s * total, arc, dense)
    closed_path, closed_aims = np.concatenate([path, path[:1]]), np.concatenate([aims, aims[:1]])
    positions = np.stack([np.interp(position_index, dense, closed_path[:, d]) for d in range(3)], axis=1)
    looks = np.stack([np.interp(position_index, dense, closed_aims[:, d]) for d in range(3)], axis=1)
    order_s = s  # handheld wobble depends on the loop position
    positions += config.shake * _smooth_wave(rng, order_s, 3, (8.0, 25.0))
    looks += 0.1 * _smooth_wave(rng, order_s, 3, (3.0, 10.0))
    positions[:, :2] = _push_out(positions[:, :2], layout, config)
    positions[:, 2] = np.clip(positions[:, 2], config.height[0] - 0.05, config.height[1] + 0.05)
    roll = math.radians(config.roll_deg) * _smooth_wave(rng, order_s, 1, (2.0, 6.0))[:, 0]
    limits = (math.radians(config.pitch_deg[0]), math.radians(config.pitch_deg[1]))
    return np.stack([look_at(p, q, r, limits) for p, q, r in zip(positions, looks, roll)])

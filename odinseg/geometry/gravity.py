"""Gravity from geometry: the floor plane and the up axis of a scanned room.

ScanNet-trained weights assume a z-up world with the floor near z = 0; captures come in
y-up worlds (ARKit, OpenGL), arbitrary SLAM frames (the first camera's) or tilted ones.
:func:`estimate_floor` finds the floor from the cloud: the cameras' mean "up" (-y of the
OpenCV camera; hand-held and robot captures are held roughly upright) picks the upward-
facing surfaces (normals facing the camera and within 30 degrees of it), their mean normal
refines the direction, and the lowest well-supported height band along it is the floor,
fitted as a plane by least squares (twice, the second time in a 2 cm band). Ceilings face
down at the cameras and are never candidates; table tops sit above the floor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from odinseg.errors import InputError
from odinseg.geometry.cameras import rotation_between

__all__ = ["FloorEstimate", "estimate_floor", "up_alignment"]

# Cones (degrees) of the mode search for the upward-facing direction, widest first.
UP_CONES_DEG = (30.0, 20.0, 10.0)
# Height histogram bin; a floor bin needs this fraction of the fullest bin's count.
HEIGHT_BIN_M = 0.02
FLOOR_MIN_FRACTION = 0.2
# Points within these distances of the floor height are refitted (first and second pass).
FLOOR_BANDS_M = (0.05, 0.02)
# Fewer upward-facing points than this: no floor is reported.
MIN_FLOOR_POINTS = 50
# A floor plane holding less than this fraction of the sampled points is not trusted enough to
# turn the scene by default (a sliver of floor at the image edge, a shelf top).
CONFIDENT_FLOOR_SUPPORT = 0.002


@dataclass(frozen=True)
class FloorEstimate:
    """The floor plane {p : up . p = height} of a scene (world frame, metres).

    up: [3] unit normal pointing away from the floor, into the room; tilt_deg: angle between
    ``up`` and the world's +z; num_points: floor points in the final fit; rms_m: their RMS
    distance to the plane; support: ``num_points`` over all the points the estimate was given.
    """

    up: np.ndarray
    height: float
    tilt_deg: float
    num_points: int
    rms_m: float
    support: float = 1.0

    @property
    def confident(self) -> bool:
        """Whether the plane holds at least ``CONFIDENT_FLOOR_SUPPORT`` of the points."""
        return self.support >= CONFIDENT_FLOOR_SUPPORT

    def describe(self) -> str:
        x, y, z = (round(float(c), 3) + 0.0 for c in self.up)  # + 0.0: no "-0.000"
        return (f"floor plane: up ({x:+.3f}, {y:+.3f}, {z:+.3f}), {self.tilt_deg:.1f} deg from +z, "
                f"at {self.height:+.3f} m along up ({self.num_points} points, rms {self.rms_m * 100:.1f} cm)")


def _fit_plane(points: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, float]:
    centre = points.mean(0)
    _, _, vt = np.linalg.svd(points - centre, full_matrices=False)
    normal = vt[-1]
    if normal @ prior < 0:
        normal = -normal
    return normal, float(normal @ centre)


def estimate_floor(points: np.ndarray, normals: np.ndarray, cam_to_world: np.ndarray,
                   *, source: str = "scene") -> FloorEstimate:
    """The floor of a room from its cloud (module docstring).

    points: [N,3] world; normals: [N,3] unit, facing the camera that saw the point;
    cam_to_world: [V,4,4] OpenCV axes. Raises InputError naming ``source`` when the cameras
    have no consistent up direction or too few upward-facing points exist.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    poses = np.asarray(cam_to_world, dtype=np.float64)
    camera_up = -poses[:, :3, 1].mean(0)
    if np.linalg.norm(camera_up) < 0.3:
        raise InputError(f"{source}: the cameras' up directions disagree (mean length "
                         f"{np.linalg.norm(camera_up):.2f}); cannot tell the up axis")
    prior = camera_up / np.linalg.norm(camera_up)
    up = prior
    for cone in UP_CONES_DEG:
        upward = normals @ up > np.cos(np.radians(cone))
        if upward.sum() < MIN_FLOOR_POINTS:
            raise InputError(f"{source}: only {int(upward.sum())} upward-facing points; "
                             "no floor in view to align to")
        up = normals[upward].mean(0)
        up /= np.linalg.norm(up)
    heights = points[upward] @ up
    low, high = float(heights.min()), float(heights.max())
    bins = max(1, int(np.ceil((high - low) / HEIGHT_BIN_M)))
    counts, edges = np.histogram(heights, bins=bins, range=(low, low + bins * HEIGHT_BIN_M))
    first = int(np.flatnonzero(counts >= FLOOR_MIN_FRACTION * counts.max())[0])
    height = float(0.5 * (edges[first] + edges[first + 1]))
    candidates = points[upward]
    chosen = candidates
    for band in FLOOR_BANDS_M:
        chosen = candidates[np.abs(candidates @ up - height) < band]
        if len(chosen) < 3:
            break
        up, height = _fit_plane(chosen, prior)
    if len(chosen) < MIN_FLOOR_POINTS:
        raise InputError(f"{source}: the lowest upward-facing surface has only {len(chosen)} points; "
                         "no floor plane to align to (cameras pitched steeply in one direction?)")
    residual = chosen @ up - height
    tilt = float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0))))
    return FloorEstimate(up=up, height=height, tilt_deg=tilt, num_points=int(len(chosen)),
                         rms_m=float(np.sqrt(np.mean(residual ** 2))), support=len(chosen) / len(points))


def up_alignment(floor: FloorEstimate, heading: np.ndarray | None = None) -> np.ndarray:
    """The rigid transform [4,4] that turns ``floor.up`` into +z and puts the floor at z = 0.

    heading: None keeps the input's heading (the smallest rotation); a direction [3] (e.g. the
    first camera's right axis) becomes +x once projected onto the floor, so that the aligned
    frame depends on the scene and not on the axes it came in (two captures of one room in
    different world frames align to the same frame). Raises InputError when ``heading`` is
    (nearly) vertical.
    """
    up = np.asarray(floor.up, dtype=np.float64)
    T = np.eye(4)
    if heading is None:
        T[:3, :3] = rotation_between(up, np.array([0.0, 0.0, 1.0]))
    else:
        heading = np.asarray(heading, dtype=np.float64)
        along = heading - (heading @ up) * up
        if np.linalg.norm(along) < 1e-3 * np.linalg.norm(heading):
            raise InputError("heading: expected a direction that is not vertical")
        x_axis = along / np.linalg.norm(along)
        T[:3, :3] = np.stack([x_axis, np.cross(up, x_axis), up])  # rows: the aligned axes in the input frame
    T[2, 3] = -floor.height
    return T

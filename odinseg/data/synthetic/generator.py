"""One synthetic scene end to end: layout -> trajectory -> rendered sensor views + target cloud.

Scene ``index`` of a dataset with seed ``seed`` depends on (seed, index) only: its random
streams are children of ``SeedSequence([seed, index])``, one per stage, so switching a sensor
effect off changes nothing else (same room, path, cloud and segments).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from odinseg.data.synthetic.apartment import ApartmentConfig, generate_apartment, sweep_trajectory
from odinseg.data.synthetic.detail import add_surface_detail
from odinseg.data.synthetic.layout import Layout, LayoutConfig, balanced_room_type, generate_layout
from odinseg.data.synthetic.pointcloud import build_point_cloud
from odinseg.data.synthetic.render import render_view
from odinseg.data.synthetic.sensor import (
    SensorConfig,
    color_cast,
    frame_gains,
    jpeg_round_trip,
    motion_blur,
    perturb_poses,
    sensor_color,
    sensor_depth,
)
from odinseg.data.synthetic.trajectory import TrajectoryConfig, handheld_trajectory
from odinseg.errors import InputError
from odinseg.geometry.superpoints import SuperpointConfig, segment_points

# ScanNet's colour intrinsics at 640x480 (about 58 degrees horizontal field of view).
SCANNET_FOCAL = 577.870605
SCANNET_SIZE = (480, 640)
FAMILIES = ("room", "apartment")
# the apartment family's default horizontal field of view (degrees; ScanNet's is about 58)
APARTMENT_FOV = 45.0


@dataclass
class SynthConfig:
    """Everything that defines a synthetic dataset besides its seed."""

    num_frames: int = 60
    height: int = 240
    width: int = 320
    frame_stride: int = 1
    point_spacing: float = 0.02
    align_segments: bool = True
    layout: LayoutConfig = field(default_factory=LayoutConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    superpoints: SuperpointConfig = field(default_factory=SuperpointConfig)
    # scene family (docs/synthetic.md#scene-families): "room" (one room, handheld loop) or
    # "apartment" (multi-room apartments, occluders, close sweep; ``apartment`` settings)
    family: str = "room"
    # horizontal field of view in degrees (principal point and aspect as ScanNet's); None:
    # the family's default (room: ScanNet's intrinsics exactly, apartment: APARTMENT_FOV)
    fov: float | None = None
    apartment: ApartmentConfig = field(default_factory=ApartmentConfig)
    # procedural surface detail (tiles, planks, carpet, books, papers, skirting boards) and a
    # smooth illumination field (odinseg.data.synthetic.detail); colour only, off by default
    surface_detail: bool = False

    def horizontal_fov(self) -> float | None:
        """The field of view the views are rendered with (None: ScanNet's intrinsics)."""
        if self.fov is not None:
            return float(self.fov)
        return APARTMENT_FOV if self.family == "apartment" else None

    def validate(self) -> None:
        """Raise InputError naming the first bad setting."""
        if int(self.num_frames) < 1:
            raise InputError(f"frames: expected at least 1 frame, got {self.num_frames}")
        if int(self.height) < 8 or int(self.width) < 8:
            raise InputError(f"image size: expected height and width >= 8 pixels, got "
                             f"{self.height}x{self.width}")
        if int(self.frame_stride) < 1:
            raise InputError(f"frame stride: expected >= 1, got {self.frame_stride}")
        if not 0.005 <= float(self.point_spacing) <= 0.2:
            raise InputError(f"point spacing: expected 0.005-0.2 m, got {self.point_spacing}")
        lo, hi = self.layout.room_size
        if not 2.0 <= lo <= hi <= 30.0:
            raise InputError(f"room size: expected 2 <= min <= max <= 30 m, got {lo}-{hi}")
        if not 0 < self.layout.min_objects <= self.layout.max_objects:
            raise InputError(f"objects: expected 0 < min <= max, got {self.layout.min_objects}-"
                             f"{self.layout.max_objects}")
        if self.family not in FAMILIES:
            raise InputError(f"family: expected one of {', '.join(FAMILIES)}, got {self.family!r}")
        if self.fov is not None and not 10.0 <= float(self.fov) <= 120.0:
            raise InputError(f"fov: expected a horizontal field of view of 10-120 degrees, got {self.fov}")
        if self.family == "apartment":
            self.apartment.validate()
        sensor = self.sensor
        if not 0.0 <= float(sensor.motion_blur) <= 1.0:
            raise InputError(f"motion blur (--motion-blur): expected an exposure share of the pose "
                             f"step in 0-1, got {sensor.motion_blur}")
        if not 0.0 <= float(sensor.saturation) <= 3.0:
            raise InputError(f"saturation (--saturation): expected a gain in 0-3 (1: unchanged), got {sensor.saturation}")
        if not 0.0 <= float(sensor.color_cast) <= 1.0:
            raise InputError(f"colour cast (--color-cast): expected a strength in 0-1, got {sensor.color_cast}")
        if not (int(sensor.jpeg_quality) == 0 or 1 <= int(sensor.jpeg_quality) <= 100):
            raise InputError(f"jpeg quality (--jpeg-quality): expected 1-100 (0: off), got {sensor.jpeg_quality}")


def scannet_intrinsics(height: int, width: int, fov: float | None = None) -> np.ndarray:
    """ScanNet's pinhole K scaled to (height, width), pixel centres at integers [3,3]; with
    ``fov`` (horizontal, degrees) the focal length is set to give it (square pixels as
    ScanNet's), the principal point stays."""
    sy, sx = height / SCANNET_SIZE[0], width / SCANNET_SIZE[1]
    K = np.array([[SCANNET_FOCAL * sx, 0.0, (319.5 + 0.5) * sx - 0.5],
                  [0.0, SCANNET_FOCAL * sy, (239.5 + 0.5) * sy - 0.5],
                  [0.0, 0.0, 1.0]])
    if fov is not None:
        scale = (width / 2) / math.tan(math.radians(float(fov)) / 2) / K[0, 0]
        K[0, 0] *= scale
        K[1, 1] *= scale
    return K


def scene_name(index: int) -> str:
    return f"scene{index:04d}_00"


@dataclass
class GeneratedScene:
    """A generated scene plus what only the generator knows: the layout, the true poses
    (the scene's poses carry the sensor's pose error) and the raw FH segments (before the
    split along instance boundaries)."""

    scene: object  # odinseg.data.Scene
    layout: Layout
    true_poses: np.ndarray
    raw_segments: np.ndarray


def generate(index: int, seed: int, config: SynthConfig | None = None, progress=None, *,
             threads: int = 2) -> GeneratedScene:
    """Generate scene ``index`` of the dataset with ``seed``; ``progress(n)`` is called per frame.

    ``threads`` render views concurrently (numpy releases the GIL in its array loops); the
    sensor effects then run in view order, so the result does not depend on it.
    """
    from concurrent.futures import ThreadPoolExecutor

    import torch

    from odinseg.data.classes import scannet20
    from odinseg.data.scene import Scene

    config = config or SynthConfig()
    config.validate()
    # children 0-5 are those of earlier versions (spawn keys do not depend on the count)
    streams = np.random.SeedSequence([int(seed), int(index)]).spawn(8)
    rng_layout, rng_path, rng_cloud, rng_color, rng_depth, rng_pose, rng_detail, rng_cast = (
        np.random.default_rng(s) for s in streams)
    room_type = balanced_room_type(index) if config.layout.balance else None
    stride = int(config.frame_stride)
    num_poses = int(config.num_frames) * stride
    if config.family == "apartment":
        layout = generate_apartment(rng_layout, config.layout, config.apartment, room_type)
        true_all = sweep_trajectory(layout, num_poses, rng_path, config.apartment)
    else:
        layout = generate_layout(rng_layout, config.layout, room_type)
        true_all = handheld_trajectory(layout, num_poses, rng_path, config.trajectory)
    if config.surface_detail:
        add_surface_detail(layout, rng_detail)
    written_all = perturb_poses(true_all, rng_pose, config.sensor)
    frame_ids = list(range(0, num_poses, stride))
    true_poses, written = true_all[frame_ids], written_all[frame_ids]
    height, width = int(config.height), int(config.width)
    K = scannet_intrinsics(height, width, config.horizontal_fov())
    sensor = config.sensor
    exposure, balance = frame_gains(rng_color, len(frame_ids), sensor)
    if sensor.color_cast > 0:
        balance = balance * color_cast(rng_cast, float(sensor.color_cast))[None]
    rgb = np.zeros((len(frame_ids), height, width, 3), np.uint8)
    depth = np.zeros((len(frame_ids), height, width), np.float32)
    semantic = np.zeros((len(frame_ids), height, width), np.int64)
    instance = np.zeros((len(frame_ids), height, width), np.int64)
    chunk = 4 * max(1, int(threads))
    with ThreadPoolExecutor(max(1, int(threads))) as pool:
        for start in range(0, len(frame_ids), chunk):
            views = pool.map(lambda pose: render_view(layout, K, pose, height, width),
                             true_poses[start:start + chunk])
            for v, view in enumerate(views, start):
                radiance = view.radiance
                if sensor.motion_blur > 0:
                    radiance = motion_blur(radiance, view.depth, K, path_step(true_all, frame_ids[v]),
                                           float(sensor.motion_blur))
                rgb[v] = sensor_color(radiance, float(exposure[v]), balance[v], sensor.color_noise, rng_color,
                                      float(sensor.saturation))
                if sensor.jpeg_quality:
                    rgb[v] = jpeg_round_trip(rgb[v], int(sensor.jpeg_quality))
                depth[v] = sensor_depth(view.depth, view.incidence, rng_depth, sensor, fx=float(K[0, 0]))
                semantic[v], instance[v] = view.semantic, view.instance
                if progress is not None:
                    progress(1)
    cloud = build_point_cloud(layout, float(config.point_spacing), rng_cloud)
    sp = config.superpoints
    raw = segment_points(cloud["points"], cloud["normals"], cloud["colors"], k_thresh=sp.k_thresh,
                         min_size=sp.min_size, num_neighbors=sp.num_neighbors,
                         max_edge_length=sp.max_edge_length, color_weight=sp.color_weight)
    segments = split_segments(raw, cloud["instance"]) if config.align_segments else raw
    scene = Scene(
        rgb=torch.from_numpy(rgb).permute(0, 3, 1, 2).contiguous(),
        depth=torch.from_numpy(depth),
        intrinsics=torch.from_numpy(np.repeat(K[None], len(frame_ids), 0).astype(np.float32)),
        cam_to_world=torch.from_numpy(written.astype(np.float32)),
        semantic=torch.from_numpy(semantic), instance=torch.from_numpy(instance),
        points=torch.from_numpy(cloud["points"]), colors=torch.from_numpy(cloud["colors"]),
        normals=torch.from_numpy(cloud["normals"]), segments=torch.from_numpy(segments),
        semantic_points=torch.from_numpy(cloud["semantic"]),
        instance_points=torch.from_numpy(cloud["instance"]),
        scene_id=scene_name(index), classes=scannet20(), frame_ids=frame_ids,
    )
    return GeneratedScene(scene, layout, true_poses, raw)


def path_step(poses: np.ndarray, index: int) -> np.ndarray:
    """The camera's motion at path pose ``index`` [4,4]: the next pose in its frame (the last
    pose repeats the step that led to it)."""
    if poses.shape[0] < 2:
        return np.eye(4)
    i = min(int(index), poses.shape[0] - 2)
    return np.linalg.inv(poses[i]) @ poses[i + 1]


def generate_scene(index: int, seed: int, config: SynthConfig | None = None):
    """Scene ``index`` of the synthetic dataset with ``seed`` as an ``odinseg.data.Scene``."""
    return generate(index, seed, config).scene


def split_segments(segments: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """Split every segment along instance boundaries (as ScanNet's annotation is segment-
    aligned): new ids 0..S'-1 in order of each piece's first point."""
    key = segments.astype(np.int64) * (int(instance.max()) + 1) + instance
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    rank = np.empty(first.shape[0], dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(first.shape[0])
    return rank[inverse]

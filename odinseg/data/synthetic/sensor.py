"""Sensor realism for rendered views: depth noise and holes, colour pipeline, pose errors.

Every effect is on by default at a mild level and switches off on its own (set it to 0 /
False; ``SensorConfig.clean()`` turns all off). Depth: axial noise growing with distance
(Kinect-style ``sigma = 0.0012 + 0.0019 (z - 0.4)^2`` m, Nguyen et al. 2012, times
``depth_noise``), no reading at grazing incidence, at depth discontinuities (with probability
``edge_dropout``), in random blobs (``dropout`` of the pixels) and outside the range, then
millimetre quantisation; optionally (``projector_baseline_m`` > 0, off by default so that the
benchmark's recorded scenes stay as they are) the shadow a structured-light projector beside the
camera casts behind every near edge, where a Kinect reads nothing, and (``registration_border``,
off by default) the bands at the frame's edges that depth registered to the colour camera never
covers. Colour: per-frame exposure and white balance drifting smoothly along
the scan (auto-exposure), gamma 2.2, per-pixel noise; optionally (each off by default) motion
blur along the camera's path during the exposure, a saturation gain, a per-scene
colour cast and a JPEG round trip. Poses: the written poses carry a small per-frame error and a
drift that accumulates along the scan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from odinseg.data.synthetic.appearance import tone_map
from odinseg.geometry.cameras import axis_angle_to_matrix


@dataclass
class SensorConfig:
    """Sensor effects (0 / False disables each)."""

    depth_noise: float = 1.0
    grazing_angle_deg: float = 80.0
    edge_dropout: float = 0.5
    dropout: float = 0.005
    depth_range: tuple[float, float] | None = (0.2, 10.0)
    projector_baseline_m: float = 0.0  # Kinect v1: 0.075 (projector 7.5 cm to the camera's +x)
    # shares of the width / height without depth at the (left, right, top, bottom) edges; None: off
    registration_border: tuple[float, float, float, float] | None = None
    quantize_depth: bool = True
    color_noise: float = 2.0
    exposure_jitter: float = 0.12
    white_balance_jitter: float = 0.04
    pose_noise_m: float = 0.003
    pose_noise_deg: float = 0.15
    pose_drift_m: float = 0.001
    pose_drift_deg: float = 0.05
    # colour realism switches, all off by default (docs/synthetic.md, "Realism"):
    # exposure time as a share of the time between consecutive poses of the path (motion blur)
    motion_blur: float = 0.0
    # saturation gain of the camera's colour processing, in display space (1: off)
    saturation: float = 1.0
    # strength of a per-scene colour cast along the warm-cool axis (imperfect auto white balance)
    color_cast: float = 0.0
    # JPEG round trip of every colour frame at this quality (1-100; 0: off)
    jpeg_quality: int = 0

    @classmethod
    def clean(cls) -> SensorConfig:
        """A perfect sensor: exact depth (still millimetre-quantised), colour and poses."""
        return cls(depth_noise=0.0, grazing_angle_deg=90.0, edge_dropout=0.0, dropout=0.0,
                   depth_range=None, projector_baseline_m=0.0, registration_border=None, quantize_depth=True,
                   color_noise=0.0, exposure_jitter=0.0, white_balance_jitter=0.0, pose_noise_m=0.0,
                   pose_noise_deg=0.0, pose_drift_m=0.0, pose_drift_deg=0.0, motion_blur=0.0,
                   saturation=1.0, color_cast=0.0, jpeg_quality=0)


def _ar1(rng: np.random.Generator, steps: int, dims: int, std: float, rho: float = 0.8) -> np.ndarray:
    """Stationary AR(1) series [steps,dims] with marginal std ``std``."""
    out = np.zeros((steps, dims))
    if std <= 0 or steps == 0:
        return out
    out[0] = rng.normal(0, std, dims)
    innovation = std * math.sqrt(1 - rho * rho)
    for i in range(1, steps):
        out[i] = rho * out[i - 1] + rng.normal(0, innovation, dims)
    return out


def frame_gains(rng: np.random.Generator, num_frames: int, config: SensorConfig
                ) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame exposure gain [V] and white-balance gains [V,3] (mean 1 in log space)."""
    exposure = np.exp(_ar1(rng, num_frames, 1, config.exposure_jitter)[:, 0])
    balance = np.exp(_ar1(rng, num_frames, 3, config.white_balance_jitter))
    return exposure, balance


def sensor_color(radiance: np.ndarray, exposure: float, balance: np.ndarray, noise: float,
                 rng: np.random.Generator, saturation: float = 1.0) -> np.ndarray:
    """Linear radiance [H,W,3] -> uint8 [H,W,3] through exposure, white balance, gamma, the
    saturation gain (chroma about the Rec. 601 luma, in display space), noise (float32
    arithmetic: the result is 8-bit)."""
    gain = (np.float32(exposure) * balance.astype(np.float32))[None, None]
    value = tone_map(radiance.astype(np.float32) * gain) * np.float32(255.0)
    if saturation != 1.0:
        # elementwise rather than a BLAS product, whose rounding may depend on threading
        luma = value[..., 0] * np.float32(0.299) + value[..., 1] * np.float32(0.587) + value[..., 2] * np.float32(0.114)
        value = luma[..., None] + np.float32(saturation) * (value - luma[..., None])
    if noise > 0:
        value += np.float32(noise) * rng.standard_normal(value.shape, dtype=np.float32)
    return np.clip(np.rint(value), 0, 255).astype(np.uint8)


def color_cast(rng: np.random.Generator, strength: float) -> np.ndarray:
    """Per-scene white-balance gains [3]: log gains (a, t, -a) with a ~ strength * U(-0.5, 1)
    along the warm-cool axis (indoor light is more often warm than cool) and a green-magenta
    tint t ~ strength * U(-0.3, 0.3)."""
    warm = strength * rng.uniform(-0.5, 1.0)
    tint = strength * rng.uniform(-0.3, 0.3)
    return np.exp(np.array([warm, tint, -warm]))


def motion_blur(radiance: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, step: np.ndarray,
                exposure: float, max_taps: int = 32) -> np.ndarray:
    """Radiance [H,W,3] integrated over the exposure while the camera moves.

    depth: exact z-depth [H,W] (0 = no surface: treated as far, so only the rotation moves it);
    intrinsics [3,3]; step [4,4]: the next pose in this camera's frame (inv(pose) @ next pose);
    exposure: the share of that step the shutter is open, centred on the pose. Each pixel
    averages the image at the positions its 3D point takes during the exposure (camera
    interpolated along the step: rotation about its axis, translation linearly), one bilinear
    tap per pixel of the longest path (first order: a neighbour's point is taken to move as this
    pixel's does).
    """
    import cv2

    h, w = depth.shape
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    z = np.where(depth > 0, depth, 1e4)
    point = np.stack([(u - intrinsics[0, 2]) / intrinsics[0, 0] * z, (v - intrinsics[1, 2]) / intrinsics[1, 1] * z,
                      z], axis=-1)
    rotvec = cv2.Rodrigues(np.ascontiguousarray(step[:3, :3], dtype=np.float64))[0][:, 0]

    def positions(fraction: float) -> tuple[np.ndarray, np.ndarray]:
        rotation = axis_angle_to_matrix(fraction * rotvec)
        moved = (point - fraction * step[:3, 3]) @ rotation  # camera-at-fraction frame: R^T (X - t)
        depth_f = np.maximum(moved[..., 2], 1e-6)
        return (intrinsics[0, 0] * moved[..., 0] / depth_f + intrinsics[0, 2],
                intrinsics[1, 1] * moved[..., 1] / depth_f + intrinsics[1, 2])

    ends = [positions(sign * exposure / 2) for sign in (-1.0, 1.0)]
    length = float(np.max(np.hypot(ends[1][0] - ends[0][0], ends[1][1] - ends[0][1])))
    taps = int(np.clip(np.ceil(length) + 1, 2, max_taps))
    source = radiance.astype(np.float32)
    total = np.zeros_like(source)
    for fraction in np.linspace(-exposure / 2, exposure / 2, taps):
        map_x, map_y = positions(float(fraction))
        total += cv2.remap(source, map_x.astype(np.float32), map_y.astype(np.float32), cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
    return total / np.float32(taps)


def jpeg_round_trip(rgb: np.ndarray, quality: int) -> np.ndarray:
    """uint8 [H,W,3] -> the same frame encoded as JPEG at ``quality`` (libjpeg through OpenCV,
    4:2:0 chroma subsampling) and decoded."""
    import cv2

    ok, encoded = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("jpeg_round_trip: OpenCV could not encode the frame")
    return np.ascontiguousarray(cv2.imdecode(encoded, cv2.IMREAD_COLOR)[..., ::-1])


def quantize_mm(depth: np.ndarray) -> np.ndarray:
    """Metres -> float32 metres on the millimetre grid (as a 16-bit millimetre PNG stores it)."""
    return (np.round(depth * 1000.0).astype(np.float32) / np.float32(1000.0)).astype(np.float32)


def projector_shadow(depth: np.ndarray, fx: float, baseline_m: float) -> np.ndarray:
    """[H,W] bool: pixels a projector at ``baseline_m`` along the camera's +x does not light.

    depth: exact z-depth [H,W] metres (0 = no surface); fx: focal length in pixels. A pixel at
    column u and depth z sits at u - fx b / z in the (rectified) projector image; it is lit only
    if no pixel to its right, between it and the projector, sits at a smaller projector column
    (that surface blocks the projector's ray). Scanning each row from the right with a running
    minimum finds those: the structured-light shadow left of every near edge, fx b (1/z_far -
    1/z_near) pixels wide.
    """
    h, w = depth.shape
    surface = depth > 0
    column = np.where(surface, np.arange(w, dtype=np.float64)[None, :] - fx * baseline_m /
                      np.where(surface, depth, 1.0), np.inf)
    # smallest projector column strictly to the right of each pixel
    right_min = np.minimum.accumulate(column[:, ::-1], axis=1)[:, ::-1]
    blocker = np.concatenate([right_min[:, 1:], np.full((h, 1), np.inf)], axis=1)
    return surface & (blocker < column - 1e-9)


# Kinect v1 depth registered to colour, measured on the real TUM (fr3) and SUN RGB-D frames of
# tests/fixtures (640x480): columns 10 / 2 at the left, 26 / 43 at the right, rows 11 / 12 at the
# top and 9 / 8 at the bottom hold no reading; their means as shares of the frame
KINECT_REGISTRATION_BORDER = (6 / 640, 34.5 / 640, 11.5 / 480, 8.5 / 480)


def border_mask(hw: tuple[int, int], border: tuple[float, float, float, float]) -> np.ndarray:
    """[H,W] bool: the bands of ``border`` = shares (left, right, top, bottom) of the width and
    height, each rounded to whole pixels."""
    h, w = hw
    left, right, top, bottom = (int(round(share * size)) for share, size in zip(border, (w, w, h, h)))
    rows, cols = np.arange(h)[:, None], np.arange(w)[None, :]
    return (cols < left) | (cols >= w - right) | (rows < top) | (rows >= h - bottom)


def sensor_depth(depth: np.ndarray, incidence: np.ndarray, rng: np.random.Generator,
                 config: SensorConfig, fx: float | None = None) -> np.ndarray:
    """Exact z-depth [H,W] (0 = no surface) -> sensor depth float32 [H,W] (0 = no reading).

    incidence: |cos| between each pixel's ray and the surface normal [H,W]; fx: the focal
    length in pixels (needed for the projector shadow, ``config.projector_baseline_m`` > 0).
    """
    import cv2

    valid = depth > 0
    out = depth.astype(np.float64).copy()
    if config.depth_noise > 0:
        sigma = config.depth_noise * (0.0012 + 0.0019 * (out - 0.4) ** 2)
        out = out + rng.normal(0.0, 1.0, out.shape) * sigma
    if config.grazing_angle_deg < 90:
        valid &= incidence >= math.cos(math.radians(config.grazing_angle_deg))
    if config.edge_dropout > 0:
        jump = np.zeros_like(valid)
        diff_x = np.abs(np.diff(depth, axis=1)) > 0.05 * np.minimum(depth[:, 1:], depth[:, :-1]) + 0.02
        diff_y = np.abs(np.diff(depth, axis=0)) > 0.05 * np.minimum(depth[1:], depth[:-1]) + 0.02
        jump[:, 1:] |= diff_x
        jump[:, :-1] |= diff_x
        jump[1:] |= diff_y
        jump[:-1] |= diff_y
        valid &= ~(jump & (rng.random(depth.shape) < config.edge_dropout))
    if config.dropout > 0:
        h, w = depth.shape
        coarse = rng.random((max(1, h // 12), max(1, w // 12))).astype(np.float32)
        field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        kth = int(config.dropout * (field.size - 1))
        valid &= field > np.partition(field.ravel(), kth)[kth]
    if config.projector_baseline_m > 0:
        if fx is None:
            raise ValueError("sensor_depth: the projector shadow needs fx (the focal length in pixels)")
        valid &= ~projector_shadow(depth, fx, config.projector_baseline_m)
    if config.registration_border is not None:
        valid &= ~border_mask(depth.shape, config.registration_border)
    if config.depth_range is not None:
        valid &= (out >= config.depth_range[0]) & (out <= config.depth_range[1])
    valid &= out > 0
    out = np.where(valid, out, 0.0)
    if config.quantize_depth:
        return quantize_mm(out)
    return out.astype(np.float32)


def perturb_poses(poses: np.ndarray, rng: np.random.Generator, config: SensorConfig) -> np.ndarray:
    """Written poses [N,4,4]: drift (random walk along the sequence) + per-frame error, both
    applied about the camera centre."""
    num = poses.shape[0]
    drift_t = np.cumsum(rng.normal(0.0, config.pose_drift_m, (num, 3)), axis=0)
    drift_r = np.cumsum(rng.normal(0.0, math.radians(config.pose_drift_deg), (num, 3)), axis=0)
    noise_t = rng.normal(0.0, config.pose_noise_m, (num, 3))
    noise_r = rng.normal(0.0, math.radians(config.pose_noise_deg), (num, 3))
    out = poses.copy()
    out[:, :3, :3] = axis_angle_to_matrix(drift_r + noise_r) @ poses[:, :3, :3]
    out[:, :3, 3] = poses[:, :3, 3] + drift_t + noise_t
    return out

"""Frame statistics that tell rendered views from real ones, measured the same way on both.

Pure functions of one RGB-D frame (numpy): the benchmark ``benchmarks/realism.py`` applies them
to the synthetic benchmark and to real captures, and the renderer's realism switches are judged
by the gap they close (docs/synthetic.md, "Realism").

- ``depth_hole_fraction``: pixels without a depth reading (0 or non-finite).
- ``depth_noise_by_range``: the axial noise of depth against range. The estimator is the
  second difference along rows, r = d(u) - (d(u-1) + d(u+1)) / 2, on smooth runs (three valid
  readings, |r| under ``max_jump``, which leaves depth edges out); on a plane seen with
  independent noise of std s per pixel, rms(r) = s * sqrt(3/2), so s = rms(r) / sqrt(3/2). An
  rms, not a median: real sensors quantise depth in steps (Kinect's disparity), and a median
  of such residuals is 0 on every flat run between steps.
- ``rms_contrast``: std of luminance (Rec. 601 weights) over 255.
- ``mean_saturation``: mean HSV saturation, (max - min) / max per pixel (0 for black).
- ``edge_density``: the fraction of pixels on Canny edges (OpenCV, thresholds 50/150 on 8-bit
  luminance), at the size the frame is given in (compare frames at one size).
- ``sharpness``: variance of the 3x3 Laplacian of luminance (lower = blurrier).
"""

from __future__ import annotations

import numpy as np

RANGE_BINS = (0.5, 1.0, 2.0, 3.0, 5.0)  # metres: bins [0.5,1), [1,2), [2,3), [3,5)
_LUMA = np.array([0.299, 0.587, 0.114])


def _luminance(rgb: np.ndarray) -> np.ndarray:
    """rgb: [H,W,3] uint8 -> float64 [H,W] in 0..255."""
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise ValueError(f"rgb: expected [H,W,3], got {list(rgb.shape)}")
    return rgb.astype(np.float64) @ _LUMA


def depth_hole_fraction(depth: np.ndarray) -> float:
    """depth: [H,W] metres (0 or non-finite = no reading) -> share of pixels without one."""
    return float((~(np.isfinite(depth) & (depth > 0))).mean())


def depth_noise_by_range(depth: np.ndarray, bins: tuple[float, ...] = RANGE_BINS, max_jump: float = 0.04,
                         min_samples: int = 200) -> dict[str, float]:
    """depth: [H,W] metres. Returns {"a-b": noise std in metres} for each range bin [a, b) with
    at least ``min_samples`` smooth samples (see the module docstring), NaN otherwise."""
    d = np.where(np.isfinite(depth), depth, 0.0).astype(np.float64)
    left, centre, right = d[:, :-2], d[:, 1:-1], d[:, 2:]
    residual = centre - 0.5 * (left + right)
    smooth = (left > 0) & (centre > 0) & (right > 0) & (np.abs(residual) < max_jump)
    out = {}
    for low, high in zip(bins[:-1], bins[1:]):
        chosen = residual[smooth & (centre >= low) & (centre < high)]
        key = f"{low:g}-{high:g}"
        if chosen.size < min_samples:
            out[key] = float("nan")
            continue
        out[key] = float(np.sqrt(np.mean(chosen ** 2) / 1.5))
    return out


def rms_contrast(rgb: np.ndarray) -> float:
    """rgb: [H,W,3] uint8 -> std of luminance / 255."""
    return float(_luminance(rgb).std() / 255.0)


def mean_saturation(rgb: np.ndarray) -> float:
    """rgb: [H,W,3] uint8 -> mean HSV saturation in [0, 1]."""
    value = rgb.max(axis=-1).astype(np.float64)
    spread = value - rgb.min(axis=-1)
    return float(np.divide(spread, value, out=np.zeros_like(value), where=value > 0).mean())


def edge_density(rgb: np.ndarray, low: int = 50, high: int = 150) -> float:
    """rgb: [H,W,3] uint8 -> share of pixels on Canny edges of the 8-bit luminance."""
    import cv2

    luma = np.clip(np.rint(_luminance(rgb)), 0, 255).astype(np.uint8)
    return float((cv2.Canny(luma, low, high) > 0).mean())


def sharpness(rgb: np.ndarray) -> float:
    """rgb: [H,W,3] uint8 -> variance of the 3x3 Laplacian (4-neighbour) of luminance."""
    luma = _luminance(rgb)
    laplacian = (luma[:-2, 1:-1] + luma[2:, 1:-1] + luma[1:-1, :-2] + luma[1:-1, 2:] - 4 * luma[1:-1, 1:-1])
    return float(laplacian.var())


def frame_statistics(rgb: np.ndarray, depth: np.ndarray) -> dict[str, float]:
    """Every statistic above for one frame: rgb [H,W,3] uint8, depth [H',W'] metres."""
    stats = {"depth_holes": depth_hole_fraction(depth), "rms_contrast": rms_contrast(rgb),
             "saturation": mean_saturation(rgb), "edge_density": edge_density(rgb), "sharpness": sharpness(rgb)}
    stats.update({f"depth_noise_{key}m": value for key, value in depth_noise_by_range(depth).items()})
    return stats

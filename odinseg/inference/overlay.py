"""Instances drawn on colour frames: tinted masks, outlines, a caption on each instance and a
legend strip, in the colours of :mod:`odinseg.inference.palette`."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from odinseg.inference.palette import instance_colors

# Frames narrower than this are upscaled (nearest for masks) so captions stay readable.
MIN_OVERLAY_WIDTH = 480
LEGEND_WIDTH = 220
MASK_ALPHA = 0.5


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """image: [H,W,3] uint8 RGB or [H,W] uint8/uint16 -> PNG file."""
    path = Path(path)
    if image.ndim == 3:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), image):
        raise OSError(f"{path}: could not write PNG")
    return path


def _text(canvas: np.ndarray, text: str, origin: tuple[int, int], scale: float,
          color=(255, 255, 255)) -> None:
    """White text with a dark outline, readable on any background."""
    thickness = max(1, round(scale * 2))
    cv2.putText(canvas, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thickness + 2,
                cv2.LINE_AA)
    cv2.putText(canvas, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, color, thickness, cv2.LINE_AA)


def draw_instances(image: np.ndarray, instance_map: np.ndarray, captions: list[str], *,
                   num_instances: int | None = None) -> np.ndarray:
    """Draw instances on a colour frame.

    image: [H,W,3] uint8 RGB; instance_map: [H,W] int, index k of the instance at each pixel
    (-1 = none); captions: [K] text per instance (drawn as "<k+1> <caption>").
    Returns [H',W'+LEGEND_WIDTH,3] uint8 (upscaled to at least MIN_OVERLAY_WIDTH wide).
    """
    if image.shape[:2] != instance_map.shape:
        raise ValueError(f"overlay: image {image.shape[:2]} and instance map {instance_map.shape} differ")
    num_instances = len(captions) if num_instances is None else num_instances
    colors = instance_colors(num_instances)
    factor = max(1, math.ceil(MIN_OVERLAY_WIDTH / image.shape[1]))
    if factor > 1:
        size = (image.shape[1] * factor, image.shape[0] * factor)
        image = cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)
        instance_map = cv2.resize(instance_map.astype(np.int32), size, interpolation=cv2.INTER_NEAREST)
    height, width = instance_map.shape
    canvas = image.astype(np.float32)
    present = [int(k) for k in np.unique(instance_map) if k >= 0]
    inside = instance_map >= 0
    tint = colors[np.clip(instance_map, 0, None)].astype(np.float32) if num_instances else canvas
    canvas[inside] = (1 - MASK_ALPHA) * canvas[inside] + MASK_ALPHA * tint[inside]
    canvas = canvas.round().astype(np.uint8)
    scale = max(0.4, width / 1200)
    line = max(1, round(width / 400))
    for k in present:
        mask = (instance_map == k).astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(canvas, contours, -1, tuple(int(c) for c in colors[k]), line, cv2.LINE_AA)
        # caption at the mask's most interior pixel
        distance = cv2.distanceTransform(np.pad(mask, 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
        row, col = np.unravel_index(int(distance.argmax()), distance.shape)
        text = f"{k + 1} {captions[k]}"
        (text_w, text_h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        x = int(np.clip(col - text_w // 2, 0, max(0, width - text_w)))
        y = int(np.clip(row + text_h // 2, text_h, height - 2))
        _text(canvas, text, (x, y), scale)
    legend = np.full((height, LEGEND_WIDTH, 3), 32, dtype=np.uint8)
    row_h = 22
    _text(legend, f"{len(present)} instances", (8, 18), 0.5)
    rows = max(1, (height - 30) // row_h)
    shown = present if len(present) <= rows else present[:rows - 1]
    for i, k in enumerate(shown):
        top = 28 + i * row_h
        cv2.rectangle(legend, (8, top), (26, top + 16), tuple(int(c) for c in colors[k]), -1)
        _text(legend, f"{k + 1} {captions[k]}"[:26], (32, top + 13), 0.45)
    if len(shown) < len(present):
        _text(legend, f"+{len(present) - len(shown)} more", (32, 28 + len(shown) * row_h + 13), 0.45)
    return np.concatenate([canvas, legend], axis=1)

"""Colours shared by every output (point clouds, overlays, the viewer), so that instance 3 and
class "chair" look the same in all of them.

Classes use ScanNet's NYU40 palette (the colours of the ScanNet benchmark visualisations);
ids outside NYU40 (ScanNet200) get a stable colour derived from the id. Instances use a
fixed sequence of well-separated saturated colours.
"""

from __future__ import annotations

import colorsys
import functools

import numpy as np

# Points that belong to no instance / unlabelled points.
UNASSIGNED_COLOR = (170, 170, 170)

# ScanNet's NYU40 palette, index = NYU40 id (0 = unlabelled), from the benchmark scripts.
NYU40_COLORS: tuple[tuple[int, int, int], ...] = (
    (0, 0, 0), (174, 199, 232), (152, 223, 138), (31, 119, 180), (255, 187, 120),
    (188, 189, 34), (140, 86, 75), (255, 152, 150), (214, 39, 40), (197, 176, 213),
    (148, 103, 189), (196, 156, 148), (23, 190, 207), (178, 76, 76), (247, 182, 210),
    (66, 188, 102), (219, 219, 141), (140, 57, 197), (202, 185, 52), (51, 176, 203),
    (200, 54, 131), (92, 193, 61), (78, 71, 183), (172, 114, 82), (255, 127, 14),
    (91, 163, 138), (153, 98, 156), (140, 153, 101), (158, 218, 229), (100, 125, 154),
    (178, 127, 135), (120, 185, 128), (146, 111, 194), (44, 160, 44), (112, 128, 144),
    (96, 207, 209), (227, 119, 194), (213, 92, 176), (94, 106, 211), (82, 84, 163),
    (100, 85, 144),
)  # fmt: skip

_GOLDEN_ANGLE = 0.381966011250105  # 1 - 1/phi, as a fraction of the hue circle


def _hsv(h: float, s: float, v: float) -> tuple[int, int, int]:
    r, g, b = colorsys.hsv_to_rgb(h % 1.0, s, v)
    return round(r * 255), round(g * 255), round(b * 255)


def _redmean_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A cheap perceptual RGB distance ("redmean"); a, b: [...,3] float."""
    mean_red = (a[..., 0] + b[..., 0]) / 2
    d = a - b
    return np.sqrt((2 + mean_red / 256) * d[..., 0] ** 2 + 4 * d[..., 1] ** 2
                   + (2 + (255 - mean_red) / 256) * d[..., 2] ** 2)


@functools.lru_cache(maxsize=1)
def _instance_table() -> np.ndarray:
    """Saturated colours in greedy farthest-point order, so every prefix is well spread.
    uint8 [1080,3]."""
    candidates = np.asarray([_hsv(h / 120, s, v) for h in range(120) for s in (0.55, 0.75, 0.95)
                             for v in (0.65, 0.8, 0.95)], dtype=np.float64)
    order = [int(np.argmin(_redmean_distance(candidates, np.asarray(_hsv(0.02, 0.95, 0.95)))))]
    nearest = _redmean_distance(candidates, candidates[order[0]])
    for _ in range(len(candidates) - 1):
        pick = int(np.argmax(nearest))
        order.append(pick)
        nearest = np.minimum(nearest, _redmean_distance(candidates, candidates[pick]))
    return candidates[order].astype(np.uint8)


def instance_colors(num: int) -> np.ndarray:
    """Distinct colours for instances 0..num-1: uint8 [num,3], the same for every output.

    A prefix of one fixed farthest-point ordering of saturated colours, so instance k has the
    same colour whatever ``num`` is (the sequence repeats after 1080). None is grey or black.
    """
    table = _instance_table()
    return table[np.arange(num) % len(table)].reshape(num, 3)


def class_color(label_id: int) -> tuple[int, int, int]:
    """The colour of dataset label ``label_id`` (NYU40 palette; a stable hashed hue beyond 40)."""
    label_id = int(label_id)
    if 0 <= label_id < len(NYU40_COLORS):
        return NYU40_COLORS[label_id]
    hue = (label_id * 2654435761 % 2**32) / 2**32  # Knuth multiplicative hash
    return _hsv(hue, 0.55 + 0.35 * ((label_id // 7) % 2), 0.90 - 0.20 * ((label_id // 3) % 2))


def class_colors(label_ids) -> np.ndarray:
    """uint8 [N,3] colours for the label ids [N] (0 = unlabelled -> :data:`UNASSIGNED_COLOR`)."""
    ids = np.asarray(label_ids, dtype=np.int64).reshape(-1)
    unique, inverse = np.unique(ids, return_inverse=True)
    table = np.asarray([UNASSIGNED_COLOR if i == 0 else class_color(i) for i in unique],
                       dtype=np.uint8).reshape(-1, 3)
    return table[inverse.reshape(-1)]


def color_points_by_instance(point_instance: np.ndarray, num_instances: int) -> np.ndarray:
    """point_instance: [M] int (-1 = none) -> uint8 [M,3] instance colours (grey for none)."""
    point_instance = np.asarray(point_instance, dtype=np.int64)
    table = np.concatenate([np.asarray([UNASSIGNED_COLOR], dtype=np.uint8),
                            instance_colors(num_instances)])
    return table[point_instance + 1]


def hex_color(rgb) -> str:
    """(r, g, b) -> '#rrggbb'."""
    r, g, b = (int(c) for c in rgb)
    return f"#{r:02x}{g:02x}{b:02x}"

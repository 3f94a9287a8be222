"""Training augmentations (docs/design.md#training).

Per frame: colour jitter (brightness, contrast, saturation 0.4, hue 0.1, in random order,
p = 0.8; torchvision ColorJitter semantics); with p = 0.5 a resize by a random scale in
0.1-2.0 of the crop size (detectron2 ResizeScale), then always a crop / pad to S x S (image
pad 128, depth and labels pad 0), with K resized and its principal point shifted by the crop.
Per 3D sample: centre on the mesh, random shift, rotation about the centroid (z in +-pi, x and
y in +-pi/24), scale, applied as one transform to poses, depth and target points together
(:meth:`Scene.transformed`). The scale is uniform, U(0.9, 1.1) (ours: the official per-axis
scale would make the camera poses non-rigid). Training targets are restricted to the mesh
vertices within ``target_radius`` of the sampled views' stride-4 points.

Every function draws from an explicit ``numpy.random.Generator`` (the sample's own stream).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from odinseg.data.scene import Scene, resize_image, resize_intrinsics
from odinseg.geometry import unproject

GRAY_WEIGHTS = (0.2989, 0.587, 0.114)  # ITU-R 601 luma, as torchvision


@dataclass
class AugmentConfig:
    """Augmentation switches and ranges (defaults: the paper's)."""

    color_jitter: tuple[float, float, float, float] = (0.4, 0.4, 0.4, 0.1)  # b, c, s, hue
    color_jitter_prob: float = 0.8
    scale_jitter_prob: float = 0.5
    scale_range: tuple[float, float] = (0.1, 2.0)
    crop_size: int = 256  # S; 0 keeps the frames' size (no scale jitter, crop or pad)
    image_pad_value: int = 128
    augment_3d: bool = True
    rotate_z: float = math.pi  # radians, uniform in +-rotate_z
    rotate_xy: float = math.pi / 24
    scale_3d: tuple[float, float] = (0.9, 1.1)
    target_radius: float = 0.03  # metres; 0 keeps every target point
    target_stride: int = 4


# ----------------------------------------------------------------------------- colour


def rgb_to_hsv(rgb: torch.Tensor) -> torch.Tensor:
    """rgb [3,H,W] in [0,1] -> hsv [3,H,W] (hue in [0,1))."""
    r, g, b = rgb
    maxc, _ = rgb.max(0)
    minc, _ = rgb.min(0)
    value = maxc
    delta = maxc - minc
    saturation = torch.where(maxc > 0, delta / maxc.clamp_min(1e-12), torch.zeros_like(maxc))
    safe = delta.clamp_min(1e-12)
    rc, gc, bc = (maxc - r) / safe, (maxc - g) / safe, (maxc - b) / safe
    hue = torch.where(maxc == r, bc - gc, torch.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    hue = torch.where(delta > 0, (hue / 6.0) % 1.0, torch.zeros_like(hue))
    return torch.stack([hue, saturation, value])


def hsv_to_rgb(hsv: torch.Tensor) -> torch.Tensor:
    """hsv [3,H,W] -> rgb [3,H,W] in [0,1]."""
    hue, saturation, value = hsv
    sector = torch.floor(hue * 6.0)
    frac = hue * 6.0 - sector
    sector = sector.to(torch.int64) % 6
    p = value * (1.0 - saturation)
    q = value * (1.0 - saturation * frac)
    t = value * (1.0 - saturation * (1.0 - frac))
    choices = torch.stack([
        torch.stack([value, q, p, p, t, value]),
        torch.stack([t, value, value, q, p, p]),
        torch.stack([p, p, t, value, value, q]),
    ])  # [3, 6, H, W]
    return torch.gather(choices, 1, sector[None, None].expand(3, 1, -1, -1))[:, 0]


def _blend(image: torch.Tensor, other: torch.Tensor, factor: float) -> torch.Tensor:
    return (factor * image + (1.0 - factor) * other).clamp(0.0, 1.0)


def _gray(image: torch.Tensor) -> torch.Tensor:
    weights = image.new_tensor(GRAY_WEIGHTS).view(3, 1, 1)
    return (image * weights).sum(0, keepdim=True)


def color_jitter(rgb: torch.Tensor, strengths: tuple[float, float, float, float],
                 rng: np.random.Generator) -> torch.Tensor:
    """Random brightness, contrast, saturation and hue changes in random order.

    rgb: [3,H,W] uint8 -> [3,H,W] uint8. Factors: brightness/contrast/saturation uniform in
    [max(0, 1-s), 1+s], hue shift uniform in [-h, h] (fraction of the colour circle).
    """
    brightness, contrast, saturation, hue = strengths
    image = rgb.to(torch.float32) / 255.0
    for op in rng.permutation(4):
        if op == 0 and brightness > 0:
            factor = rng.uniform(max(0.0, 1 - brightness), 1 + brightness)
            image = (image * factor).clamp(0.0, 1.0)
        elif op == 1 and contrast > 0:
            factor = rng.uniform(max(0.0, 1 - contrast), 1 + contrast)
            image = _blend(image, _gray(image).mean(), factor)
        elif op == 2 and saturation > 0:
            factor = rng.uniform(max(0.0, 1 - saturation), 1 + saturation)
            image = _blend(image, _gray(image), factor)
        elif op == 3 and hue > 0:
            shift = rng.uniform(-hue, hue)
            hsv = rgb_to_hsv(image)
            hsv[0] = (hsv[0] + shift) % 1.0
            image = hsv_to_rgb(hsv).clamp(0.0, 1.0)
    return (image * 255.0).round().to(torch.uint8)


# ----------------------------------------------------------------------------- geometry of frames


@dataclass
class FrameTransform:
    """A frame's resize (to ``resized_hw``) then crop at (y0, x0) / pad to ``out_hw``."""

    in_hw: tuple[int, int]
    resized_hw: tuple[int, int]
    offset: tuple[int, int]  # (y0, x0) of the crop in the resized frame
    out_hw: tuple[int, int]

    def intrinsics(self, K: np.ndarray) -> np.ndarray:
        """K [3,3] of the input frame -> K of the output frame."""
        K = resize_intrinsics(K, self.in_hw, self.resized_hw)
        K[0, 2] -= self.offset[1]
        K[1, 2] -= self.offset[0]
        return K

    def apply(self, image: np.ndarray, *, nearest: bool, pad_value: float) -> np.ndarray:
        """image [H,W] or [H,W,C] -> [S_h,S_w(,C)]."""
        image = resize_image(image, self.resized_hw, nearest=nearest)
        y0, x0 = self.offset
        crop = image[y0:y0 + self.out_hw[0], x0:x0 + self.out_hw[1]]
        out = np.full((*self.out_hw, *image.shape[2:]), pad_value, dtype=image.dtype)
        out[:crop.shape[0], :crop.shape[1]] = crop
        return out


def sample_frame_transform(in_hw: tuple[int, int], config: AugmentConfig,
                           rng: np.random.Generator) -> FrameTransform:
    """Scale jitter (p = scale_jitter_prob) then a random crop / bottom-right pad to S x S."""
    height, width = in_hw
    size = config.crop_size
    if size <= 0:
        return FrameTransform(in_hw, in_hw, (0, 0), in_hw)
    resized = (height, width)
    if rng.random() < config.scale_jitter_prob:
        scale = rng.uniform(*config.scale_range)
        factor = min(size * scale / height, size * scale / width)
        resized = (max(1, int(round(height * factor))), max(1, int(round(width * factor))))
    y0 = int(round(rng.random() * max(0, resized[0] - size)))
    x0 = int(round(rng.random() * max(0, resized[1] - size)))
    return FrameTransform(in_hw, resized, (y0, x0), (size, size))


def augment_frame(rgb: torch.Tensor, config: AugmentConfig,
                  rng: np.random.Generator) -> tuple[np.ndarray, FrameTransform]:
    """One frame's colour jitter and scale / crop / pad: rgb [3,H,W] uint8 -> ([S,S,3] uint8,
    the transform, for the frame's depth, labels and K)."""
    if rng.random() < config.color_jitter_prob:
        rgb = color_jitter(rgb, config.color_jitter, rng)
    transform = sample_frame_transform(tuple(rgb.shape[1:]), config, rng)
    return transform.apply(rgb.permute(1, 2, 0).numpy(), nearest=False, pad_value=config.image_pad_value), transform


def augment_views(scene: Scene, config: AugmentConfig, rng: np.random.Generator) -> Scene:
    """Colour jitter and scale / crop / pad of every view (K adjusted); points untouched."""
    rgb, depth, intrinsics = [], [], []
    labels: dict[str, list[np.ndarray]] = {name: [] for name in ("semantic", "instance")
                                           if getattr(scene, name) is not None}
    for v in range(scene.num_views):
        frame_rgb, transform = augment_frame(scene.rgb[v], config, rng)
        rgb.append(frame_rgb)
        depth.append(transform.apply(scene.depth[v].numpy(), nearest=True, pad_value=0.0))
        intrinsics.append(transform.intrinsics(scene.intrinsics[v].numpy()))
        for name, stack in labels.items():
            stack.append(transform.apply(getattr(scene, name)[v].numpy(), nearest=True, pad_value=0))
    return dataclasses.replace(
        scene,
        rgb=torch.from_numpy(np.stack(rgb)).permute(0, 3, 1, 2).contiguous(),
        depth=torch.from_numpy(np.stack(depth)),
        intrinsics=torch.from_numpy(np.stack(intrinsics).astype(np.float32)),
        **{name: torch.from_numpy(np.stack(stack)) for name, stack in labels.items()},
    )


def augment_image(rgb: torch.Tensor, masks: torch.Tensor, config: AugmentConfig,
                  rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The per-frame augmentations of :func:`augment_views` for an image with instance masks
    (2D datasets without depth). rgb: [3,H,W] uint8, masks: [K,H,W] bool -> (rgb [3,S,S],
    masks [K',S,S], kept [K] bool): masks cropped away entirely are dropped."""
    image, transform = augment_frame(rgb, config, rng)
    out_masks = np.stack([transform.apply(m.numpy().astype(np.uint8), nearest=True, pad_value=0) for m in masks]) \
        if len(masks) else np.zeros((0, *transform.out_hw), dtype=np.uint8)
    out_masks = torch.from_numpy(out_masks).bool()
    kept = out_masks.flatten(1).any(1)
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).contiguous(), out_masks[kept], kept


# ----------------------------------------------------------------------------- 3D


def rotation_matrix(angles: tuple[float, float, float]) -> np.ndarray:
    """R = Rz(az) @ Ry(ay) @ Rx(ax) [3,3] for angles (ax, ay, az) in radians."""
    ax, ay, az = angles
    cx, sx, cy, sy, cz, sz = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay), math.cos(az), math.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def sample_scene_transform(points: torch.Tensor, config: AugmentConfig,
                           rng: np.random.Generator) -> np.ndarray:
    """The 3D augmentation as one matrix T [4,4] = [s R | t] (float64).

    Centre the mesh on its mean m, shift by n ~ U(min, max) / 2 of the centred extent per
    axis, rotate about the new centroid n, scale by s: p -> s (R (p - m) + n).
    """
    xyz = points.to(torch.float64).numpy()
    mean = xyz.mean(0)
    centred = xyz - mean
    shift = rng.uniform(centred.min(0), centred.max(0)) / 2.0
    angles = (rng.uniform(-config.rotate_xy, config.rotate_xy), rng.uniform(-config.rotate_xy, config.rotate_xy),
              rng.uniform(-config.rotate_z, config.rotate_z))
    rotation = rotation_matrix(angles)
    scale = rng.uniform(*config.scale_3d)
    T = np.eye(4)
    T[:3, :3] = scale * rotation
    T[:3, 3] = scale * (shift - rotation @ mean)
    return T


def select_points(scene: Scene, keep: torch.Tensor) -> Scene:
    """The scene with only target points ``keep`` (bool [M] or indices) and their fields."""
    fields = ("points", "colors", "normals", "segments", "semantic_points", "instance_points")
    changes = {name: getattr(scene, name)[keep] for name in fields if getattr(scene, name) is not None}
    return dataclasses.replace(scene, **changes)


def restrict_targets(scene: Scene, radius: float, stride: int = 4) -> Scene:
    """Keep the target points within ``radius`` of a valid stride-``stride`` sensor point.

    A scene whose views see none of its points keeps all of them (no empty target set).
    """
    if scene.points is None or radius <= 0:
        return scene
    from scipy.spatial import cKDTree

    xyz, valid = unproject(scene.depth, scene.intrinsics, scene.cam_to_world, stride=stride)
    sensor = xyz[valid].to(torch.float64).numpy()  # [N,3]
    if sensor.shape[0] == 0:
        return scene
    # exact nearest-neighbour distance, searched only up to the radius (scipy's k-d tree)
    distances, _ = cKDTree(sensor).query(scene.points.to(torch.float64).numpy(), k=1,
                                         distance_upper_bound=radius * (1 + 1e-9))
    keep = torch.from_numpy(distances <= radius)
    if not bool(keep.any()):
        return scene
    return select_points(scene, keep)


def augment_scene(scene: Scene, config: AugmentConfig, rng: np.random.Generator) -> Scene:
    """Frame augmentations, target restriction, then the 3D transform (docs/design.md#training)."""
    scene = augment_views(scene, config, rng)
    scene = restrict_targets(scene, config.target_radius, config.target_stride)
    if config.augment_3d and scene.points is not None:
        scene = scene.transformed(torch.from_numpy(sample_scene_transform(scene.points, config, rng)))
    return scene

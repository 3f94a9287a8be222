"""Materials of the synthetic benchmark: procedural textures and Lambertian shading.

A material is a base colour plus a procedural pattern evaluated in the primitive's own frame
(so every view and the target point cloud see the same texture). Classes draw their
materials from shared families with class-dependent weights: the distributions overlap, so
colour alone does not give the class. Colours are linear RGB in [0, 1].
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field

import numpy as np

PATTERNS = ("plain", "stripes", "checker", "noise", "wood")
FAMILIES = ("wood", "fabric", "metal", "white", "painted", "dark", "pattern", "ceramic", "glass")


@dataclass
class Material:
    """A procedural surface. ``scale``: stripe period / checker cell / wood grain period (m);
    ``axis``: the primitive-local axis stripes and grain run across; ``waves [K,3]`` (1/m) and
    ``phases [K]``: the noise field; ``emission``: self-lit fraction (window glass)."""

    pattern: str
    color: np.ndarray
    color2: np.ndarray
    scale: float = 0.1
    axis: int = 0
    amplitude: float = 0.0
    waves: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    phases: np.ndarray = field(default_factory=lambda: np.zeros(0))
    emission: float = 0.0

    def jittered(self, rng: np.random.Generator, amount: float) -> Material:
        """The same material with both colours scaled by one random brightness factor and a
        small tint (instances of one furniture model differ in wear and dye lot)."""
        gain = np.clip(1.0 + amount * rng.uniform(-1.0, 1.0) + rng.normal(0.0, amount / 3, 3),
                       0.3, 1.7)
        return Material(self.pattern, np.clip(self.color * gain, 0, 1),
                        np.clip(self.color2 * gain, 0, 1), self.scale, self.axis, self.amplitude,
                        self.waves, self.phases, self.emission)


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1))))


def _noise_waves(rng: np.random.Generator, low: float, high: float, count: int = 4
                 ) -> tuple[np.ndarray, np.ndarray]:
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    waves = directions * rng.uniform(low, high, size=(count, 1)) * 2 * np.pi
    return waves, rng.uniform(0, 2 * np.pi, size=count)


def family_material(rng: np.random.Generator, family: str) -> Material:
    """A random material of one family (see :data:`FAMILIES`)."""
    if family == "wood":
        c0 = _hsv(rng.uniform(0.04, 0.11), rng.uniform(0.35, 0.75), rng.uniform(0.22, 0.75))
        return Material("wood", c0, c0 * rng.uniform(0.55, 0.85), scale=rng.uniform(0.015, 0.08),
                        axis=int(rng.integers(0, 2)), phases=rng.uniform(0, 6.3, 1))
    if family == "fabric":
        c0 = _hsv(rng.uniform(0, 1), rng.uniform(0.1, 0.65), rng.uniform(0.12, 0.8))
        waves, phases = _noise_waves(rng, 4.0, 30.0)
        if rng.random() < 0.3:
            return Material("stripes", c0, c0 * rng.uniform(0.6, 0.9), scale=rng.uniform(0.01, 0.05),
                            axis=int(rng.integers(0, 3)))
        return Material("noise", c0, c0, amplitude=rng.uniform(0.06, 0.2), waves=waves, phases=phases)
    if family == "metal":
        v = rng.uniform(0.3, 0.8)
        c0 = np.clip(np.array([v, v, v * rng.uniform(1.0, 1.12)]), 0, 1)
        waves, phases = _noise_waves(rng, 2.0, 12.0)
        return Material("noise", c0, c0, amplitude=rng.uniform(0.0, 0.06), waves=waves, phases=phases)
    if family == "white":
        c0 = _hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.08), rng.uniform(0.72, 0.93))
        return Material("plain", c0, c0)
    if family == "ceramic":
        c0 = _hsv(rng.uniform(0.5, 0.7), rng.uniform(0.0, 0.12), rng.uniform(0.78, 0.95))
        return Material("plain", c0, c0)
    if family == "painted":
        c0 = _hsv(rng.uniform(0, 1), rng.uniform(0.15, 0.7), rng.uniform(0.35, 0.9))
        waves, phases = _noise_waves(rng, 1.0, 8.0)
        return Material("noise", c0, c0, amplitude=rng.uniform(0.0, 0.05), waves=waves, phases=phases)
    if family == "dark":
        c0 = _hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.4), rng.uniform(0.03, 0.16))
        return Material("plain", c0, c0)
    if family == "pattern":
        c0 = _hsv(rng.uniform(0, 1), rng.uniform(0.2, 0.8), rng.uniform(0.3, 0.9))
        c1 = _hsv(rng.uniform(0, 1), rng.uniform(0.1, 0.8), rng.uniform(0.1, 0.95))
        kind = "checker" if rng.random() < 0.5 else "stripes"
        return Material(kind, c0, c1, scale=rng.uniform(0.04, 0.3), axis=int(rng.integers(0, 3)))
    if family == "glass":
        c0 = _hsv(rng.uniform(0.52, 0.62), rng.uniform(0.05, 0.35), rng.uniform(0.7, 0.98))
        waves, phases = _noise_waves(rng, 0.5, 3.0)
        return Material("noise", c0, c0, amplitude=rng.uniform(0.05, 0.15), waves=waves,
                        phases=phases, emission=rng.uniform(0.5, 0.9))
    raise ValueError(f"unknown material family {family!r}")


# Family weights per material slot: class tendencies with overlapping support.
FAMILY_WEIGHTS: dict[str, dict[str, float]] = {
    "wall": {"painted": 0.45, "white": 0.4, "pattern": 0.1, "fabric": 0.05},
    "floor": {"wood": 0.45, "pattern": 0.2, "fabric": 0.2, "dark": 0.08, "painted": 0.07},
    "ceiling": {"white": 0.9, "painted": 0.1},
    "chair": {"wood": 0.22, "fabric": 0.3, "dark": 0.18, "metal": 0.1, "painted": 0.12, "white": 0.08},
    "table": {"wood": 0.4, "white": 0.2, "dark": 0.12, "metal": 0.1, "painted": 0.12, "pattern": 0.06},
    "desk": {"wood": 0.38, "white": 0.24, "dark": 0.14, "metal": 0.1, "painted": 0.14},
    "bed": {"wood": 0.45, "white": 0.2, "dark": 0.15, "metal": 0.1, "fabric": 0.1},
    "bedding": {"fabric": 0.4, "white": 0.3, "pattern": 0.25, "painted": 0.05},
    "sofa": {"fabric": 0.55, "dark": 0.15, "painted": 0.15, "pattern": 0.1, "white": 0.05},
    "cabinet": {"wood": 0.38, "white": 0.28, "painted": 0.16, "dark": 0.1, "metal": 0.08},
    "bookshelf": {"wood": 0.5, "white": 0.2, "dark": 0.18, "metal": 0.07, "painted": 0.05},
    "refrigerator": {"white": 0.42, "metal": 0.35, "dark": 0.13, "painted": 0.1},
    "toilet": {"ceramic": 0.75, "white": 0.15, "painted": 0.05, "dark": 0.05},
    "sink": {"ceramic": 0.55, "metal": 0.3, "white": 0.1, "dark": 0.05},
    "bathtub": {"ceramic": 0.7, "white": 0.15, "painted": 0.1, "metal": 0.05},
    "counter": {"pattern": 0.2, "white": 0.22, "wood": 0.2, "dark": 0.2, "metal": 0.1, "fabric": 0.08},
    "otherfurniture": {"wood": 0.25, "fabric": 0.15, "metal": 0.15, "white": 0.15,
                       "painted": 0.15, "dark": 0.15},
    "door": {"wood": 0.42, "white": 0.33, "painted": 0.17, "dark": 0.08},
    "window": {"white": 0.5, "wood": 0.18, "metal": 0.2, "dark": 0.12},
    "glass": {"glass": 1.0},
    "frame": {"dark": 0.35, "wood": 0.3, "metal": 0.2, "white": 0.15},
    "canvas": {"pattern": 0.45, "painted": 0.25, "fabric": 0.2, "wood": 0.1},
    "curtain": {"fabric": 0.5, "pattern": 0.22, "painted": 0.16, "white": 0.12},
    "shower curtain": {"white": 0.32, "pattern": 0.33, "fabric": 0.15, "painted": 0.15, "ceramic": 0.05},
    "handle": {"metal": 0.6, "dark": 0.3, "white": 0.1},
    "clutter": {"painted": 0.3, "pattern": 0.25, "fabric": 0.15, "white": 0.1, "dark": 0.1, "wood": 0.1},
}


def slot_material(rng: np.random.Generator, slot: str) -> Material:
    """A random material for a slot of :data:`FAMILY_WEIGHTS`."""
    weights = FAMILY_WEIGHTS[slot]
    names = list(weights)
    p = np.array([weights[n] for n in names])
    return family_material(rng, names[int(rng.choice(len(names), p=p / p.sum()))])


def albedo(material: Material, local: np.ndarray) -> np.ndarray:
    """Surface colour [N,3] of ``material`` at primitive-local points ``local [N,3]``."""
    c0, c1 = material.color[None], material.color2[None]
    if material.pattern == "plain" or local.shape[0] == 0:
        return np.repeat(c0, local.shape[0], axis=0)
    if material.pattern == "stripes":
        band = np.floor(local[:, material.axis] / material.scale) % 2 == 1
        return np.where(band[:, None], c1, c0)
    if material.pattern == "checker":
        cells = np.floor(local / material.scale).sum(axis=1) % 2 == 1
        return np.where(cells[:, None], c1, c0)
    if material.pattern == "noise":
        # elementwise rather than a BLAS product, whose rounding may depend on threading
        phase = (local[:, 0:1] * material.waves[:, 0] + local[:, 1:2] * material.waves[:, 1]
                 + local[:, 2:3] * material.waves[:, 2])
        field_ = np.sin(phase + material.phases).mean(axis=1)
        return np.clip(c0 * (1.0 + material.amplitude * field_[:, None]), 0, 1)
    if material.pattern == "wood":
        across = local[:, material.axis]
        along = local[:, 1 - material.axis] + local[:, 2]
        warp = 0.35 * material.scale * np.sin(along * 9.0 + material.phases[0])
        grain = (0.5 + 0.5 * np.sin(2 * np.pi * (across + warp) / material.scale)) ** 3
        return c0 + (c1 - c0) * grain[:, None]
    raise ValueError(f"unknown pattern {material.pattern!r}")


def shade(albedo_: np.ndarray, points: np.ndarray, normals: np.ndarray, light: np.ndarray,
          ambient: float, emission: np.ndarray | float = 0.0) -> np.ndarray:
    """Lambertian radiance [N,3]: albedo * (ambient + (1 - ambient) * cos / falloff), blended
    with the self-lit albedo by ``emission`` [N] (0 = plain diffuse)."""
    to_light = light[None] - points
    distance = np.linalg.norm(to_light, axis=1)
    cosine = np.einsum("ij,ij->i", normals, to_light) / np.maximum(distance, 1e-9)
    lit = ambient + (1.0 - ambient) * np.maximum(cosine, 0.0) / (1.0 + 0.03 * distance**2)
    emission = np.broadcast_to(np.asarray(emission, dtype=np.float64), lit.shape)
    factor = (1.0 - emission) * lit + emission
    return albedo_ * factor[:, None]


def tone_map(radiance: np.ndarray) -> np.ndarray:
    """Linear radiance -> display value in [0, 1] (gamma 2.2)."""
    return np.clip(radiance, 0.0, 1.0) ** radiance.dtype.type(1.0 / 2.2)

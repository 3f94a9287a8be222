"""Depth-edge pixels against analytic geometry: a box edge in front of a wall with one row of
mixed ("flying") readings between them, a slanted plane up to the incidence limit, noise."""

from __future__ import annotations

import math

import numpy as np
import torch

from odinseg.geometry.depth_edges import depth_edge_pixels


def _intrinsics(width: int, height: int) -> torch.Tensor:
    fx = 577.0 * width / 640
    return torch.tensor([[[fx, 0, (width - 1) / 2], [0, fx, (height - 1) / 2], [0, 0, 1]]], dtype=torch.float64)


def test_flying_pixels_between_two_surfaces_are_edges():
    height, width = 480, 640
    depth = torch.full((1, height, width), 3.0, dtype=torch.float64)  # a wall at 3 m
    depth[:, :, :300] = 1.0  # a box face at 1 m on the left
    depth[:, :, 300] = torch.linspace(1.2, 2.8, height)  # mixed readings on neither surface
    depth[:, 100:110, 400:410] = 0.0  # a hole: no reading is never an edge, nor a jump
    edges = depth_edge_pixels(depth, _intrinsics(width, height))
    expected = torch.zeros_like(edges)
    expected[:, :, 299:302] = True  # the box's last column, the mixed column, the wall's first
    assert torch.equal(edges, expected)


def test_a_slanted_plane_is_an_edge_only_beyond_the_incidence_limit():
    """Rows of a floor seen at incidence theta: consecutive pixel depths differ by about
    d * tan(theta) / fx; at 80 pixels across (fx 72) the limit 80 degrees separates 75 from 85
    (at 640 across the 3 % noise floor is the larger bound)."""
    height, width = 60, 80
    K = _intrinsics(width, height)
    fx = float(K[0, 0, 0])
    for theta, is_edge in ((75.0, False), (85.0, True)):
        step = math.tan(math.radians(theta)) / fx  # relative depth step per pixel
        depth = (2.0 * (1 + step) ** torch.arange(width, dtype=torch.float64)).expand(1, height, width)
        edges = depth_edge_pixels(depth, K, max_incidence_deg=80.0)
        assert bool(edges.all()) is is_edge


def test_sensor_noise_is_not_an_edge():
    rng = np.random.default_rng(0)
    height, width = 480, 640
    noisy = 3.0 + rng.normal(0, 0.0145, (1, height, width))  # Kinect-like sigma at 3 m
    edges = depth_edge_pixels(torch.from_numpy(noisy), _intrinsics(width, height))
    assert float(edges.double().mean()) < 1e-3

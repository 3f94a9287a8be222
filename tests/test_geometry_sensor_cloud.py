"""Target points without a mesh: the chunked sensor cloud against the all-at-once reference,
analytic geometry (views inside a box room), normals, and the pixel -> point map."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from odinseg.errors import InputError
from odinseg.geometry import knn_brute_force
from odinseg.geometry.normals import estimate_normals, pixel_normals
from odinseg.geometry.sensor_cloud import (
    pixel_to_point,
    sensor_cloud,
    sensor_cloud_reference,
)

ROOM = np.array([[0.0, 0.0, 0.0], [4.0, 3.0, 2.5]])  # an axis-aligned box room (min, max)


def look_at(eye, target) -> np.ndarray:
    """cam_to_world [4,4] (x right, y down, z forward) for a camera at eye looking at target."""
    forward = np.asarray(target, float) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], 1)
    pose[:3, 3] = eye
    return pose


def room_views(num_views: int = 5, hw=(24, 32), seed: int = 0):
    """Depth of the room's inside walls by analytic ray casting; random colours."""
    rng = np.random.default_rng(seed)
    height, width = hw
    K = np.array([[width * 0.9, 0, (width - 1) / 2], [0, width * 0.9, (height - 1) / 2], [0, 0, 1]])
    poses, depths = [], []
    for v in range(num_views):
        angle = 2 * math.pi * v / num_views
        eye = np.array([2.0 + 0.8 * math.cos(angle), 1.5 + 0.6 * math.sin(angle), 1.4])
        pose = look_at(eye, [2.0 + 1.5 * math.cos(angle + 2), 1.5 + math.sin(angle + 2), 0.6])
        u, w = np.meshgrid(np.arange(width), np.arange(height))
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (w - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
        d = rays @ pose[:3, :3].T  # world direction per unit camera depth
        bound = np.where(d > 0, ROOM[1], ROOM[0])
        with np.errstate(divide="ignore"):
            t = np.where(np.abs(d) > 1e-12, (bound - eye) / d, np.inf)
        depths.append(t.min(-1))
        poses.append(pose)
    depth = torch.tensor(np.stack(depths), dtype=torch.float32)
    depth[0, :3, :5] = 0  # some missing readings
    rgb = torch.from_numpy(rng.integers(0, 256, (num_views, 3, height, width), dtype=np.uint8))
    intrinsics = torch.tensor(np.repeat(K[None], num_views, 0), dtype=torch.float32)
    return depth, intrinsics, torch.tensor(np.stack(poses), dtype=torch.float32), rgb


@pytest.mark.parametrize("chunk", [1, 2, 5])
def test_chunked_cloud_matches_reference(chunk):
    depth, K, poses, rgb = room_views()
    points, colors, normals = sensor_cloud(depth, K, poses, rgb, views_per_chunk=chunk)
    ref_points, ref_colors, ref_normals = sensor_cloud_reference(depth, K, poses, rgb)
    assert points.shape == ref_points.shape and points.shape[0] > 1000
    torch.testing.assert_close(points, ref_points, atol=1e-6, rtol=0)
    assert (colors.int() - ref_colors.int()).abs().max() <= 1  # rounding of the same mean
    torch.testing.assert_close(normals, ref_normals, atol=1e-5, rtol=0)


def test_cloud_lies_on_the_walls_in_its_voxels():
    depth, K, poses, rgb = room_views()
    points, _, normals = sensor_cloud(depth, K, poses, rgb)
    p = points.double().numpy()
    keys = np.round(p / 0.02)
    assert np.abs(p / 0.02 - keys).max() <= 0.5 + 1e-6, "a voxel mean left its voxel"
    assert len(np.unique(keys, axis=0)) == len(p), "two target points in one voxel"
    to_face = np.minimum(np.abs(p - ROOM[0]), np.abs(p - ROOM[1])).min(1)
    assert to_face.max() < 0.02
    floor = (p[:, 2] < 1e-4) & (p[:, 0] > 0.1) & (p[:, 0] < 3.9) & (p[:, 1] > 0.1) & (p[:, 1] < 2.9)
    assert floor.sum() > 50
    np.testing.assert_allclose(normals.numpy()[floor], np.tile([0, 0, 1.0], (floor.sum(), 1)), atol=1e-3)


def test_pixel_normals_face_the_camera():
    depth, K, poses, _ = room_views(num_views=1)
    from odinseg.geometry import unproject

    xyz, valid = unproject(depth.double(), K.double(), poses.double())
    n = pixel_normals(xyz, valid, poses.double())
    to_camera = poses[0, :3, 3].double() - xyz
    assert ((n * to_camera).sum(-1)[valid] > 0).all()
    torch.testing.assert_close(n.norm(dim=-1)[valid], torch.ones_like(n[..., 0][valid]))


def test_pixel_to_point_is_the_nearest_target():
    depth, K, poses, rgb = room_views(num_views=3)
    points, _, _ = sensor_cloud(depth, K, poses, rgb)
    pixel = pixel_to_point(depth, K, poses, points, max_distance=0.05)
    assert pixel.shape == depth.shape
    assert (pixel[depth == 0] == -1).all() and (pixel[depth > 0] >= 0).all()
    from odinseg.geometry import unproject

    xyz, valid = unproject(depth, K, poses)
    query = xyz[valid][::7]
    _, index = knn_brute_force(query, points, 1, torch.zeros(len(query), dtype=torch.int64),
                               torch.zeros(len(points), dtype=torch.int64), torch.float32)
    assert pixel.dtype == torch.int32
    torch.testing.assert_close(pixel[valid][::7].long(), index[:, 0])
    far = pixel_to_point(depth, K, poses, points + 10.0, max_distance=0.05)
    assert (far == -1).all()


def test_estimate_normals_plane_and_sphere():
    g = torch.Generator().manual_seed(0)
    plane = torch.rand(400, 3, generator=g)
    plane[:, 2] = 0.3
    n = estimate_normals(plane)
    torch.testing.assert_close(n, torch.tensor([0, 0, 1.0]).expand_as(n), atol=1e-5, rtol=0)
    sphere = torch.nn.functional.normalize(torch.randn(2000, 3, generator=g), dim=-1)
    cosine = (estimate_normals(sphere) * sphere).sum(-1).abs()
    assert cosine.min() > 0.95


def test_no_depth_is_an_input_error():
    depth, K, poses, rgb = room_views(num_views=2)
    with pytest.raises(InputError, match="no valid depth"):
        sensor_cloud(torch.zeros_like(depth), K, poses, rgb)

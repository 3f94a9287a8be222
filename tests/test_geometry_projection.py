"""Unprojection / projection against per-pixel float64 loops and analytic geometry."""

from __future__ import annotations

import math

import pytest
import torch

from odinseg.errors import InputError
from odinseg.geometry import in_image, project, unproject


def rotation(ax: float, ay: float, az: float) -> torch.Tensor:
    cx, sx, cy, sy, cz, sz = (math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay),
                              math.cos(az), math.sin(az))
    rx = torch.tensor([[1, 0, 0], [0, cx, -sx], [0, sx, cx]], dtype=torch.float64)
    ry = torch.tensor([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]], dtype=torch.float64)
    rz = torch.tensor([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]], dtype=torch.float64)
    return rz @ ry @ rx


def cameras(num_views: int, height: int, width: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    k = torch.zeros(num_views, 3, 3, dtype=torch.float64)
    k[:, 0, 0] = 20 + 10 * torch.rand(num_views, generator=g, dtype=torch.float64)
    k[:, 1, 1] = 20 + 10 * torch.rand(num_views, generator=g, dtype=torch.float64)
    k[:, 0, 2] = (width - 1) / 2 + torch.rand(num_views, generator=g, dtype=torch.float64)
    k[:, 1, 2] = (height - 1) / 2 - torch.rand(num_views, generator=g, dtype=torch.float64)
    k[:, 2, 2] = 1
    pose = torch.eye(4, dtype=torch.float64).repeat(num_views, 1, 1)
    for v in range(num_views):
        angles = (torch.rand(3, generator=g, dtype=torch.float64) * 2 - 1).tolist()
        pose[v, :3, :3] = rotation(*angles)
        pose[v, :3, 3] = torch.randn(3, generator=g, dtype=torch.float64)
    depth = 0.5 + 3 * torch.rand(num_views, height, width, generator=g, dtype=torch.float64)
    return depth, k, pose


def loop_unproject(depth, k, pose):
    """Per-pixel reference: x = (u - cx) z / fx, y = (v - cy) z / fy, then the pose."""
    num_views, height, width = depth.shape
    out = torch.zeros(num_views, height, width, 3, dtype=torch.float64)
    for v in range(num_views):
        fx, fy, cx, cy = k[v, 0, 0].item(), k[v, 1, 1].item(), k[v, 0, 2].item(), k[v, 1, 2].item()
        for row in range(height):
            for col in range(width):
                z = depth[v, row, col].item()
                cam = torch.tensor([(col - cx) * z / fx, (row - cy) * z / fy, z, 1.0],
                                   dtype=torch.float64)
                out[v, row, col] = (pose[v] @ cam)[:3]
    return out


def test_unproject_matches_per_pixel_loop():
    depth, k, pose = cameras(2, 5, 7)
    xyz, valid = unproject(depth, k, pose)
    assert xyz.shape == (2, 5, 7, 3) and bool(valid.all())
    torch.testing.assert_close(xyz, loop_unproject(depth, k, pose), rtol=1e-12, atol=1e-12)


def test_principal_point_pixel_lies_on_the_optical_axis():
    # pixel-centre convention: the pixel at integer (cx, cy) looks straight down +z
    k = torch.tensor([[[30.0, 0, 4.0], [0, 30.0, 2.0], [0, 0, 1]]], dtype=torch.float64)
    depth = torch.full((1, 5, 9), 2.0, dtype=torch.float64)
    xyz, _ = unproject(depth, k, torch.eye(4, dtype=torch.float64)[None])
    assert xyz[0, 2, 4].tolist() == [0.0, 0.0, 2.0]
    assert xyz[0, 2, 5].tolist() == pytest.approx([2.0 / 30.0, 0.0, 2.0])


@pytest.mark.parametrize("stride", [1, 2, 3, 4])
def test_stride_samples_top_left_pixel_of_each_cell(stride):
    depth, k, pose = cameras(2, 10, 13, seed=stride)
    full, _ = unproject(depth, k, pose)
    xyz, valid = unproject(depth, k, pose, stride=stride)
    assert xyz.shape[1:3] == (math.ceil(10 / stride), math.ceil(13 / stride))
    # the same pixels: float64 rounding of the batched product may differ with the batch shape
    torch.testing.assert_close(xyz, full[:, ::stride, ::stride], rtol=0, atol=1e-12)
    assert valid.shape == xyz.shape[:3]


def test_round_trip_project_returns_integer_pixels_and_depth():
    depth, k, pose = cameras(3, 6, 8, seed=4)
    stride = 2
    xyz, _ = unproject(depth, k, pose, stride=stride)
    for v in range(3):
        uv, z = project(xyz[v].reshape(-1, 3), k[v:v + 1], torch.linalg.inv(pose[v:v + 1]))
        rows, cols = torch.meshgrid(torch.arange(3) * stride, torch.arange(4) * stride,
                                    indexing="ij")
        expected = torch.stack([cols, rows], -1).reshape(-1, 2).to(torch.float64)
        torch.testing.assert_close(uv[0], expected, rtol=0, atol=1e-9)
        torch.testing.assert_close(z[0], depth[v, ::stride, ::stride].reshape(-1),
                                   rtol=1e-12, atol=1e-12)
        assert bool(in_image(uv, z, (6, 8)).all())


def test_in_image_boundaries_and_behind_camera():
    uv = torch.tensor([[[-0.5, 0.0], [-0.51, 0.0], [7.49, 5.49], [7.5, 0.0], [0.0, 5.5],
                        [3.0, 3.0]]])
    z = torch.tensor([[1.0, 1.0, 1.0, 1.0, 1.0, -1.0]])
    assert in_image(uv, z, (6, 8)).tolist() == [[True, False, True, False, False, False]]


def test_point_behind_camera_projects_finite_and_outside():
    k = torch.tensor([[[10.0, 0, 2], [0, 10, 2], [0, 0, 1]]])
    points = torch.tensor([[0.1, 0.1, -1.0], [0.0, 0.0, 0.0], [0.1, 0.0, 1.0]])
    uv, z = project(points, k, torch.eye(4)[None])
    assert bool(torch.isfinite(uv).all())
    assert in_image(uv, z, (5, 5)).tolist() == [[False, False, True]]
    assert uv[0, 2].tolist() == pytest.approx([3.0, 2.0])


def test_invalid_depth_is_masked_and_finite():
    depth, k, pose = cameras(1, 4, 4)
    depth[0, 0, 0] = 0
    depth[0, 0, 1] = float("nan")
    depth[0, 1, 0] = -1
    depth[0, 1, 1] = float("inf")
    xyz, valid = unproject(depth, k, pose)
    assert valid[0, :2, :2].tolist() == [[False, False], [False, False]]
    assert int(valid.sum()) == 12
    assert bool(torch.isfinite(xyz).all())
    torch.testing.assert_close(xyz[0, 0, 0], pose[0, :3, 3])  # camera centre


def test_translation_moves_points_rigidly():
    depth, k, pose = cameras(2, 4, 5)
    shift = torch.tensor([10.0, -3.0, 0.25], dtype=torch.float64)
    moved = pose.clone()
    moved[:, :3, 3] += shift
    a, _ = unproject(depth, k, pose)
    b, _ = unproject(depth, k, moved)
    torch.testing.assert_close(b - shift, a, rtol=0, atol=1e-12)


def test_gradient_flows_to_depth():
    depth, k, pose = cameras(1, 3, 3)
    depth.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda d: unproject(d, k, pose, stride=2)[0], (depth,))


def test_bad_inputs_raise_input_error():
    depth, k, pose = cameras(2, 4, 4)
    with pytest.raises(InputError, match="depth"):
        unproject(depth[0], k, pose)
    with pytest.raises(InputError, match="intrinsics"):
        unproject(depth, k[:1], pose)
    with pytest.raises(InputError, match="cam_to_world"):
        unproject(depth, k, pose[:, :3])
    with pytest.raises(InputError, match="stride"):
        unproject(depth, k, pose, stride=0)
    bad = k.clone()
    bad[0, 0, 0] = 0
    with pytest.raises(InputError, match="focal"):
        unproject(depth, bad, pose)
    bad = pose.clone()
    bad[1, 0, 3] = float("nan")
    with pytest.raises(InputError, match="cam_to_world"):
        unproject(depth, k, bad)
    with pytest.raises(InputError, match="xyz"):
        project(torch.zeros(4, 2), k, pose)
    with pytest.raises(InputError, match="z"):
        in_image(torch.zeros(2, 3, 2), torch.zeros(2, 4), (4, 4))

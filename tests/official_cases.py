"""The scenes of the official parity cases (tests/fixtures/README.md, "Cases"), shared by their
harness (tests/fixtures/official_harness/make_case_fixtures.py, which loads this file by path)
and tests/test_official_cases.py, so the fixture stores outputs, not 240x320 inputs.

A batch of three scenes of one 240x320 view each (padded to 256x320, as the official ScanNet
mapper pads its 240x320 test frames):

- ``real_size_scene``: a wavy wall 1.2-2.6 m from a ScanNet camera at 240x320 (the official
  ``get_scannet_intrinsic((240, 320))``), depth in whole millimetres with a hole patch and a
  hole row, inpainted by the model;
- ``tie_scene``: a fronto-parallel plane 3 m from a camera with fx = 512, fy = 256 and a dyadic
  pose: at stride 8 every pixel is a voxel of its own on an exact lattice (spacing 3/64 m by
  3/32 m), so every squared distance is exact in float32 and float64 and the k-th (k = 8,
  the voxel itself included) ties with the (k+1)-th: 4 diagonal neighbours share 8th to 11th
  place;
- ``near_scene``: a plane 0.125 m from a camera with fx = fy = 256: its stride-16 and
  stride-32 levels have fewer voxels than k.

In both planes the principal point (158, 118) and the pose keep every ``xyz / voxel_size``
at least 1/1024 from a rounding boundary, so voxel keys cannot depend on the precision.
Feature maps are seeded normal draws rounded to float16 values (exact in float32 and float64).
The interpolation cases read 8 channels of the stride-16 and stride-32 maps, and five target
voxels with their mask logits (``near_target_voxels``, ``target_logits``).
Depth and colour are computed in float64 before rounding to whole millimetres / uint8, so
another CPU's float32 rounding cannot move a value across a rounding boundary.
"""

from __future__ import annotations

import math

import torch

H, W = 240, 320
PADDED = (256, 320)
STRIDES = (4, 8, 16, 32)
DIM = 32
SCANNET_240x320 = (577.871 / 2, 577.871 / 2, 319.5 / 2, 239.5 / 2)  # get_scannet_intrinsic((240, 320))


def real_size_scene(seed: int = 7) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(depth_mm [1,H,W] float32 whole millimetres, 0 = hole; K [1,3,3]; cam_to_world [1,4,4])."""
    gen = torch.Generator().manual_seed(seed)
    fx, fy, cx, cy = SCANNET_240x320
    K = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float32)[None]
    angle = 0.2
    pose = torch.eye(4)
    pose[:3, :3] = torch.tensor([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0],
                                 [-math.sin(angle), 0, math.cos(angle)]])
    pose[:3, 3] = torch.tensor([1.1, -0.4, 0.8])
    u = torch.arange(W, dtype=torch.float64)[None].expand(H, W)
    r = torch.arange(H, dtype=torch.float64)[:, None].expand(H, W)
    depth = 1.2 + 0.003 * u + 0.002 * r + 0.25 * torch.sin(u / 23) + 0.02 * torch.rand(H, W, generator=gen, dtype=torch.float64)
    depth = torch.round(depth * 1000).float()
    depth[60:90, 100:150] = 0
    depth[170] = 0
    return depth[None], K, pose[None]


def _plane(depth_mm: float, fx: float, fy: float, translation) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    K = torch.tensor([[fx, 0, 158.0], [0, fy, 118.0], [0, 0, 1]])[None]
    pose = torch.eye(4)
    pose[:3, 3] = torch.tensor(translation)
    return torch.full((1, H, W), depth_mm), K, pose[None]


def tie_scene() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(depth_mm [1,H,W], K [1,3,3], cam_to_world [1,4,4]) of the exact lattice (module docstring)."""
    return _plane(3000.0, 512.0, 256.0, (0.25, -0.125, 0.125))


def near_scene() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(depth_mm [1,H,W], K [1,3,3], cam_to_world [1,4,4]) of the near plane (module docstring)."""
    return _plane(125.0, 256.0, 256.0, (0.25, -0.125, 0.5))


def scenes() -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """The batch, in order: real size, ties, near."""
    return [real_size_scene(), tie_scene(), near_scene()]


def feature_maps(stride: int, seed: int) -> torch.Tensor:
    """[3,DIM,256/stride,320/stride] float32 of float16 values: the three scenes' input maps."""
    gen = torch.Generator().manual_seed(seed)
    shape = (3, DIM, PADDED[0] // stride, PADDED[1] // stride)
    return torch.randn(shape, generator=gen).half().float()


INTERP_CHANNELS = 8  # channels of the interpolated maps (the interpolation is per channel)


def interpolation_rows(targets: list[int]) -> torch.Tensor:
    """Stored target voxels of the interpolation cases (batch rows, scenes ``targets`` voxels
    each): every 16th of the first two scenes and all of the near plane's."""
    near = sum(targets[:2])
    return torch.cat([torch.arange(0, near, 16), torch.arange(near, near + targets[2])])


def near_target_voxels() -> torch.Tensor:
    """[5,3] float32 world xyz: five target voxels on and near the near plane (z = 0.625 m),
    dyadic so that every precision holds them exactly (fewer than k = 8), in the order
    voxelization gives 2 cm voxels (ascending x here), so the first is the official fill."""
    return torch.tensor([[0.1875, -0.15625, 0.625], [0.21875, -0.078125, 0.59375], [0.25, -0.125, 0.625],
                         [0.28125, -0.171875, 0.65625], [0.3125, -0.09375, 0.625]])


def target_logits(queries: int = 6) -> torch.Tensor:
    """[5,queries] float32 of float16 values: a mask logit per target voxel and query."""
    gen = torch.Generator().manual_seed(140)
    return torch.randn(5, queries, generator=gen).half().float()


# the default ScanNet camera at 480x640 (the official get_scannet_intrinsic's matrix)
SCANNET_K = ((577.871, 0.0, 319.5), (0.0, 577.871, 239.5), (0.0, 0.0, 1.0))


def scannet_frame(seed: int = 11) -> tuple[torch.Tensor, torch.Tensor]:
    """A real-size ScanNet frame for the official mapper's resize: (rgb [480,640,3] uint8, depth
    [480,640] float32 whole millimetres, 0 = hole): smooth colour with texture and a wavy depth."""
    gen = torch.Generator().manual_seed(seed)
    u = torch.arange(640, dtype=torch.float64)[None].expand(480, 640)
    r = torch.arange(480, dtype=torch.float64)[:, None].expand(480, 640)
    base = torch.stack([128 + 80 * torch.sin(u / 31 + c) * torch.cos(r / 17 - c) for c in range(3)], -1)
    rgb = (base + 40 * torch.rand(480, 640, 3, generator=gen, dtype=torch.float64)).clamp(0, 255).to(torch.uint8)
    noise = 0.05 * torch.rand(480, 640, generator=gen, dtype=torch.float64)
    depth = torch.round((1.5 + 0.4 * torch.sin(u / 50) + 0.001 * r + noise) * 1000).float()
    depth[100:140, 200:260] = 0
    return rgb, depth

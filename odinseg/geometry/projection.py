"""Pinhole unprojection of depth maps to world points and projection back to pixels.

Pixel convention (ScanNet / OpenCV): pixel (u, v) = (column, row) has its centre at the
integer coordinates (u, v) in K, so a point at depth z seen at pixel (u, v) is
x = (u - cx) * z / fx, y = (v - cy) * z / fy in the camera frame (x right, y down, z forward).
Pixel (u, v) covers the half-open square [u - 0.5, u + 0.5) x [v - 0.5, v + 0.5).
"""

from __future__ import annotations

import torch

from odinseg.errors import InputError

__all__ = ["unproject", "project", "in_image"]


def _check_cameras(name_k: str, intrinsics: torch.Tensor, name_t: str, pose: torch.Tensor,
                   num_views: int | None) -> None:
    if intrinsics.ndim != 3 or intrinsics.shape[1:] != (3, 3):
        raise InputError(f"{name_k}: expected shape [V,3,3], got {list(intrinsics.shape)}")
    if pose.ndim != 3 or pose.shape[1:] != (4, 4):
        raise InputError(f"{name_t}: expected shape [V,4,4], got {list(pose.shape)}")
    if intrinsics.shape[0] != pose.shape[0]:
        raise InputError(f"{name_k} and {name_t}: view counts differ "
                         f"({intrinsics.shape[0]} vs {pose.shape[0]})")
    if num_views is not None and intrinsics.shape[0] != num_views:
        raise InputError(f"{name_k}: expected {num_views} views, got {intrinsics.shape[0]}")
    if not torch.isfinite(intrinsics).all():
        raise InputError(f"{name_k}: contains non-finite values")
    if not torch.isfinite(pose).all():
        raise InputError(f"{name_t}: contains non-finite values")
    if ((intrinsics[:, 0, 0] == 0) | (intrinsics[:, 1, 1] == 0)).any():
        raise InputError(f"{name_k}: focal lengths fx, fy must be non-zero")


def unproject(
    depth: torch.Tensor,
    intrinsics: torch.Tensor,
    cam_to_world: torch.Tensor,
    stride: int = 1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Lift depth maps to world points, sampled at ``stride`` by nearest.

    depth: [V,H,W] metres (0 or non-finite = no reading); intrinsics: [V,3,3] pinhole K at the
    depth resolution; cam_to_world: [V,4,4]. Returns ``xyz [V,h,w,3]`` (world frame, the dtype
    of ``depth`` promoted with the cameras') and ``valid [V,h,w]`` bool, h = ceil(H / stride),
    w = ceil(W / stride). The sample of cell (i, j) is the full-resolution pixel
    (u, v) = (stride * j, stride * i), the top-left pixel of the stride x stride cell; its
    point is exactly the full-resolution point of that pixel. Invalid samples (depth not
    finite or <= 0) have valid False and xyz set to the camera centre (depth treated as 0),
    so every returned coordinate is finite. Differentiable w.r.t. depth and the cameras.
    """
    if depth.ndim != 3:
        raise InputError(f"depth: expected shape [V,H,W], got {list(depth.shape)}")
    if not depth.is_floating_point():
        raise InputError(f"depth: expected a floating-point tensor, got {depth.dtype}")
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise InputError(f"stride: expected an integer >= 1, got {stride!r}")
    _check_cameras("intrinsics", intrinsics, "cam_to_world", cam_to_world, depth.shape[0])

    dtype = torch.promote_types(torch.promote_types(depth.dtype, intrinsics.dtype),
                                cam_to_world.dtype)
    z = depth[:, ::stride, ::stride].to(dtype)  # [V,h,w] nearest = top-left of each cell
    valid = torch.isfinite(z) & (z > 0)
    z = torch.where(valid, z, torch.zeros((), dtype=dtype, device=z.device))
    num_views, h, w = z.shape
    u = torch.arange(w, device=z.device, dtype=dtype) * stride  # full-res column of sample j
    v = torch.arange(h, device=z.device, dtype=dtype) * stride  # full-res row of sample i
    k = intrinsics.to(dtype)
    fx, fy = k[:, 0, 0].view(-1, 1, 1), k[:, 1, 1].view(-1, 1, 1)
    cx, cy = k[:, 0, 2].view(-1, 1, 1), k[:, 1, 2].view(-1, 1, 1)
    x = (u.view(1, 1, w) - cx) * z / fx  # [V,h,w]
    y = (v.view(1, h, 1) - cy) * z / fy  # [V,h,w]
    cam = torch.stack([x, y, z], dim=-1)  # [V,h,w,3]
    pose = cam_to_world.to(dtype)
    rotation, translation = pose[:, :3, :3], pose[:, :3, 3]
    xyz = torch.einsum("vij,vhwj->vhwi", rotation, cam) + translation.view(num_views, 1, 1, 3)
    return xyz, valid


def project(
    xyz: torch.Tensor,
    intrinsics: torch.Tensor,
    world_to_cam: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points into every view.

    xyz: [N,3]; intrinsics: [V,3,3]; world_to_cam: [V,4,4] (the inverse of cam_to_world).
    Returns ``uv [V,N,2]`` pixel coordinates (u = column, v = row; pixel centres at integers)
    and ``z [V,N]`` camera-frame depth. Points with z <= 0 are behind the camera: their uv is
    finite but meaningless (computed with |z| clamped to 1e-12); ``in_image`` rejects them.
    """
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"xyz: expected shape [N,3], got {list(xyz.shape)}")
    if not xyz.is_floating_point():
        raise InputError(f"xyz: expected a floating-point tensor, got {xyz.dtype}")
    _check_cameras("intrinsics", intrinsics, "world_to_cam", world_to_cam, None)
    dtype = torch.promote_types(torch.promote_types(xyz.dtype, intrinsics.dtype),
                                world_to_cam.dtype)
    pose = world_to_cam.to(dtype)
    cam = torch.einsum("vij,nj->vni", pose[:, :3, :3], xyz.to(dtype)) + pose[:, None, :3, 3]
    z = cam[..., 2]  # [V,N]
    tiny = torch.full_like(z, 1e-12)
    safe_z = torch.where(z.abs() < 1e-12, torch.where(z < 0, -tiny, tiny), z)
    k = intrinsics.to(dtype)
    u = k[:, 0, 0, None] * cam[..., 0] / safe_z + k[:, 0, 2, None]
    v = k[:, 1, 1, None] * cam[..., 1] / safe_z + k[:, 1, 2, None]
    return torch.stack([u, v], dim=-1), z


def in_image(uv: torch.Tensor, z: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """Which projections land inside an image of size hw = (H, W) in front of the camera.

    uv: [V,N,2]; z: [V,N]. Returns [V,N] bool: z > 0 and -0.5 <= u < W - 0.5 and
    -0.5 <= v < H - 0.5 (the union of the half-open pixel squares); the pixel that an inside
    point falls in is ``floor(uv + 0.5)``.
    """
    if uv.ndim != 3 or uv.shape[-1] != 2:
        raise InputError(f"uv: expected shape [V,N,2], got {list(uv.shape)}")
    if z.shape != uv.shape[:-1]:
        raise InputError(f"z: expected shape {list(uv.shape[:-1])}, got {list(z.shape)}")
    height, width = int(hw[0]), int(hw[1])
    u, v = uv[..., 0], uv[..., 1]
    return ((z > 0) & torch.isfinite(z)
            & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5))

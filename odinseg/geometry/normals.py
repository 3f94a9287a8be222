"""Unit normals: per pixel from an unprojected depth map, per point by PCA of its neighbours.

Both are oriented (towards the camera; towards +z where a point cloud leaves it ambiguous),
and every returned row is a unit vector.
"""

from __future__ import annotations

import torch

from odinseg.geometry.knn import knn

# Depth jumps above this fraction of the depth make no normal (occlusion boundaries).
_NORMAL_MAX_JUMP = 0.1


def pixel_normals(xyz: torch.Tensor, valid: torch.Tensor, cam_to_world: torch.Tensor) -> torch.Tensor:
    """Per-pixel unit normals from the unprojected depth map, facing the camera.

    xyz: [V,H,W,3] world points; valid: [V,H,W]; cam_to_world: [V,4,4]. The normal of pixel
    (i, j) is the cross product of the steps to its right and lower neighbours (left/upper at
    the last column/row); where those neighbours are missing or across a depth jump, the unit
    vector towards the camera. Returns [V,H,W,3] (same dtype as xyz).
    """
    if xyz.shape[1] < 2 or xyz.shape[2] < 2:
        centre = cam_to_world[:, None, None, :3, 3].to(xyz.dtype)
        return torch.nn.functional.normalize(centre - xyz, dim=-1)
    right = torch.cat([xyz[:, :, 1:] - xyz[:, :, :-1], xyz[:, :, -1:] - xyz[:, :, -2:-1]], 2)
    down = torch.cat([xyz[:, 1:] - xyz[:, :-1], xyz[:, -1:] - xyz[:, -2:-1]], 1)
    right_ok = torch.cat([valid[:, :, 1:] & valid[:, :, :-1], valid[:, :, -1:] & valid[:, :, -2:-1]], 2)
    down_ok = torch.cat([valid[:, 1:] & valid[:, :-1], valid[:, -1:] & valid[:, -2:-1]], 1)
    centre = cam_to_world[:, None, None, :3, 3].to(xyz.dtype)  # [V,1,1,3]
    to_camera = centre - xyz  # [V,H,W,3]
    distance = to_camera.norm(dim=-1)
    small_steps = (right.norm(dim=-1) < _NORMAL_MAX_JUMP * distance) & \
                  (down.norm(dim=-1) < _NORMAL_MAX_JUMP * distance)
    normal = torch.cross(right, down, dim=-1)
    length = normal.norm(dim=-1)
    good = right_ok & down_ok & small_steps & (length > 1e-12)
    normal = torch.where(good[..., None], normal / length.clamp_min(1e-12)[..., None], to_camera
                         / distance.clamp_min(1e-12)[..., None])
    flip = (normal * to_camera).sum(-1) < 0
    return torch.where(flip[..., None], -normal, normal)


def nonzero_normals(normals: torch.Tensor) -> torch.Tensor:
    """normals [N,3] with the rows that cancelled out (opposite normals averaged in a voxel)
    replaced by +z: [N,3]."""
    bad = normals.norm(dim=-1) < 0.5
    if bool(bad.any()):
        normals = normals.clone()
        normals[bad] = normals.new_tensor([0.0, 0.0, 1.0])
    return normals


def estimate_normals(points: torch.Tensor, k: int = 16) -> torch.Tensor:
    """Unit normals of a point cloud by PCA of each point's k nearest neighbours (smallest
    eigenvector of the neighbourhood covariance), oriented towards +z where ambiguous.
    points: [M,3] -> [M,3] float32."""
    k = min(k, points.shape[0])
    _, index = knn(points, points, k)  # [M,k]
    neighbours = points.to(torch.float64)[index]  # [M,k,3]
    centred = neighbours - neighbours.mean(1, keepdim=True)
    covariance = centred.transpose(1, 2) @ centred  # [M,3,3]
    normals = torch.linalg.eigh(covariance).eigenvectors[..., 0]  # ascending eigenvalues
    normals = torch.where((normals[:, 2:] < 0), -normals, normals)
    return nonzero_normals(torch.nn.functional.normalize(normals, dim=-1)).to(torch.float32)

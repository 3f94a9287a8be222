"""The points instances are predicted on, when the caller has no mesh, and the pixel -> point
map that turns 3D masks into per-frame 2D masks.

Sensor cloud: every valid depth pixel (full resolution) is unprojected and the points are
mean-pooled into 2 cm voxels (keys ``round(xyz / voxel_size)`` in float64, the model's grid
when its internal origin lies on the 16 cm lattice), with the mean colour and the mean
per-pixel normal of each voxel. Views are processed in chunks whose per-voxel sums are merged
afterwards, so memory grows with the number of occupied voxels, not with the views; the
merge is exact because a voxel's mean point lies inside that voxel (so it re-voxelizes to the
same key). ``sensor_cloud_reference`` pools all pixels at once, for tests.

:func:`scan_depth` is the one pass a scene's depth takes through inference: every pixel is
unprojected once, and that pass gives the sensor cloud (or the nearest given target of each
pixel), the pixel -> point map and a regular sample of points and normals for the floor
estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from odinseg.errors import InputError
from odinseg.geometry.knn import knn
from odinseg.geometry.normals import nonzero_normals, pixel_normals
from odinseg.geometry.projection import unproject
from odinseg.geometry.voxel import scatter_mean, voxelize

VOXEL_SIZE = 0.02
# A pixel maps to the nearest target point only when it lies within this distance (metres).
PIXEL_MATCH_DISTANCE = 0.05
# Columns of a voxel-sum row: xyz sum (3), rgb sum (3), normal sum (3), pixel count (1).
_SUM_COLUMNS = 10


def _pixel_sums(xyz: torch.Tensor, valid: torch.Tensor, cam_to_world: torch.Tensor, rgb: torch.Tensor,
                voxel_size: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(per-voxel sums [N,10] of the valid pixels, the voxel of each valid pixel [P] int64).
    xyz [V,H,W,3] float64 world points, valid [V,H,W], cam_to_world [V,4,4] float64, rgb [V,3,H,W]."""
    points = xyz[valid]  # [P,3]: the rows are built from the valid pixels only
    colors = rgb.permute(0, 2, 3, 1)[valid].to(torch.float64)
    normals = pixel_normals(xyz, valid, cam_to_world)[valid]
    rows = torch.cat([points, colors, normals, torch.ones_like(points[:, :1])], 1)  # [P,10]
    index, num = voxelize(rows[:, :3], voxel_size)
    return rows.new_zeros(num, _SUM_COLUMNS).index_add_(0, index, rows), index


def view_voxel_sums(depth: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor,
                    rgb: torch.Tensor, voxel_size: float = VOXEL_SIZE) -> torch.Tensor:
    """Per-voxel sums of a few views' valid pixels.

    depth: [V,H,W], intrinsics: [V,3,3], cam_to_world: [V,4,4], rgb: [V,3,H,W] uint8.
    Returns [N,10] float64 rows (xyz sum, rgb sum, normal sum, pixel count), one per occupied
    voxel, for :func:`merge_voxel_sums`.
    """
    poses = cam_to_world.to(torch.float64)
    xyz, valid = unproject(depth.to(torch.float64), intrinsics.to(torch.float64), poses)  # [V,H,W,3], [V,H,W]
    return _pixel_sums(xyz, valid, poses, rgb, voxel_size)[0]


def _merge(sums: list[torch.Tensor], voxel_size: float
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`merge_voxel_sums` plus the cloud voxel of every chunk row [R] int64 (rows in the
    order of ``torch.cat(sums)``)."""
    rows = torch.cat(sums) if sums else torch.zeros(0, _SUM_COLUMNS, dtype=torch.float64)
    if rows.shape[0] == 0:
        raise InputError("depth: no valid depth reading in any view (expected depth > 0 for 3D mode)")
    means = rows[:, :3] / rows[:, 9:]  # each chunk voxel's mean point: inside its voxel
    index, num = voxelize(means, voxel_size)
    total = rows.new_zeros(num, _SUM_COLUMNS).index_add_(0, index, rows)
    count = total[:, 9:]
    points = (total[:, :3] / count).to(torch.float32)
    colors = (total[:, 3:6] / count).round().clamp(0, 255).to(torch.uint8)
    normals = torch.nn.functional.normalize(total[:, 6:9], dim=-1)
    return points, colors, nonzero_normals(normals).to(torch.float32), index


def merge_voxel_sums(sums: list[torch.Tensor], voxel_size: float = VOXEL_SIZE
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Merge per-chunk voxel sums into the cloud: (points [M,3] float32 voxel means,
    colors [M,3] uint8, normals [M,3] float32 unit). Voxels are in ascending key order."""
    return _merge(sums, voxel_size)[:3]


def sensor_cloud(depth: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor,
                 rgb: torch.Tensor, *, voxel_size: float = VOXEL_SIZE, views_per_chunk: int = 8
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The voxelized sensor point cloud of V views: (points [M,3], colors [M,3] uint8,
    normals [M,3]) in world coordinates. Shapes as :func:`view_voxel_sums`."""
    sums = [view_voxel_sums(depth[v:v + views_per_chunk], intrinsics[v:v + views_per_chunk],
                            cam_to_world[v:v + views_per_chunk], rgb[v:v + views_per_chunk], voxel_size)
            for v in range(0, depth.shape[0], views_per_chunk)]
    return merge_voxel_sums(sums, voxel_size)


def sensor_cloud_reference(depth, intrinsics, cam_to_world, rgb, *, voxel_size: float = VOXEL_SIZE
                           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Reference for :func:`sensor_cloud`: all pixels at once, scatter_mean per voxel."""
    xyz, valid = unproject(depth.to(torch.float64), intrinsics.to(torch.float64),
                           cam_to_world.to(torch.float64))
    normals = pixel_normals(xyz, valid, cam_to_world.to(torch.float64))[valid]
    colors = rgb.permute(0, 2, 3, 1).to(torch.float64)[valid]
    points = xyz[valid]
    if points.shape[0] == 0:
        raise InputError("depth: no valid depth reading in any view (expected depth > 0 for 3D mode)")
    index, num = voxelize(points, voxel_size)
    mean_normals = torch.nn.functional.normalize(scatter_mean(normals, index, num), dim=-1)
    return (scatter_mean(points, index, num).to(torch.float32),
            scatter_mean(colors, index, num).round().clamp(0, 255).to(torch.uint8),
            nonzero_normals(mean_normals).to(torch.float32))


def _nearest_within(query: torch.Tensor, reference: torch.Tensor, max_distance: float) -> torch.Tensor:
    """[N] int32 index of the nearest reference point of each query point, -1 beyond
    ``max_distance``. query [N,3], reference [M,3] (float32)."""
    if query.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int32)
    distance, index = knn(query, reference, 1)
    return torch.where(distance[:, 0] <= max_distance, index[:, 0], torch.full_like(index[:, 0], -1)).to(torch.int32)


def pixel_to_point(depth: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor,
                   points: torch.Tensor, *, max_distance: float = PIXEL_MATCH_DISTANCE,
                   views_per_chunk: int = 8) -> torch.Tensor:
    """The target point each pixel sees: [V,H,W] int32, -1 for pixels without depth or whose
    3D point has no target point within ``max_distance``. depth [V,H,W], intrinsics [V,3,3],
    cam_to_world [V,4,4], points [M,3]."""
    out = torch.full(depth.shape, -1, dtype=torch.int32)  # int32: a long scan has many pixels
    reference = points.to(torch.float32)
    for v in range(0, depth.shape[0], views_per_chunk):
        xyz, valid = unproject(depth[v:v + views_per_chunk], intrinsics[v:v + views_per_chunk],
                               cam_to_world[v:v + views_per_chunk])
        chunk = out[v:v + views_per_chunk]
        chunk[valid] = _nearest_within(xyz[valid].to(torch.float32), reference, max_distance)
    return out


@dataclass
class SensorScan:
    """What one pass over a scene's depth gives (:func:`scan_depth`).

    points [M,3] float32, colors [M,3] uint8, normals [M,3] float32: the 2 cm sensor cloud, as
    :func:`sensor_cloud` builds it (None when the pass was given target points);
    pixel_points [V,H,W] int32: the target point each pixel sees, -1 none;
    sample_xyz [N,3] float64 and sample_normals [N,3] float64: the valid pixels of every
    ``sample_step``-th row and column with their normals on that coarser grid (what a depth map
    unprojected at that stride gives; the floor estimate's input), empty without a step.
    """

    points: torch.Tensor | None
    colors: torch.Tensor | None
    normals: torch.Tensor | None
    pixel_points: torch.Tensor
    sample_xyz: torch.Tensor
    sample_normals: torch.Tensor


def scan_depth(depth: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor, rgb: torch.Tensor,
               *, targets: torch.Tensor | None = None, voxel_size: float = VOXEL_SIZE,
               max_distance: float = PIXEL_MATCH_DISTANCE, sample_step: int = 0,
               views_per_chunk: int = 8) -> SensorScan:
    """Unproject every pixel once (float64, a few views at a time) and take from it all that
    inference needs. Shapes as :func:`view_voxel_sums`; targets: [M,3] points or None.

    Without ``targets`` the pixels build the sensor cloud, and each pixel's point is the
    voxel it was pooled into (it always lies within half a voxel diagonal). With ``targets``
    each pixel's point is its nearest target within ``max_distance`` (as
    :func:`pixel_to_point`). ``sample_step`` > 0 also keeps the strided sample for the floor.
    """
    pixel_points = torch.full(depth.shape, -1, dtype=torch.int32)
    reference = None if targets is None else targets.to(torch.float32)
    sums, sample_xyz, sample_normals = [], [], []
    rows_before = 0
    for v in range(0, depth.shape[0], views_per_chunk):
        chunk = slice(v, v + views_per_chunk)
        poses = cam_to_world[chunk].to(torch.float64)
        xyz, valid = unproject(depth[chunk].to(torch.float64), intrinsics[chunk].to(torch.float64), poses)
        if sample_step > 0:
            xyz_s, valid_s = xyz[:, ::sample_step, ::sample_step], valid[:, ::sample_step, ::sample_step]
            sample_xyz.append(xyz_s[valid_s])
            sample_normals.append(pixel_normals(xyz_s, valid_s, poses)[valid_s])
        seen = pixel_points[chunk]  # a view: written through
        if reference is not None:
            seen[valid] = _nearest_within(xyz[valid].to(torch.float32), reference, max_distance)
            continue
        chunk_sums, index = _pixel_sums(xyz, valid, poses, rgb[chunk], voxel_size)
        sums.append(chunk_sums)
        seen[valid] = (index + rows_before).to(torch.int32)  # the chunk row, renumbered after the merge
        rows_before += chunk_sums.shape[0]
    cloud = (None, None, None)
    if reference is None:
        points, colors, normals, row_voxel = _merge(sums, voxel_size)
        cloud = (points, colors, normals)
        mapped = pixel_points >= 0
        pixel_points[mapped] = row_voxel[pixel_points[mapped].long()].to(torch.int32)
    empty = torch.zeros(0, 3, dtype=torch.float64)
    return SensorScan(*cloud, pixel_points=pixel_points,
                      sample_xyz=torch.cat(sample_xyz) if sample_xyz else empty,
                      sample_normals=torch.cat(sample_normals) if sample_normals else empty)

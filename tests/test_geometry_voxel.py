"""voxelize against a dict-based Python reference; scatter_mean against loops."""

from __future__ import annotations

import pytest
import torch

from odinseg.errors import InputError
from odinseg.geometry import scatter_mean, voxelize


def dict_voxelize(xyz, size, valid=None):
    """Reference: Python round() keys (halves to even), voxels numbered in sorted key order."""
    points = xyz.double().tolist()
    flags = [True] * len(points) if valid is None else valid.tolist()
    keys = [tuple(round(c / size) for c in p) if ok else None for p, ok in zip(points, flags)]
    numbering = {key: i for i, key in enumerate(sorted({key for key in keys if key is not None}))}
    return [numbering[key] if key is not None else -1 for key in keys], len(numbering)


def loop_scatter_mean(values, index, num):
    out = torch.zeros((num,) + values.shape[1:], dtype=values.dtype)
    for j in range(num):
        rows = [i for i in range(values.shape[0]) if int(index[i]) == j]
        if rows:
            out[j] = values[rows].sum(0) / len(rows)
    return out


@pytest.mark.parametrize("size", [0.02, 0.16, 1.0])
def test_voxelize_matches_dict_reference(size):
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(500, 3, generator=g, dtype=torch.float64) * 2 - 0.7
    valid = torch.rand(500, generator=g) > 0.2
    xyz[~valid] = float("nan")  # invalid points may hold anything
    index, num = voxelize(xyz, size, valid)
    expected, expected_num = dict_voxelize(xyz, size, valid)
    assert num == expected_num
    assert index.tolist() == expected


def test_voxelize_dense_table_equals_sorted_keys(monkeypatch):
    """Dense clouds (a 480x640 depth map's points at 2 cm) rank their cells through the dense
    table; the voxels and their order equal the sorted-key path's and the dict reference's."""
    from odinseg.geometry import voxel

    g = torch.Generator().manual_seed(3)
    v, u = torch.meshgrid(torch.arange(480, dtype=torch.float64), torch.arange(640, dtype=torch.float64),
                          indexing="ij")
    z = 1.5 + 0.4 * torch.sin(u / 90) + 0.002 * torch.randn(480, 640, generator=g, dtype=torch.float64)
    xyz = torch.stack([(u - 319.5) * z / 525, (v - 239.5) * z / 525, z], -1).reshape(-1, 3)
    valid = torch.rand(xyz.shape[0], generator=g) > 0.15
    keys = torch.round(xyz[valid] / 0.02)
    cells = (keys.max(0).values - keys.min(0).values + 1).prod()
    assert cells <= voxel.DENSE_CELLS_PER_POINT * int(valid.sum())  # this cloud takes the table
    dense = voxelize(xyz, 0.02, valid)
    monkeypatch.setattr(voxel, "DENSE_CELLS_PER_POINT", 0)
    assert torch.equal(voxelize(xyz, 0.02, valid)[0], dense[0]) and voxelize(xyz, 0.02, valid)[1] == dense[1]
    sparse = xyz[::97] * 3  # every cell ranked by the table, against the dict reference
    monkeypatch.setattr(voxel, "DENSE_CELLS_PER_POINT", 10**9)
    index, num = voxelize(sparse, 0.02)
    assert (index.tolist(), num) == dict_voxelize(sparse, 0.02)


def test_voxelize_halfway_keys_round_to_even():
    xyz = torch.tensor([[0.5, 0, 0], [1.5, 0, 0], [2.5, 0, 0], [-0.5, 0, 0]],
                       dtype=torch.float64)
    index, num = voxelize(xyz, 1.0)
    expected, expected_num = dict_voxelize(xyz, 1.0)
    assert (index.tolist(), num) == (expected, expected_num) == ([0, 1, 1, 0], 2)  # keys 0, 2, 2, -0


def test_voxelize_float32_and_huge_extent_fallback():
    g = torch.Generator().manual_seed(1)
    xyz = torch.rand(300, 3, generator=g) * 10
    index, num = voxelize(xyz, 0.05)
    assert (index.tolist(), num) == dict_voxelize(xyz, 0.05)
    # spans whose product overflows int64 take the unique(dim=0) path: same numbering
    far = torch.tensor([[0.0, 0, 0], [1e12, 1e12, 1e12], [1e12, 0, 3], [0, 1e12, 1e12],
                        [1e12, 1e12, 1e12]], dtype=torch.float64)
    index, num = voxelize(far, 0.001)
    assert (index.tolist(), num) == dict_voxelize(far, 0.001)


def test_voxelize_translation_by_whole_voxels_keeps_membership():
    g = torch.Generator().manual_seed(2)
    xyz = torch.rand(400, 3, generator=g, dtype=torch.float64) * 3
    index, num = voxelize(xyz, 0.125)
    shifted, shifted_num = voxelize(xyz + torch.tensor([8.0, -4.0, 2.0], dtype=torch.float64),
                                    0.125)
    assert num == shifted_num and torch.equal(index, shifted)


def test_voxelize_edge_cases_and_errors():
    index, num = voxelize(torch.zeros(0, 3), 0.1)
    assert index.shape == (0,) and num == 0
    index, num = voxelize(torch.ones(4, 3), 0.1, torch.zeros(4, dtype=torch.bool))
    assert index.tolist() == [-1] * 4 and num == 0
    with pytest.raises(InputError, match="finite"):
        voxelize(torch.tensor([[0.0, float("nan"), 0.0]]), 0.1)
    with pytest.raises(InputError, match="voxel_size"):
        voxelize(torch.zeros(2, 3), 0.0)
    with pytest.raises(InputError, match="valid"):
        voxelize(torch.zeros(2, 3), 0.1, torch.ones(3, dtype=torch.bool))
    with pytest.raises(InputError, match="xyz"):
        voxelize(torch.zeros(2, 2), 0.1)


def test_scatter_mean_matches_loop_and_ignores_invalid():
    g = torch.Generator().manual_seed(3)
    values = torch.randn(60, 5, generator=g, dtype=torch.float64)
    index = torch.randint(-1, 9, (60,), generator=g)
    index[index == 4] = 5  # voxel 4 stays empty -> zeros
    out = scatter_mean(values, index, 10)
    torch.testing.assert_close(out, loop_scatter_mean(values, index, 10), rtol=1e-12,
                               atol=1e-12)
    assert out[4].abs().sum() == 0


def test_scatter_mean_of_points_gives_voxel_centroids():
    g = torch.Generator().manual_seed(4)
    xyz = torch.rand(200, 3, generator=g, dtype=torch.float64)
    index, num = voxelize(xyz, 0.25)
    centroids = scatter_mean(xyz, index, num)
    torch.testing.assert_close(centroids, loop_scatter_mean(xyz, index, num))
    # every centroid lies inside its voxel's cube
    corner = (torch.round(centroids / 0.25) - 0.5) * 0.25
    assert bool(((centroids >= corner) & (centroids <= corner + 0.25)).all())


def test_scatter_mean_gradcheck():
    g = torch.Generator().manual_seed(5)
    values = torch.randn(12, 3, generator=g, dtype=torch.float64, requires_grad=True)
    index = torch.tensor([0, 2, 2, -1, 1, 0, 2, -1, 4, 4, 4, 0])
    assert torch.autograd.gradcheck(lambda v: scatter_mean(v, index, 6), (values,))


def test_scatter_mean_errors():
    values = torch.zeros(3, 2)
    with pytest.raises(InputError, match="index"):
        scatter_mean(values, torch.tensor([0, 1, 3]), 3)
    with pytest.raises(InputError, match="index"):
        scatter_mean(values, torch.tensor([0, -2, 1]), 3)
    with pytest.raises(InputError, match="index"):
        scatter_mean(values, torch.tensor([0, 1]), 3)
    with pytest.raises(InputError, match="values"):
        scatter_mean(torch.zeros(3, 2, dtype=torch.int64), torch.tensor([0, 1, 2]), 3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    g = torch.Generator().manual_seed(6)
    xyz = torch.rand(2000, 3, generator=g) * 2
    valid = torch.rand(2000, generator=g) > 0.1
    values = torch.randn(2000, 8, generator=g)
    index, num = voxelize(xyz, 0.1, valid)
    index_cuda, num_cuda = voxelize(xyz.cuda(), 0.1, valid.cuda())
    assert num == num_cuda and torch.equal(index, index_cuda.cpu())
    torch.testing.assert_close(scatter_mean(values.cuda(), index_cuda, num).cpu(),
                               scatter_mean(values, index, num))

"""Scene: validation at construction, view selection, rigid/scaled transforms."""

from __future__ import annotations

import math
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from odinseg.data.classes import scannet20
from odinseg.data.scene import Scene
from odinseg.errors import InputError

V, H, W, M = 3, 4, 5, 6


def rotation_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def make_fields(**overrides):
    generator = torch.Generator().manual_seed(0)
    poses = torch.eye(4).repeat(V, 1, 1)
    for v in range(V):
        poses[v, :3, :3] = rotation_z(0.3 * v).float()
        poses[v, :3, 3] = torch.tensor([v, 1.0, 2.0])
    K = torch.tensor([[4.0, 0.0, 2.0], [0.0, 5.0, 1.5], [0.0, 0.0, 1.0]]).repeat(V, 1, 1)
    fields = dict(
        rgb=torch.randint(0, 256, (V, 3, H, W), dtype=torch.uint8, generator=generator),
        depth=torch.rand(V, H, W, generator=generator) * 3 + 0.5,
        intrinsics=K,
        cam_to_world=poses,
        semantic=torch.randint(0, 40, (V, H, W), generator=generator),
        instance=torch.randint(0, 5, (V, H, W), generator=generator),
        points=torch.rand(M, 3, generator=generator),
        colors=torch.randint(0, 256, (M, 3), dtype=torch.uint8, generator=generator),
        normals=torch.nn.functional.normalize(torch.randn(M, 3, generator=generator), dim=1),
        segments=torch.arange(M) // 2,
        semantic_points=torch.randint(0, 40, (M,), generator=generator),
        instance_points=torch.randint(0, 5, (M,), generator=generator),
        scene_id="scene0000_00",
        classes=scannet20(),
        frame_ids=[0, 20, 40],
    )
    fields.update(overrides)
    return fields


def unproject_reference(scene: Scene) -> np.ndarray:
    """World xyz [V,H,W,3] of every pixel, float64, x = (u - cx) z / fx (pixel centres at integers)."""
    depth = scene.depth.double().numpy()
    K = scene.intrinsics.double().numpy()
    poses = scene.cam_to_world.double().numpy()
    v, u = np.meshgrid(np.arange(scene.height), np.arange(scene.width), indexing="ij")
    out = np.zeros((scene.num_views, scene.height, scene.width, 3))
    for i in range(scene.num_views):
        z = depth[i]
        x = (u - K[i, 0, 2]) * z / K[i, 0, 0]
        y = (v - K[i, 1, 2]) * z / K[i, 1, 1]
        cam = np.stack([x, y, z], -1)
        out[i] = cam @ poses[i, :3, :3].T + poses[i, :3, 3]
    return out


def test_valid_scene_and_properties():
    scene = Scene(**make_fields())
    assert (scene.num_views, scene.height, scene.width, scene.num_points) == (V, H, W, M)
    assert scene.depth.dtype == torch.float32 and scene.semantic.dtype == torch.int64
    assert len(scene) == V and scene.device == torch.device("cpu")


def test_numpy_and_other_dtypes_are_converted():
    fields = make_fields()
    fields = {k: (v.numpy() if isinstance(v, torch.Tensor) else v) for k, v in fields.items()}
    fields["depth"] = fields["depth"].astype(np.float64)
    fields["semantic"] = fields["semantic"].astype(np.int16)
    scene = Scene(**fields)
    assert scene.depth.dtype == torch.float32 and scene.semantic.dtype == torch.int64
    assert isinstance(scene.rgb, torch.Tensor)


def test_optional_fields_may_be_absent():
    fields = make_fields()
    keep = ("rgb", "depth", "intrinsics", "cam_to_world")
    scene = Scene(**{k: fields[k] for k in keep})
    assert scene.points is None and scene.num_points == 0 and scene.frame_ids is None


def _bad_pose(kind: str) -> torch.Tensor:
    poses = make_fields()["cam_to_world"].clone()
    if kind == "inf":
        poses[1] = -float("inf")
    elif kind == "nan":
        poses[2, 0, 3] = float("nan")
    elif kind == "scaled":
        poses[1, :3, :3] *= 1.01
    elif kind == "reflection":
        poses[1, :3, 0] *= -1
    elif kind == "last_row":
        poses[1, 3, 0] = 0.5
    return poses


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"rgb": torch.zeros(V, 3, H, W)}, r"rgb: expected dtype uint8"),
        ({"rgb": torch.zeros(V, H, W, 3, dtype=torch.uint8)}, r"rgb: expected shape \[V,3,H,W\]"),
        ({"rgb": torch.zeros(0, 3, H, W, dtype=torch.uint8)}, r"rgb: expected at least one view"),
        ({"rgb": [[1, 2]]}, r"rgb: expected a torch tensor or numpy array"),
        ({"depth": torch.ones(V, H, W + 1)}, r"depth: expected shape \[V,H,W\] = \[3,4,5\]"),
        ({"depth": torch.ones(V, H, W, dtype=torch.int32)}, r"depth: expected a floating dtype.*divide by 1000"),
        ({"depth": None}, r"depth: required"),
        ({"intrinsics": torch.eye(3).repeat(V - 1, 1, 1)}, r"intrinsics: expected shape \[V,3,3\]"),
        ({"intrinsics": torch.diag(torch.tensor([4.0, -5.0, 1.0])).repeat(V, 1, 1)}, r"intrinsics: expected positive focal"),
        ({"intrinsics": torch.diag(torch.tensor([0.0, 5.0, 1.0])).repeat(V, 1, 1)}, r"intrinsics: expected positive focal"),
        ({"intrinsics": torch.full((V, 3, 3), float("nan"))}, r"intrinsics: expected finite"),
        ({"intrinsics": torch.diag(torch.tensor([4.0, 5.0, 2.0])).repeat(V, 1, 1)}, r"intrinsics: expected pinhole"),
        ({"cam_to_world": torch.eye(4).repeat(V, 1, 1)[:, :3]}, r"cam_to_world: expected shape \[V,4,4\]"),
        ({"cam_to_world": _bad_pose("inf")}, r"cam_to_world: expected finite rigid.*views \[1\]"),
        ({"cam_to_world": _bad_pose("nan")}, r"cam_to_world: expected finite rigid.*views \[2\]"),
        ({"cam_to_world": _bad_pose("scaled")}, r"cam_to_world: expected finite rigid.*views \[1\]"),
        ({"cam_to_world": _bad_pose("reflection")}, r"cam_to_world: expected finite rigid.*views \[1\]"),
        ({"cam_to_world": _bad_pose("last_row")}, r"cam_to_world: expected finite rigid.*views \[1\]"),
        ({"semantic": torch.zeros(V, H, W + 1, dtype=torch.int64)}, r"semantic: expected shape"),
        ({"semantic": torch.zeros(V, H, W)}, r"semantic: expected an integer dtype"),
        ({"instance": -torch.ones(V, H, W, dtype=torch.int64)}, r"instance: expected labels >= 0"),
        ({"points": torch.zeros(M, 2)}, r"points: expected shape \[M,3\]"),
        ({"points": torch.zeros(0, 3), "colors": None, "normals": None, "segments": None,
          "semantic_points": None, "instance_points": None}, r"points: expected shape \[M,3\] with M >= 1"),
        ({"points": torch.full((M, 3), float("nan"))}, r"points: expected finite"),
        ({"points": None}, r"colors: given without points"),
        ({"colors": torch.zeros(M + 1, 3, dtype=torch.uint8)}, r"colors: expected shape \[M,3\] = \[6,3\]"),
        ({"colors": torch.zeros(M, 3)}, r"colors: expected dtype uint8"),
        ({"normals": torch.full((M, 3), float("inf"))}, r"normals: expected finite"),
        ({"segments": torch.zeros(M - 1, dtype=torch.int64)}, r"segments: expected shape \[M\]"),
        ({"semantic_points": -torch.ones(M, dtype=torch.int64)}, r"semantic_points: expected labels >= 0"),
        ({"instance_points": torch.zeros(M, 1, dtype=torch.int64)}, r"instance_points: expected shape"),
        ({"frame_ids": [0, 1]}, r"frame_ids: expected 3 ids"),
        ({"classes": "scannet20"}, r"classes: expected a ClassList"),
    ],
)
def test_validation_errors_name_the_field(overrides, match):
    with pytest.raises(InputError, match=match):
        Scene(**make_fields(**overrides))


def test_validation_error_is_a_value_error():
    with pytest.raises(ValueError):
        Scene(**make_fields(rgb=torch.zeros(V, 3, H, W)))


def test_small_rotation_noise_is_accepted():
    poses = make_fields()["cam_to_world"].clone()
    poses[:, :3, :3] += 2e-4 * torch.randn(V, 3, 3, generator=torch.Generator().manual_seed(1))
    Scene(**make_fields(cam_to_world=poses))


def test_bad_depth_readings_become_zero_with_a_count():
    depth = make_fields()["depth"].clone()
    depth[0, 0, 0] = float("nan")
    depth[1, 2, 3] = -1.0
    depth[2, 1, 1] = float("inf")
    original = depth.clone()
    with pytest.warns(UserWarning, match=r"depth: 3 non-finite or negative"):
        scene = Scene(**make_fields(depth=depth))
    assert scene.depth[0, 0, 0] == 0 and scene.depth[1, 2, 3] == 0 and scene.depth[2, 1, 1] == 0
    good = torch.isfinite(original) & (original >= 0)
    assert torch.equal(scene.depth[good], original[good])
    assert torch.isnan(depth[0, 0, 0]), "the caller's tensor must not be modified"


def test_valid_depth_gives_no_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Scene(**make_fields())


def test_millimetre_depth_is_an_error_that_names_the_scale():
    depth = make_fields()["depth"] * 1000
    with pytest.raises(InputError, match=r"depth: median valid depth is .*expected metres.*divide.*1000"):
        Scene(**make_fields(depth=depth))
    # Zeros (no reading) do not count towards the median; far readings below 20 m are fine.
    depth = torch.zeros(V, H, W)
    depth[0, 0, 0] = 15.0
    Scene(**make_fields(depth=depth))


def test_select_views_and_slicing():
    scene = Scene(**make_fields())
    sub = scene.select_views([2, 0])
    assert sub.frame_ids == [40, 0]
    assert torch.equal(sub.rgb, scene.rgb[[2, 0]]) and torch.equal(sub.depth, scene.depth[[2, 0]])
    assert torch.equal(sub.intrinsics[0], scene.intrinsics[2])
    assert torch.equal(sub.cam_to_world[1], scene.cam_to_world[0])
    assert torch.equal(sub.semantic, scene.semantic[[2, 0]]) and torch.equal(sub.instance, scene.instance[[2, 0]])
    assert sub.points is scene.points and sub.segments is scene.segments
    assert scene[1:].frame_ids == [20, 40] and scene[::2].frame_ids == [0, 40]
    assert scene[-1].frame_ids == [40] and scene[-1].num_views == 1
    assert scene[torch.tensor([True, False, True])].frame_ids == [0, 40]
    with pytest.raises(InputError, match="view index"):
        scene.select_views([3])
    with pytest.raises(InputError, match="view index"):
        scene[5:]
    with pytest.raises(InputError, match="view index: expected integers"):
        scene.select_views(torch.tensor([0.0, 1.0]))


def test_data_package_imports_lazily():
    code = ("import sys; import odinseg.data.classes; print('torch' in sys.modules); "
            "from odinseg.data import Scene, read_sens; print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "True"]


def test_to_device_keeps_everything():
    scene = Scene(**make_fields()).to("cpu")
    assert scene.rgb.device.type == "cpu" and scene.classes == scannet20()


def test_transformed_moves_poses_points_and_unprojection_together():
    scene = Scene(**make_fields())
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = rotation_z(0.7) * 1.5
    T[:3, 3] = torch.tensor([0.3, -2.0, 5.0], dtype=torch.float64)
    moved = scene.transformed(T)
    Tn = T.numpy()
    expected = unproject_reference(scene) @ Tn[:3, :3].T + Tn[:3, 3]
    np.testing.assert_allclose(unproject_reference(moved), expected, atol=1e-4)
    np.testing.assert_allclose(moved.points.double().numpy(),
                               scene.points.double().numpy() @ Tn[:3, :3].T + Tn[:3, 3], atol=1e-5)
    np.testing.assert_allclose(moved.depth.numpy(), scene.depth.numpy() * 1.5, rtol=1e-6)
    np.testing.assert_allclose(moved.normals.double().numpy(),
                               scene.normals.double().numpy() @ rotation_z(0.7).numpy().T, atol=1e-6)
    # Still a valid scene: poses rigid.
    Scene(**{f: getattr(moved, f) for f in make_fields()})


def test_translated():
    scene = Scene(**make_fields())
    moved = scene.translated([1.0, 2.0, -3.0])
    np.testing.assert_allclose(unproject_reference(moved), unproject_reference(scene) + [1.0, 2.0, -3.0], atol=1e-5)
    assert torch.equal(moved.depth, scene.depth)
    np.testing.assert_allclose(moved.points.numpy(), scene.points.numpy() + [1.0, 2.0, -3.0], atol=1e-6)


def test_transformed_rejects_non_similarity():
    scene = Scene(**make_fields())
    shear = torch.eye(4)
    shear[0, 1] = 0.5
    with pytest.raises(InputError, match="transform: expected a rigid transform"):
        scene.transformed(shear)
    mirror = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))
    with pytest.raises(InputError, match="transform"):
        scene.transformed(mirror)

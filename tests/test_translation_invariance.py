"""Issue 26 item 11: exact translation invariance far from the origin. The Segmenter re-centres
a scene on a 16 cm-lattice origin in float64 before anything becomes float32, so a shift by a
multiple of 16 cm gives the same instances at 100 m and at 10 km."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from odinseg import load_model
from odinseg.data.scene import Scene
from odinseg.geometry.sensor_cloud import sensor_cloud
from odinseg.model.fusion import FRAME_GRID

sys.path.insert(0, str(Path(__file__).parent))
from test_inference_api import room_scene  # noqa: E402

# multiples of 0.16 m (10000 = 62500 x 0.16, -4800 = -30000 x 0.16, 3.2 = 20 x 0.16)
SHIFTS = [(96.0, -48.0, 3.2), (10000.00, -4800.0, 3.2)]
SCORE_TOLERANCE = 1e-5  # scores are computed from identical float32 inputs; 1e-5 leaves room for
# summation order only


@pytest.fixture(scope="module")
def segmenter(checkpoint):
    return load_model(checkpoint, short_edge=None, views_per_pass=0)


def shifted(scene: Scene, shift, *, with_points: bool) -> Scene:
    c2w = scene.cam_to_world.to(torch.float64).clone()
    c2w[:, :3, 3] += torch.tensor(shift, dtype=torch.float64)
    fields = {"cam_to_world": c2w}
    if with_points:
        points = scene.points.to(torch.float64) + torch.tensor(shift, dtype=torch.float64)
        fields.update(points=points, colors=scene.colors, normals=scene.normals)
    return Scene(rgb=scene.rgb, depth=scene.depth, intrinsics=scene.intrinsics, scene_id=scene.scene_id,
                 frame_ids=scene.frame_ids, **fields)


@pytest.fixture(scope="module")
def scenes():
    base = room_scene(num_views=4, hw=(48, 64), seed=3)
    points, colors, normals = sensor_cloud(base.depth, base.intrinsics, base.cam_to_world, base.rgb,
                                           voxel_size=0.02)
    meshed = Scene(rgb=base.rgb, depth=base.depth, intrinsics=base.intrinsics, cam_to_world=base.cam_to_world,
                   points=points, colors=colors, normals=normals, scene_id="room", frame_ids=base.frame_ids)
    return {False: base, True: meshed}


def test_scene_keeps_float64_coordinates(scenes):
    far = shifted(scenes[True], SHIFTS[1], with_points=True)
    assert far.cam_to_world.dtype == torch.float64 and far.points.dtype == torch.float64
    assert scenes[False].cam_to_world.dtype == torch.float32  # float32 in, float32 kept


@pytest.mark.parametrize("with_points", [False, True], ids=["sensor_cloud", "mesh_points"])
@pytest.mark.parametrize("shift", SHIFTS, ids=["100m", "10km"])
def test_shift_by_multiples_of_16cm_gives_the_same_instances(segmenter, scenes, shift, with_points):
    base = scenes[with_points]
    reference = segmenter.segment_scene(base)
    moved = shifted(base, shift, with_points=with_points)
    local, origin = segmenter.recentre(moved)
    steps = (origin / FRAME_GRID).numpy()
    assert abs(steps - steps.round()).max() < 1e-6  # the origin lies on the 16 cm lattice
    assert local.cam_to_world.dtype == torch.float32
    result = segmenter.segment_scene(moved)
    assert result.num_instances == reference.num_instances == 50
    assert torch.equal(result.masks, reference.masks)
    assert torch.equal(result.label_ids, reference.label_ids)
    assert torch.equal(result.semantic, reference.semantic)
    assert torch.equal(result.pixel_points, reference.pixel_points)
    assert (result.scores - reference.scores).abs().max() <= SCORE_TOLERANCE
    # outputs are in the caller's world frame (float32 there: 1 mm steps at 10 km)
    back = result.points.to(torch.float64) - torch.tensor(shift, dtype=torch.float64)
    assert (back - reference.points.to(torch.float64)).abs().max() < 2e-3


def test_world_frame_is_kept_for_an_unshifted_scene(segmenter, scenes):
    base = scenes[True]
    result = segmenter.segment_scene(base)
    assert (result.points - base.points).abs().max() < 1e-5

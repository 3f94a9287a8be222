"""ImageBatch / SceneBatch: concatenation with offsets and one-line input errors."""

from __future__ import annotations

import pytest
import torch

from odinseg.data.scene import Scene
from odinseg.errors import InputError
from odinseg.model.batch import ImageBatch, SceneBatch


def _scene(views: int, points: int | None, segments: bool = False, size=(8, 10)) -> Scene:
    h, w = size
    K = torch.tensor([[5.0, 0, w / 2], [0, 5.0, h / 2], [0, 0, 1]]).expand(views, 3, 3)
    extra = {}
    if points is not None:
        extra["points"] = torch.rand(points, 3)
        if segments:
            extra["segments"] = torch.arange(points) // 2
    return Scene(rgb=torch.zeros(views, 3, h, w, dtype=torch.uint8), depth=torch.ones(views, h, w),
                 intrinsics=K.clone(), cam_to_world=torch.eye(4).expand(views, 4, 4).clone(), **extra)


def test_from_scenes_concatenates_with_offsets():
    a, b = _scene(2, 5, True), _scene(3, 7, True)
    batch = SceneBatch.from_scenes([a, b])
    assert batch.num_scenes == 2 and batch.num_views == 5
    assert batch.view_offsets.tolist() == [0, 2, 5]
    assert batch.point_offsets.tolist() == [0, 5, 12]
    assert torch.equal(batch.points[batch.points_of(1)], b.points)
    assert torch.equal(batch.segments[batch.points_of(0)], a.segments)
    assert torch.equal(batch.depth[batch.views_of(1)], b.depth)
    moved = batch.to("cpu")
    assert torch.equal(moved.points, batch.points) and moved.view_offsets.tolist() == [0, 2, 5]
    assert batch.as_images().num_images == 5


def test_from_scenes_without_points():
    batch = SceneBatch.from_scenes([_scene(1, None), _scene(2, None)])
    assert batch.points is None and batch.point_offsets is None and batch.segments is None


def test_from_scenes_rejects_mixed_inputs():
    with pytest.raises(InputError, match="all or none to have points"):
        SceneBatch.from_scenes([_scene(1, 4), _scene(1, None)])
    with pytest.raises(InputError, match="all or none to have segments"):
        SceneBatch.from_scenes([_scene(1, 4, True), _scene(1, 4)])
    with pytest.raises(InputError, match="one image size"):
        SceneBatch.from_scenes([_scene(1, None), _scene(1, None, size=(8, 12))])
    with pytest.raises(InputError, match="at least one scene"):
        SceneBatch.from_scenes([])


def test_scene_batch_validation():
    good = SceneBatch.from_scenes([_scene(2, 5)])
    fields = {k: getattr(good, k) for k in ("rgb", "depth", "intrinsics", "cam_to_world", "view_offsets",
                                            "points", "point_offsets")}
    cases = [
        ({"rgb": good.rgb.float()}, "rgb"),
        ({"depth": good.depth[:, :4]}, "depth"),
        ({"intrinsics": good.intrinsics[:1]}, "intrinsics"),
        ({"cam_to_world": good.cam_to_world.clone().fill_(float("nan"))}, "cam_to_world"),
        ({"cam_to_world": good.cam_to_world * 2}, "cam_to_world"),  # not rigid
        ({"intrinsics": good.intrinsics * torch.tensor([[0.0], [1], [1]])}, "intrinsics"),
        ({"view_offsets": torch.tensor([0, 3])}, "view_offsets"),
        ({"view_offsets": torch.tensor([0, 0, 2])}, "view_offsets"),
        ({"point_offsets": torch.tensor([0, 4])}, "point_offsets"),
        ({"point_offsets": None}, "point_offsets"),
        ({"points": torch.full((5, 3), float("nan"))}, "points"),
    ]
    for change, name in cases:
        with pytest.raises(InputError, match=name):
            SceneBatch(**{**fields, **change})
    with pytest.raises(InputError, match="segments"):
        SceneBatch(**fields, segments=torch.zeros(4, dtype=torch.int64))
    with pytest.raises(InputError, match="without points"):
        SceneBatch(**{**fields, "points": None, "point_offsets": None},
                   segments=torch.zeros(5, dtype=torch.int64))


def test_image_batch_validation():
    assert ImageBatch(torch.zeros(2, 3, 4, 4, dtype=torch.uint8)).num_images == 2
    with pytest.raises(InputError, match="rgb"):
        ImageBatch(torch.zeros(2, 4, 4, 4, dtype=torch.uint8))
    with pytest.raises(InputError, match="rgb"):
        ImageBatch(torch.zeros(2, 3, 4, 4))

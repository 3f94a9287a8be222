"""Result containers, palette, PLY / JSON / PNG outputs and overlays, checked against brute force."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from plyfile import PlyData

from odinseg.data.classes import scannet20
from odinseg.inference.outputs import (
    image_predictions,
    scene_predictions,
    write_image_outputs,
    write_instances_ply,
    write_semantic_ply,
)
from odinseg.inference.overlay import LEGEND_WIDTH, MASK_ALPHA, draw_instances
from odinseg.inference.palette import (
    NYU40_COLORS,
    UNASSIGNED_COLOR,
    class_color,
    class_colors,
    instance_colors,
)
from odinseg.inference.results import ImageInstances, SceneInstances


def random_result(seed: int = 0, num_points: int = 500, num_instances: int = 6,
                  views: int = 2, hw=(12, 16)) -> SceneInstances:
    """Overlapping random masks, unsorted scores, a random pixel -> point map."""
    g = torch.Generator().manual_seed(seed)
    points = torch.rand(num_points, 3, generator=g) * 4
    masks = torch.rand(num_instances, num_points, generator=g) < 0.3
    masks[-1] = False  # an empty mask
    label_ids = torch.tensor(scannet20().ids)[torch.randint(2, 20, (num_instances,), generator=g)]
    scores = torch.rand(num_instances, generator=g)
    semantic = torch.tensor(scannet20().ids)[torch.randint(0, 20, (num_points,), generator=g)]
    pixel_points = torch.randint(-1, num_points, (views, *hw), generator=g)
    return SceneInstances(points=points, masks=masks, label_ids=label_ids, scores=scores,
                          semantic=semantic, classes=scannet20(), pixel_points=pixel_points,
                          scene_id="scene_rand")


def brute_point_instance(result: SceneInstances, min_score: float) -> np.ndarray:
    out = np.full(result.num_points, -1)
    best = np.full(result.num_points, -np.inf)
    for k in range(result.num_instances):
        score = float(result.scores[k])
        if score < min_score:
            continue
        for m in np.nonzero(result.masks[k].numpy())[0]:
            if score > best[m]:
                best[m], out[m] = score, k
    return out


@pytest.mark.parametrize("min_score", [0.0, 0.4, 2.0])
def test_point_instance_is_highest_scoring_cover(min_score):
    result = random_result()
    np.testing.assert_array_equal(result.point_instance(min_score).numpy(),
                                  brute_point_instance(result, min_score))


def test_frame_masks_by_projection():
    result = random_result()
    pixel = result.pixel_points[1].numpy()
    masks = result.frame_masks(1).numpy()
    assert masks.shape == (result.num_instances, *pixel.shape)
    per_point = brute_point_instance(result, 0.3)
    index = result.frame_instance_map(1, 0.3).numpy()
    for i, j in np.ndindex(*pixel.shape):
        m = pixel[i, j]
        expected = np.zeros(result.num_instances, bool) if m < 0 else result.masks[:, m].numpy()
        np.testing.assert_array_equal(masks[:, i, j], expected)
        assert index[i, j] == (-1 if m < 0 else per_point[m])
        assert result.frame_semantic(1)[i, j] == (0 if m < 0 else result.semantic[m])


def test_boxes_and_predictions_json():
    result = random_result()
    data = json.loads(json.dumps(scene_predictions(result)))
    assert data["num_instances"] == result.num_instances and data["num_points"] == 500
    for k, item in enumerate(data["instances"]):
        mask = result.masks[k].numpy()
        assert item["id"] == k + 1 and item["num_points"] == int(mask.sum())
        assert item["label_id"] == int(result.label_ids[k])
        assert item["label"] == scannet20().name_of(item["label_id"])
        assert item["score"] == pytest.approx(float(result.scores[k]), abs=1e-5)
        if mask.any():
            inside = result.points.numpy()[mask]
            np.testing.assert_allclose(item["box"]["min"], inside.min(0), atol=1e-4)
            np.testing.assert_allclose(item["box"]["max"], inside.max(0), atol=1e-4)
        else:
            assert item["box"] is None
    assert sum(data["semantic_points"].values()) == 500


def test_filter_keeps_strong_instances():
    result = random_result()
    strong = result.filter(0.5)
    keep = result.scores >= 0.5
    assert strong.num_instances == int(keep.sum())
    torch.testing.assert_close(strong.masks, result.masks[keep])


def test_plys_round_trip(tmp_path):
    result = random_result()
    per_point = brute_point_instance(result, 0.2)
    ply = PlyData.read(str(write_instances_ply(result, tmp_path / "i.ply", min_score=0.2)))
    assert open(tmp_path / "i.ply", "rb").read(60).startswith(b"ply\nformat binary_little_endian 1.0")
    v = ply["vertex"]
    np.testing.assert_allclose(np.c_[v["x"], v["y"], v["z"]], result.points.numpy())
    np.testing.assert_array_equal(v["instance"], per_point + 1)
    np.testing.assert_array_equal(v["label"], result.semantic.numpy())
    rgb = np.c_[v["red"], v["green"], v["blue"]]
    palette = instance_colors(result.num_instances)
    for m in range(result.num_points):
        expected = UNASSIGNED_COLOR if per_point[m] < 0 else palette[per_point[m]]
        np.testing.assert_array_equal(rgb[m], expected)
    v = PlyData.read(str(write_semantic_ply(result, tmp_path / "s.ply")))["vertex"]
    rgb = np.c_[v["red"], v["green"], v["blue"]]
    for m in range(0, result.num_points, 37):
        assert tuple(rgb[m]) == class_color(int(result.semantic[m]))


def test_plys_carry_persistent_ids(tmp_path):
    """A streaming map's instances.ply / semantic.ply hold its persistent ids, not ranks."""
    import dataclasses

    result = random_result()
    ids = torch.tensor([41, 7, 3, 19, 5, 2])
    stream = dataclasses.replace(result, instance_ids=ids)
    per_point = brute_point_instance(stream, 0.2)
    expected = np.where(per_point >= 0, ids.numpy()[per_point], 0)
    for write in (write_instances_ply, write_semantic_ply):
        v = PlyData.read(str(write(stream, tmp_path / "p.ply", min_score=0.2)))["vertex"]
        np.testing.assert_array_equal(v["instance"], expected)


def test_palette():
    colors = instance_colors(40).astype(int)
    distances = np.abs(colors[:, None] - colors[None]).sum(-1) + np.eye(40, dtype=int) * 999
    assert distances.min() > 30, "instance colours too similar"
    assert (colors.max(1) - colors.min(1)).min() > 40, "an instance colour is greyish"
    assert class_color(5) == (188, 189, 34) and class_color(1) == (174, 199, 232)  # chair, wall
    assert len(NYU40_COLORS) == 41
    assert class_color(1191) == class_color(1191) and class_color(1191) != class_color(1190)
    np.testing.assert_array_equal(class_colors([0, 5, 5]), [UNASSIGNED_COLOR, (188, 189, 34)] * 1
                                  + [(188, 189, 34)])


def test_overlay_tints_masks_and_adds_legend():
    image = np.full((60, 80, 3), 100, np.uint8)
    index = np.full((60, 80), -1)
    index[5:30, 5:40] = 0
    index[35:58, 45:78] = 1
    drawn = draw_instances(image, index, ["chair 0.90", "table 0.50"])
    factor = 6  # 80 px wide -> upscaled to >= 480
    assert drawn.shape == (60 * factor, 80 * factor + LEGEND_WIDTH, 3)
    colors = instance_colors(2).astype(float)
    inside = drawn[8 * factor, 8 * factor].astype(float)  # inside mask 0, away from caption/outline
    np.testing.assert_allclose(inside, (1 - MASK_ALPHA) * 100 + MASK_ALPHA * colors[0], atol=1)
    np.testing.assert_array_equal(drawn[2 * factor, 60 * factor], [100, 100, 100])  # background
    legend = drawn[:, 80 * factor:]
    for c in colors:  # swatches in the legend
        assert (np.abs(legend.astype(float) - c).max(-1) < 1).sum() > 100


def test_image_outputs(tmp_path):
    g = torch.Generator().manual_seed(1)
    masks = torch.zeros(3, 20, 30, dtype=torch.bool)
    masks[0, 2:10, 3:12] = True
    masks[1, 5:18, 10:25] = True  # overlaps mask 0
    result = ImageInstances(masks=masks, label_ids=torch.tensor([5, 7, 3]),
                            scores=torch.tensor([0.4, 0.9, 0.1]),
                            semantic=torch.full((20, 30), 1), classes=scannet20(),
                            rgb=torch.randint(0, 256, (3, 20, 30), dtype=torch.uint8, generator=g))
    written = write_image_outputs(result, tmp_path, name="x.jpg", min_score=0.0)
    instances = cv2.imread(str(written["instances"]), cv2.IMREAD_UNCHANGED)
    assert instances.dtype == np.uint16
    expected = np.zeros((20, 30), int)
    expected[2:10, 3:12] = 1
    expected[5:18, 10:25] = 2  # higher score wins the overlap
    np.testing.assert_array_equal(instances, expected)
    data = json.loads(written["predictions"].read_text())
    assert [d["box"] for d in data["instances"]] == [[3, 2, 11, 9], [10, 5, 24, 17], None]
    assert data == image_predictions(result, "x.jpg")

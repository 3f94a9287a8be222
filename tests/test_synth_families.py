"""The apartment family (odinseg.data.synthetic.apartment): a valid scene of the same
benchmark (labels, doorways, interior walls, camera inside, ScanNet layout on disk), and the
built-in statistics separate it from the default room family: most of its instances are
never more than half visible in one frame.

Thresholds come from measured values (3 scenes per family, seed 0, 72x96, 30 frames, 4 cm
spacing): room never_half_visible 0.30 (pooled mean), median best visible fraction 0.63;
apartment 0.79 and 0.25, with margins of about half the gap."""

from __future__ import annotations

import numpy as np
import pytest

from odinseg.data.synthetic import SynthConfig, generate
from odinseg.data.synthetic.stats import scene_statistics, visible_fractions


def _stats(family: str) -> list[dict]:
    config = SynthConfig(family=family, num_frames=30, height=72, width=96, point_spacing=0.04)
    return [scene_statistics(generate(i, 0, config, threads=1).scene) for i in range(3)]


@pytest.fixture(scope="module")
def families():
    return {family: _stats(family) for family in ("room", "apartment")}


def _mean(rows, key):
    return float(np.mean([r[key] for r in rows]))


def test_statistics_separate_the_families(families):
    room, apartment = families["room"], families["apartment"]
    assert _mean(room, "never_half_visible") <= 0.45
    assert _mean(apartment, "never_half_visible") >= 0.6
    assert _mean(apartment, "never_half_visible") - _mean(room, "never_half_visible") >= 0.25
    assert _mean(room, "median_best_visible_fraction") >= 0.5
    assert _mean(apartment, "median_best_visible_fraction") <= 0.4
    assert _mean(apartment, "never_fully_in_frame") > _mean(room, "never_fully_in_frame")
    # close sweeps at equal frame count see each object in fewer views
    assert _mean(apartment, "mean_views_per_instance") < _mean(room, "mean_views_per_instance")
    for rows in families.values():
        for r in rows:
            assert 0.0 <= r["never_half_visible_seen_3"] <= 1.0


def test_an_apartment_is_a_valid_scene():
    from odinseg.data.synthetic.generator import scannet_intrinsics

    g = generate(4, 3, SynthConfig(family="apartment", num_frames=12, height=48, width=64, point_spacing=0.05),
                 threads=1)
    layout, scene = g.layout, g.scene
    assert layout.room_type == "apartment" and len(layout.rooms) >= 2
    assert len(layout.doorways) >= len(layout.rooms) - 1
    interior = [o for o in layout.objects if o.label == "wall"
                and all(layout.primitives[p].interior for p in o.primitives)]
    assert len(interior) >= len(layout.rooms) - 1  # walls between rooms (and partitions)
    positions = g.true_poses[:, :3, 3]
    assert (positions > 0).all() and (positions < layout.size).all()
    # the labels are the benchmark's and every labelled instance owns points
    ids = np.unique(scene.instance_points.numpy())
    assert set(ids[ids > 0].tolist()) == {o.instance for o in layout.objects if o.instance}
    assert set(np.unique(scene.semantic_points.numpy()).tolist()) <= {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12,
                                                                      14, 16, 24, 28, 33, 34, 36, 39}
    K = scene.intrinsics[0].numpy()
    assert K[0, 0] == pytest.approx(32.0 / np.tan(np.radians(45.0) / 2), rel=1e-5)
    assert K[0, 0] > scannet_intrinsics(48, 64)[0, 0]  # narrower than ScanNet's
    fractions = visible_fractions(scene)
    assert all(f.shape == (12,) and (0 <= f).all() and (f <= 1).all() for f in fractions.values())


def test_room_family_intrinsics_are_unchanged():
    from odinseg.data.synthetic.generator import scannet_intrinsics

    config = SynthConfig()
    assert config.family == "room" and config.horizontal_fov() is None
    np.testing.assert_array_equal(scannet_intrinsics(240, 320, None), scannet_intrinsics(240, 320))
    assert scannet_intrinsics(480, 640, 2 * np.degrees(np.arctan(320 / 577.870605)))[0, 0] == pytest.approx(577.870605)


def test_visible_fraction_of_a_hand_made_scene():
    """One 2x2 plane of points seen head-on filling the left half of the image: visible
    fraction 0.5 from the labels; a wrong depth reading hides it, a missing one does not."""
    import torch

    from odinseg.data.scene import Scene

    g = np.stack(np.meshgrid(np.linspace(-1, 1, 21), np.linspace(-1, 1, 21)), -1).reshape(-1, 2)
    points = np.concatenate([g, np.full((g.shape[0], 1), 2.0)], 1).astype(np.float32)
    K = np.array([[20.0, 0, 19.5], [0, 20.0, 19.5], [0, 0, 1]], np.float32)
    height = width = 40
    u = np.arange(width)
    inst = np.zeros((3, height, width), np.int64)
    inst[:, :, u < 20] = 1  # the left half of the image shows the instance
    depth = np.full((3, height, width), 2.0, np.float32)
    depth[1] = 3.0  # a reading 1 m behind: occluded in view 1
    depth[2] = 0.0  # no reading: the label decides
    scene = Scene(rgb=torch.zeros(3, 3, height, width, dtype=torch.uint8), depth=torch.from_numpy(depth),
                  intrinsics=torch.from_numpy(np.repeat(K[None], 3, 0)),
                  cam_to_world=torch.eye(4).repeat(3, 1, 1), semantic=torch.from_numpy(inst * 5),
                  instance=torch.from_numpy(inst), points=torch.from_numpy(points),
                  colors=torch.zeros(points.shape[0], 3, dtype=torch.uint8),
                  semantic_points=torch.full((points.shape[0],), 5), instance_points=torch.ones(points.shape[0],
                                                                                              dtype=torch.int64))
    fractions = visible_fractions(scene)[1]
    x = points[:, 0] / 2 * 20 + 19.5
    expected = float(np.mean(np.floor(x + 0.5) < 20))
    np.testing.assert_allclose(fractions, [expected, 0.0, expected])

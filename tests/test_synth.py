"""Synthetic benchmark: geometry of the renderer, labels, sensor switches, determinism.

Checked against analytic geometry and plain-numpy (un)projection, not against the renderer.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from odinseg.data.synthetic import (
    LayoutConfig,
    SensorConfig,
    SynthConfig,
    generate,
    generate_layout,
)
from odinseg.data.synthetic.appearance import Material
from odinseg.data.synthetic.generator import scannet_intrinsics
from odinseg.data.synthetic.layout import Layout, Primitive, SceneObject, boxes_overlap
from odinseg.data.synthetic.render import cast_rays_reference, cast_view, pixel_rays, render_view
from odinseg.data.synthetic.trajectory import handheld_trajectory, look_at
from odinseg.errors import InputError

SMALL_ROOM = LayoutConfig(room_size=(3.0, 4.0), min_objects=6, max_objects=12)


def small_config(**changes) -> SynthConfig:
    config = SynthConfig(num_frames=8, height=96, width=128, layout=SMALL_ROOM)
    for key, value in changes.items():
        setattr(config, key, value)
    return config


@pytest.fixture(scope="module")
def clean_scene():
    return generate(3, 11, small_config(sensor=SensorConfig.clean()))


# ----------------------------------------------------------------------------- hand-made rooms


def _plain(value: float) -> Material:
    color = np.full(3, value)
    return Material("plain", color, color)


def hand_layout(boxes: list[tuple], size=(4.0, 4.0, 3.0), cylinders: list[tuple] = ()) -> Layout:
    """A room shell plus objects; boxes (center, half, yaw), cylinders (center, radius, half height)."""
    lx, ly, lz = size
    t = 0.1
    shell = [((lx / 2, ly / 2, -t / 2), (lx / 2 + t, ly / 2 + t, t / 2), 5, "floor", 2),
             ((lx / 2, -t / 2, lz / 2), (lx / 2 + t, t / 2, lz / 2), 3, "wall", 1),
             ((lx + t / 2, ly / 2, lz / 2), (t / 2, ly / 2 + t, lz / 2), 0, "wall", 1),
             ((lx / 2, ly + t / 2, lz / 2), (lx / 2 + t, t / 2, lz / 2), 2, "wall", 1),
             ((-t / 2, ly / 2, lz / 2), (t / 2, ly / 2 + t, lz / 2), 1, "wall", 1)]
    primitives, objects = [], []
    for center, half, face, label, semantic in shell:
        objects.append(SceneObject(label, semantic, len(objects) + 1, -1, (0, 0, 0, 0, 0, 0, 0), [len(primitives)]))
        primitives.append(Primitive("box", np.array(center), np.array(half), 0.0, len(objects) - 1,
                                    _plain(0.6), np.zeros(3), tuple(i == face for i in range(6))))
    for kind, items in (("box", boxes), ("cylinder", cylinders)):
        for item in items:
            if kind == "box":
                center, half, yaw = item
                half = np.array(half, float)
            else:
                center, radius, half_height = item
                half, yaw = np.array([radius, radius, half_height]), 0.0
            objects.append(SceneObject("cabinet", 3, len(objects) + 1, -1,
                                       (center[0], center[1], half[0], half[1], yaw,
                                        center[2] - half[2], center[2] + half[2]), [len(primitives)]))
            primitives.append(Primitive(kind, np.array(center, float), half, yaw, len(objects) - 1,
                                        _plain(0.3), np.zeros(3)))
    return Layout(np.array(size), "test", primitives, objects, np.array([lx / 2, ly / 2, lz - 0.1]), 0.4)


def test_box_seen_head_on_has_exact_depth_and_outline():
    layout = hand_layout([((2.0, 2.7, 1.5), (0.4, 0.2, 0.3), 0.0)])
    K = scannet_intrinsics(120, 160)
    pose = look_at(np.array([2.0, 0.5, 1.5]), np.array([2.0, 3.0, 1.5]))
    view = render_view(layout, K, pose, 120, 160)
    # front face at y = 2.5, 2.0 m in front of the camera; it spans x 1.6..2.4, z 1.2..1.8
    u, v = np.meshgrid(np.arange(160), np.arange(120))
    x = (u - K[0, 2]) / K[0, 0] * 2.0
    y = (v - K[1, 2]) / K[1, 1] * 2.0
    inside = (np.abs(x) < 0.4 - 1e-6) & (np.abs(y) < 0.3 - 1e-6)
    outside = (np.abs(x) > 0.4 + 1e-6) | (np.abs(y) > 0.3 + 1e-6)
    assert inside.sum() > 100
    np.testing.assert_allclose(view.depth[inside], 2.0, atol=1e-9)
    assert (view.instance[inside] == 6).all() and (view.instance[outside] != 6).all()
    normals = view.normal[inside]
    np.testing.assert_allclose(normals, np.tile([0, -1.0, 0], (len(normals), 1)), atol=1e-9)
    # the wall behind: y = 4, depth 3.5 wherever the box does not cover
    wall = outside & (view.semantic == 1)
    np.testing.assert_allclose(view.depth[wall], 3.5, atol=1e-9)


def test_occlusion_order_is_nearest_first_whatever_the_list_order():
    near = ((2.0, 1.5, 1.5), (0.2, 0.1, 0.2), 0.0)
    far = ((2.1, 2.6, 1.5), (0.5, 0.1, 0.5), 0.3)
    K = scannet_intrinsics(90, 120)
    pose = look_at(np.array([2.0, 0.3, 1.5]), np.array([2.0, 3.0, 1.5]))
    a = render_view(hand_layout([near, far]), K, pose, 90, 120)
    b = render_view(hand_layout([far, near]), K, pose, 90, 120)
    near_a, near_b = a.instance == 6, b.instance == 7
    np.testing.assert_array_equal(near_a, near_b)
    assert near_a.sum() > 50
    np.testing.assert_allclose(a.depth[near_a], 1.5 - 0.1 - 0.3, atol=1e-9)
    np.testing.assert_array_equal(a.depth, b.depth)
    # the far box is visible around the near one, and always behind it
    far_a = a.instance == 7
    assert far_a.sum() > 50 and a.depth[far_a].min() > a.depth[near_a].max()


def test_cylinder_depth_and_normals():
    layout = hand_layout([], cylinders=[((2.0, 2.5, 1.0), 0.3, 1.0)])
    K = scannet_intrinsics(90, 120)
    pose = look_at(np.array([2.0, 0.5, 1.0]), np.array([2.0, 3.0, 1.0]))
    origin, dirs = pixel_rays(K, pose, 90, 120)
    hits = cast_view(layout, K, pose, 90, 120)
    hit = hits.primitive == 5
    points = origin + dirs[hit] * hits.t[hit, None]
    radial = np.hypot(points[:, 0] - 2.0, points[:, 1] - 2.5)
    side = np.abs(points[:, 2] - 1.0) < 1.0 - 1e-6
    np.testing.assert_allclose(radial[side], 0.3, atol=1e-9)
    expected = np.stack([points[side, 0] - 2.0, points[side, 1] - 2.5, 0 * radial[side]], 1) / 0.3
    np.testing.assert_allclose(hits.normal[hit][side], expected, atol=1e-9)
    centre = np.argmin(np.linalg.norm(dirs[hit] - pose[:3, 2], axis=1))
    assert abs(hits.t[hit][centre] - 1.7) < 1e-3


def test_fast_caster_matches_the_reference():
    layout = generate_layout(np.random.default_rng(5), SMALL_ROOM)
    poses = handheld_trajectory(layout, 4, np.random.default_rng(6))
    K = scannet_intrinsics(60, 80)
    for pose in poses:
        origin, dirs = pixel_rays(K, pose, 60, 80)
        fast = cast_view(layout, K, pose, 60, 80)
        ref = cast_rays_reference(layout, origin, dirs)
        np.testing.assert_allclose(fast.t, ref.t, rtol=0, atol=1e-9)
        differ = fast.primitive != ref.primitive
        # different winners only where two surfaces are at the same depth (touching faces)
        assert differ.mean() < 0.002
        np.testing.assert_allclose(fast.normal[~differ], ref.normal[~differ], atol=1e-9)


# ------------------------------------------------------------------------- generated scenes


def _unproject(depth, K, pose):
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
    return cam @ pose[:3, :3].T + pose[:3, 3], v, u


def test_unprojected_depth_lands_on_the_labelled_instance(clean_scene):
    scene = clean_scene.scene
    points = scene.points.numpy().astype(np.float64)
    instance_points = scene.instance_points.numpy()
    trees = {i: cKDTree(points[instance_points == i]) for i in np.unique(instance_points)}
    close = total = 0
    for view in range(scene.num_views):
        K = scene.intrinsics[view].double().numpy()
        pose = scene.cam_to_world[view].double().numpy()
        xyz, v, u = _unproject(scene.depth[view].numpy(), K, pose)
        labels = scene.instance[view].numpy()[v, u]
        for inst in np.unique(labels):
            distance, _ = trees[inst].query(xyz[labels == inst])
            close += int((distance < 0.02).sum())
            total += distance.shape[0]
    assert total > 0.9 * scene.num_views * scene.height * scene.width
    assert close / total >= 0.99


def test_projected_target_points_carry_the_pixels_instance(clean_scene):
    scene = clean_scene.scene
    points = scene.points.numpy().astype(np.float64)
    instance_points = scene.instance_points.numpy()
    agree = total = 0
    for view in range(scene.num_views):
        K = scene.intrinsics[view].double().numpy()
        pose = scene.cam_to_world[view].double().numpy()
        cam = (points - pose[:3, 3]) @ pose[:3, :3]
        front = cam[:, 2] > 0.05
        u = np.round(cam[front, 0] / cam[front, 2] * K[0, 0] + K[0, 2]).astype(int)
        v = np.round(cam[front, 1] / cam[front, 2] * K[1, 1] + K[1, 2]).astype(int)
        ok = (u >= 0) & (u < scene.width) & (v >= 0) & (v < scene.height)
        z, labels = cam[front, 2][ok], instance_points[front][ok]
        depth = scene.depth[view].numpy()[v[ok], u[ok]]
        visible = np.abs(depth - z) < 0.005
        agree += int((scene.instance[view].numpy()[v[ok], u[ok]][visible] == labels[visible]).sum())
        total += int(visible.sum())
    assert total > 1000
    assert agree / total >= 0.99


def test_camera_is_scannet_like_and_paths_are_handheld(clean_scene):
    K = clean_scene.scene.intrinsics[0].double().numpy()
    hfov = 2 * math.degrees(math.atan((clean_scene.scene.width / 2) / K[0, 0]))
    assert 57 < hfov < 59
    poses = clean_scene.true_poses
    size = clean_scene.layout.size
    heights = poses[:, 2, 3]
    assert (heights >= 1.15).all() and (heights <= 1.85).all()
    assert (poses[:, :2, 3] > 0.3).all() and (poses[:, :2, 3] < size[:2] - 0.3).all()
    assert (poses[:, 2, 2] < 0).all()  # looking down
    np.testing.assert_allclose(np.linalg.det(poses[:, :3, :3]), 1.0, atol=1e-9)
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert step.max() < 3.0


def test_layouts_do_not_interpenetrate_and_respect_counts():
    for seed in range(4):
        layout = generate_layout(np.random.default_rng(seed))
        objects = [o for o in layout.objects if o.label not in ("wall", "floor", "ceiling")]
        labelled = [o for o in objects if o.semantic]
        assert 8 <= len(labelled) <= 25
        assert all(0 < o.instance for o in labelled)
        for i, a in enumerate(objects):
            for b in objects[i + 1:]:
                assert not boxes_overlap(a.box, b.box), (a.label, b.label)
        # independent check on the primitives: points inside one object's solids are not
        # inside another object's solids
        rng = np.random.default_rng(seed)
        for obj in objects:
            for p in obj.primitives:
                prim = layout.primitives[p]
                local = rng.uniform(-0.98, 0.98, (40, 3)) * prim.half
                if prim.kind == "cylinder":
                    local = local[np.hypot(local[:, 0], local[:, 1]) < 0.98 * prim.half[0]]
                c, s = math.cos(prim.yaw), math.sin(prim.yaw)
                world = np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1],
                                  local[:, 2]], 1) + prim.center
                for other in layout.primitives:
                    if layout.objects[other.object_index] is obj:
                        continue
                    assert not other.contains(world, -1e-4).any(), (obj.label, layout.objects[other.object_index].label)


def test_same_seed_same_scene_and_independent_streams():
    config = small_config(num_frames=3, height=48, width=64, point_spacing=0.05)
    a, b = generate(2, 5, config), generate(2, 5, config)
    for name in ("rgb", "depth", "cam_to_world", "semantic", "instance", "points", "colors", "segments",
                 "instance_points"):
        assert np.array_equal(getattr(a.scene, name).numpy(), getattr(b.scene, name).numpy()), name
    other = generate(3, 5, config)
    assert other.scene.points.shape != a.scene.points.shape or not np.array_equal(other.scene.points, a.scene.points)
    # switching the sensor off changes neither the room nor the path nor the cloud
    clean = generate(2, 5, small_config(num_frames=3, height=48, width=64, point_spacing=0.05,
                                        sensor=SensorConfig.clean()))
    np.testing.assert_array_equal(clean.true_poses, a.true_poses)
    np.testing.assert_array_equal(clean.scene.points.numpy(), a.scene.points.numpy())
    np.testing.assert_array_equal(clean.scene.segments.numpy(), a.scene.segments.numpy())
    np.testing.assert_array_equal(clean.scene.instance.numpy(), a.scene.instance.numpy())


def _with_sensor(**settings) -> SynthConfig:
    sensor = SensorConfig.clean()
    for key, value in settings.items():
        setattr(sensor, key, value)
    return small_config(num_frames=4, height=72, width=96, sensor=sensor, point_spacing=0.08)


@pytest.fixture(scope="module")
def clean_small():
    return generate(1, 3, _with_sensor())


def test_clean_sensor_is_exact(clean_small):
    scene, layout = clean_small.scene, clean_small.layout
    np.testing.assert_array_equal(scene.cam_to_world.numpy(), clean_small.true_poses.astype(np.float32))
    for v in range(scene.num_views):
        view = render_view(layout, scannet_intrinsics(72, 96), clean_small.true_poses[v], 72, 96)
        expected = np.round(view.depth * 1000).astype(np.float32) / np.float32(1000)
        np.testing.assert_array_equal(scene.depth[v].numpy(), expected)


def test_depth_noise_grows_with_distance(clean_small):
    noisy = generate(1, 3, _with_sensor(depth_noise=1.0)).scene.depth.numpy()
    clean = clean_small.scene.depth.numpy()
    np.testing.assert_array_equal(noisy > 0, clean > 0)
    z = clean[clean > 0].astype(np.float64)
    error = (noisy[clean > 0] - z) / (0.0012 + 0.0019 * (z - 0.4) ** 2)
    assert 0.85 < error.std() < 1.15 and abs(error.mean()) < 0.1


def test_depth_holes_only_remove_readings(clean_small):
    holes = generate(1, 3, _with_sensor(grazing_angle_deg=75.0, edge_dropout=1.0, dropout=0.02)).scene.depth.numpy()
    clean = clean_small.scene.depth.numpy()
    kept = holes > 0
    np.testing.assert_array_equal(holes[kept], clean[kept])
    assert (clean > 0).mean() - kept.mean() > 0.02


def test_colour_noise_and_exposure(clean_small):
    clean = clean_small.scene.rgb.numpy().astype(np.float64)
    noisy = generate(1, 3, _with_sensor(color_noise=3.0)).scene.rgb.numpy().astype(np.float64)
    interior = (clean > 10) & (clean < 245)
    assert 2.5 < (noisy - clean)[interior].std() < 3.5
    exposed = generate(1, 3, _with_sensor(exposure_jitter=0.3, white_balance_jitter=0.1)).scene.rgb.numpy()
    ratio = exposed.reshape(4, 3, -1).astype(np.float64).mean(-1) / clean.reshape(4, 3, -1).mean(-1)
    assert ratio.std(axis=0).max() > 0.03  # brightness changes from frame to frame
    assert np.abs(ratio[:, 0] - ratio[:, 2]).max() > 0.01  # and the colour balance


def test_pose_noise_and_drift(clean_small):
    true = clean_small.true_poses
    drift = generate(1, 3, _with_sensor(pose_drift_m=0.01, pose_drift_deg=0.0)).scene.cam_to_world.numpy()
    error = np.linalg.norm(drift[:, :3, 3] - true[:, :3, 3], axis=1)
    np.testing.assert_allclose(drift[:, :3, :3], true[:, :3, :3], atol=1e-6)
    assert error.max() > 0.005 and error.max() < 0.1
    jitter = generate(1, 3, _with_sensor(pose_noise_deg=0.5)).scene.cam_to_world.numpy()
    angle = np.degrees(np.arccos(np.clip((np.einsum("vij,vij->v", jitter[:, :3, :3], true[:, :3, :3]) - 1) / 2, -1, 1)))
    assert 0.05 < angle.max() < 3.0
    np.testing.assert_allclose(jitter[:, :3, 3], true[:, :3, 3], atol=1e-6)


def test_default_sensor_is_mild(clean_small):
    scene = generate(1, 3, small_config(num_frames=4, height=72, width=96, point_spacing=0.08)).scene
    valid = (scene.depth > 0).float().mean().item()
    assert 0.85 < valid < (clean_small.scene.depth > 0).float().mean().item()
    error = (scene.cam_to_world[:, :3, 3] - clean_small.scene.cam_to_world[:, :3, 3]).norm(dim=1)
    assert error.max() < 0.05


@pytest.mark.parametrize("changes, match", [
    ({"num_frames": 0}, "frames: expected at least 1"),
    ({"height": -5}, "image size"),
    ({"width": 0}, "image size"),
    ({"frame_stride": 0}, "frame stride"),
    ({"point_spacing": -0.02}, "point spacing"),
    ({"layout": LayoutConfig(room_size=(-3.0, 4.0))}, "room size"),
    ({"layout": LayoutConfig(min_objects=0)}, "objects"),
])
def test_bad_configs_raise_one_line_errors(changes, match):
    with pytest.raises(InputError, match=match) as info:
        generate(0, 0, small_config(**changes))
    assert "\n" not in str(info.value)


def test_superpoints_rarely_cross_instances(clean_scene):
    from odinseg.data.synthetic.stats import segment_purity

    instance = clean_scene.scene.instance_points.numpy()
    raw = segment_purity(clean_scene.raw_segments, instance)
    # measured over 12 default scenes: 0.64% of segments, 0.10% of points
    assert raw["crossing_points"] < 0.01 and raw["crossing_segments"] < 0.03
    assert segment_purity(clean_scene.scene.segments.numpy(), instance)["crossing_segments"] == 0.0
    assert 200 < raw["num_segments"] < instance.shape[0] / 20

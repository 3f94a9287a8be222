"""The renderer's colour realism switches (docs/synthetic.md, "Realism"): each moves the frame
statistic it is for (odinseg.data.synthetic.realism, against the switch off on the same seeded
scene at 240x320), none changes depth, poses or labels, and with every switch off the scene is
byte-identical to the one recorded before the switches existed."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

from odinseg.data.synthetic import LayoutConfig, SensorConfig, SynthConfig
from odinseg.data.synthetic.generator import generate
from odinseg.data.synthetic.realism import edge_density, mean_saturation, rms_contrast, sharpness
from odinseg.errors import InputError

DIGESTS = Path(__file__).parent / "fixtures" / "synth_frames_digest.json"
SCENE, SEED = 2, 1000005


def _config(surface_detail: bool = False, **sensor) -> SynthConfig:
    return SynthConfig(num_frames=4, height=240, width=320, point_spacing=0.08,
                       layout=LayoutConfig(balance=True), sensor=SensorConfig(**sensor),
                       surface_detail=surface_detail)


@pytest.fixture(scope="module")
def scenes():
    """The same seeded scene with each switch on alone (and all off), 4 frames at 240x320."""
    variants = {"off": {}, "detail": {"surface_detail": True}, "blur": {"motion_blur": 0.02},
                "saturation": {"saturation": 1.3}, "cast": {"color_cast": 0.3}, "jpeg": {"jpeg_quality": 40},
                "all": {"surface_detail": True, "motion_blur": 0.02, "saturation": 1.2, "color_cast": 0.2,
                        "jpeg_quality": 90}}
    return {name: generate(SCENE, SEED, _config(**changes)).scene for name, changes in variants.items()}


def _frames(scene) -> np.ndarray:
    return scene.rgb.permute(0, 2, 3, 1).numpy()


def _statistic(scene, function) -> np.ndarray:
    return np.array([function(frame) for frame in _frames(scene)])


def test_every_switch_off_gives_the_recorded_scene():
    record = json.loads(DIGESTS.read_text())
    for entry in record["scenes"]:
        config = SynthConfig(num_frames=3, height=120, width=160, point_spacing=0.06,
                             layout=LayoutConfig(room_size=(3.0, 5.0), balance=True))
        scene = generate(entry["index"], entry["seed"], config).scene
        for name, digest in entry["sha256"].items():
            array = np.ascontiguousarray(getattr(scene, name).numpy())
            assert hashlib.sha256(array.tobytes()).hexdigest() == digest, (entry["index"], name)


def test_colour_switches_change_no_depth_pose_or_label(scenes):
    off = scenes["off"]
    for name, scene in scenes.items():
        for field in ("depth", "cam_to_world", "semantic", "instance", "points", "semantic_points",
                      "instance_points", "intrinsics"):
            assert np.array_equal(getattr(scene, field).numpy(), getattr(off, field).numpy()), (name, field)
        if name != "off":
            assert not np.array_equal(scene.rgb.numpy(), off.rgb.numpy()), name


def test_surface_detail_adds_fine_detail_and_contrast(scenes):
    off, on = scenes["off"], scenes["detail"]
    # every frame gets busier (measured per frame: sharpness 1.09-2.6x, contrast 1.07-1.3x, edge
    # density 1.1-3.4x)
    assert (_statistic(on, sharpness) > 1.05 * _statistic(off, sharpness)).all()
    assert (_statistic(on, rms_contrast) > 1.04 * _statistic(off, rms_contrast)).all()
    assert (_statistic(on, edge_density) > 1.05 * _statistic(off, edge_density)).all()
    # the target cloud sees the same surfaces: its colours change with the frames'
    assert not np.array_equal(on.colors.numpy(), off.colors.numpy())


def test_motion_blur_lowers_sharpness_and_edges(scenes):
    off, on = scenes["off"], scenes["blur"]
    # measured per frame: sharpness 0.10-0.27x, edge density 0.28-0.70x (a 4-frame loop: long steps)
    assert (_statistic(on, sharpness) < 0.4 * _statistic(off, sharpness)).all()
    assert (_statistic(on, edge_density) < 0.85 * _statistic(off, edge_density)).all()


def test_saturation_and_colour_cast_raise_saturation(scenes):
    # measured per frame: 1.24-1.26x with the gain 1.3, 1.25-1.8x with the cast 0.3
    off = _statistic(scenes["off"], mean_saturation)
    assert (_statistic(scenes["saturation"], mean_saturation) > 1.15 * off).all()
    assert (_statistic(scenes["cast"], mean_saturation) > 1.1 * off).all()
    # a gain about the luma leaves the luma (and so the contrast) as it was, up to rounding
    luma = np.array([0.299, 0.587, 0.114])
    np.testing.assert_allclose(_frames(scenes["saturation"]).astype(float) @ luma,
                               _frames(scenes["off"]).astype(float) @ luma, atol=3.0)


def test_jpeg_round_trip_loses_fine_detail(scenes):
    # quality 40, measured per frame: sharpness 0.45-0.91x (and ringing adds Canny edges, 1.05-3x)
    off, on = scenes["off"], scenes["jpeg"]
    assert (_statistic(on, sharpness) < 0.95 * _statistic(off, sharpness)).all()


def test_every_switch_together_closes_saturation_and_keeps_labels(scenes):
    off, on = scenes["off"], scenes["all"]
    assert np.median(_statistic(on, mean_saturation)) > np.median(_statistic(off, mean_saturation))
    assert np.array_equal(on.instance.numpy(), off.instance.numpy())


# ------------------------------------------------------------------ the pieces against references


def test_saturation_gain_scales_chroma_about_the_luma():
    from odinseg.data.synthetic.appearance import tone_map
    from odinseg.data.synthetic.sensor import sensor_color

    rng = np.random.default_rng(0)
    radiance = rng.uniform(0.05, 0.5, (480, 640, 3))
    display = tone_map(radiance.astype(np.float64)) * 255.0
    luma = display @ np.array([0.299, 0.587, 0.114])
    expected = np.clip(np.rint(luma[..., None] + 1.4 * (display - luma[..., None])), 0, 255)
    out = sensor_color(radiance, 1.0, np.ones(3), 0.0, rng, saturation=1.4)
    assert np.abs(out.astype(float) - expected).max() <= 1.0  # float32 pipeline vs float64 reference
    unchanged = sensor_color(radiance, 1.0, np.ones(3), 0.0, rng)
    assert np.array_equal(unchanged, sensor_color(radiance, 1.0, np.ones(3), 0.0, rng, saturation=1.0))


def test_colour_cast_is_warm_more_often_and_bounded():
    from odinseg.data.synthetic.sensor import color_cast

    rng = np.random.default_rng(1)
    gains = np.array([color_cast(rng, 0.3) for _ in range(4000)])
    log = np.log(gains)
    np.testing.assert_allclose(log[:, 0], -log[:, 2], atol=1e-12)  # red up = blue down
    assert log[:, 0].min() >= -0.15 - 1e-12 and log[:, 0].max() <= 0.3 + 1e-12
    assert np.abs(log[:, 1]).max() <= 0.09 + 1e-12
    assert (log[:, 0] > 0).mean() == pytest.approx(2 / 3, abs=0.03)  # U(-0.5, 1): warm 2/3 of scenes


def test_motion_blur_of_a_pure_rotation_spreads_a_line_over_the_swept_angle():
    from odinseg.data.synthetic.sensor import motion_blur

    h, w, fx = 480, 640, 577.87
    K = np.array([[fx, 0.0, 319.5], [0.0, fx, 239.5], [0.0, 0.0, 1.0]])
    radiance = np.zeros((h, w, 3))
    radiance[:, 320] = 1.0  # a bright vertical line one pixel wide
    depth = np.full((h, w), 2.0)
    angle, exposure = math.radians(10.0), 0.2
    step = np.eye(4)
    step[:3, :3] = [[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]]
    out = motion_blur(radiance, depth, K, step, exposure)
    row = out[240, :, 0]
    # a yaw of exposure * 10 degrees sweeps fx * tan(2 deg) = 20.2 px near the centre
    swept = fx * math.tan(exposure * angle)
    lit = np.count_nonzero(row > 0.5 / swept)  # above half the plateau of an even spread
    assert abs(lit - swept) <= 1.5
    assert row.sum() == pytest.approx(1.0, rel=0.05)  # the light is spread, not lost
    assert abs(np.average(np.arange(w), weights=row) - 320) < 1.0  # centred on the pose
    # no motion: the frame as it was
    np.testing.assert_allclose(motion_blur(radiance, depth, K, np.eye(4), exposure), radiance, atol=1e-6)


def test_motion_blur_of_a_sideways_step_follows_the_depth():
    from odinseg.data.synthetic.sensor import motion_blur

    h, w, fx = 240, 320, 288.9
    K = np.array([[fx, 0.0, 159.5], [0.0, fx, 119.5], [0.0, 0.0, 1.0]])
    radiance = np.zeros((h, w, 3))
    radiance[:, 100] = radiance[:, 220] = 1.0
    depth = np.full((h, w), 4.0)
    depth[:, :160] = 1.0  # the left line is 1 m away, the right one 4 m
    step = np.eye(4)
    step[0, 3] = 0.5  # half a metre sideways per pose step
    out = motion_blur(radiance, depth, K, step, 0.1)
    near, far = (np.count_nonzero(out[120, lo:hi, 0] > 1e-6) for lo, hi in ((0, 160), (160, 320)))
    # parallax: fx * 0.05 m / z = 14.4 px at 1 m, 3.6 px at 4 m
    assert 13 <= near <= 18 and 3 <= far <= 6


def test_jpeg_round_trip_matches_pillow_at_the_same_quality():
    import io

    from PIL import Image

    from odinseg.data.synthetic.sensor import jpeg_round_trip

    rng = np.random.default_rng(2)
    import cv2

    frame = cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (0, 0), 2.0)
    for quality in (40, 90):
        ours = jpeg_round_trip(frame, quality).astype(float)
        buffer = io.BytesIO()
        Image.fromarray(frame).save(buffer, format="JPEG", quality=quality, subsampling=2)
        pillow = np.asarray(Image.open(buffer).convert("RGB")).astype(float)
        assert np.abs(ours - pillow).mean() < 1.0  # two libjpeg builds: rounding differences only
        assert np.abs(ours - frame).mean() > 0.2  # and it is lossy


# ----------------------------------------------------------------------------- surface detail


def test_cell_random_is_deterministic_uniform_and_seeded():
    from odinseg.data.synthetic.detail import cell_random

    i, j = np.meshgrid(np.arange(-150, 150), np.arange(-150, 150), indexing="ij")
    values = cell_random(7, i, j)
    assert np.array_equal(values, cell_random(7, i, j))
    assert values.min() >= 0 and values.max() < 1
    assert values.mean() == pytest.approx(0.5, abs=0.01) and values.std() == pytest.approx(math.sqrt(1 / 12), abs=0.01)
    assert np.histogram(values, bins=10, range=(0, 1))[0].min() > 0.09 * values.size
    assert abs(np.corrcoef(values.ravel(), cell_random(8, i, j).ravel())[0, 1]) < 0.02
    assert abs(np.corrcoef(values[:-1].ravel(), values[1:].ravel())[0, 1]) < 0.02  # neighbours independent


def test_tile_grout_covers_its_analytic_share():
    from odinseg.data.synthetic.detail import SurfaceDetail, detail_albedo

    side, line = 0.3, 0.01
    detail = SurfaceDetail("tiles", 3, cell=(side, side), line=line, line_color=np.zeros(3), variation=0.1)
    rng = np.random.default_rng(3)
    local = np.column_stack([rng.uniform(-3, 3, 200_000), rng.uniform(-3, 3, 200_000), np.zeros(200_000)])
    base = np.full((local.shape[0], 3), 0.5)
    out = detail_albedo(detail, base, local)
    grout = (out == 0).all(axis=1)
    share = 1 - (1 - line / side) ** 2  # a line of width `line` along both edges of each cell
    assert grout.mean() == pytest.approx(share, abs=0.003)
    tiles = out[~grout, 0]
    assert tiles.min() >= 0.45 - 1e-12 and tiles.max() <= 0.55 + 1e-12  # 0.5 * (1 +- 0.1)
    # one tile, one tone
    cell = np.floor(local[:, :2] / side).astype(int)
    same = (cell[:, 0] == 2) & (cell[:, 1] == -4) & ~grout
    assert np.ptp(out[same, 0]) == 0


def test_books_stand_on_their_boards_and_papers_lie_on_the_top():
    from odinseg.data.synthetic.detail import SurfaceDetail, detail_albedo

    tops = np.array([-0.5, -0.1, 0.3])
    books = SurfaceDetail("books", 11, cell=(0.03, 0.03), line=0.003, shelf_z=tops, half=np.array([0.4, 0.005, 0.6]))
    x, z = np.meshgrid(np.linspace(-0.4, 0.4, 400), np.linspace(-0.7, 0.5, 600), indexing="ij")
    local = np.column_stack([x.ravel(), np.full(x.size, 0.005), z.ravel()])  # the panel's front face
    base = np.full((local.shape[0], 3), 0.25)
    out = detail_albedo(books, base, local)
    changed = (out != base).any(axis=1)
    back = local * np.array([1.0, -1.0, 1.0])  # the face against the wall shows the bare panel
    assert np.array_equal(detail_albedo(books, base, back), base)
    # nothing below the lowest board or above the top one; books reach 55-95% of their bay
    assert not changed[(local[:, 2] < tops[0]) | (local[:, 2] >= tops[-1])].any()
    for low, high in zip(tops[:-1], tops[1:]):
        bay = changed & (local[:, 2] >= low) & (local[:, 2] < high)
        assert bay.any()
        assert (local[bay, 2] - low).max() <= 0.95 * (high - low) + 1e-9
    papers = SurfaceDetail("papers", 5, half=np.array([0.5, 0.3, 0.02]), rects=np.array([[0.1, 0.0, 0.1, 0.05]]),
                           colors=np.array([[0.9, 0.9, 0.9]]))
    top = np.array([[0.15, 0.02, 0.02], [0.3, 0.0, 0.02]])  # inside / outside the rectangle
    side = np.array([[0.15, 0.02, 0.0]])  # inside its footprint, but on the side face
    grey = np.full((3, 3), 0.3)
    out = detail_albedo(papers, grey, np.concatenate([top, side]))
    np.testing.assert_array_equal(out, [[0.9] * 3, [0.3] * 3, [0.3] * 3])


def test_surface_detail_is_deterministic_per_scene():
    config = _config(surface_detail=True)
    config.num_frames = 2
    first, second = generate(SCENE, SEED, config).scene, generate(SCENE, SEED, config).scene
    assert np.array_equal(first.rgb.numpy(), second.rgb.numpy())
    other = generate(SCENE + 6, SEED, config).scene  # another room of the same type
    assert not np.array_equal(first.rgb.numpy(), other.rgb.numpy())


# ------------------------------------------------------------------------------------ the CLI


def test_synth_cli_colour_switches():
    import argparse

    from odinseg.cli import synth

    parser = argparse.ArgumentParser()
    synth.add_arguments(parser)
    config = synth.config_from_args(parser.parse_args(
        ["--out", "x", "--surface-detail", "--motion-blur", "0.02", "--saturation", "1.2", "--color-cast", "0.2",
         "--jpeg-quality", "90"]))
    assert config.surface_detail
    sensor = config.sensor
    assert (sensor.motion_blur, sensor.saturation, sensor.color_cast, sensor.jpeg_quality) == (0.02, 1.2, 0.2, 90)
    default = synth.config_from_args(parser.parse_args(["--out", "x"]))
    assert not default.surface_detail
    d = default.sensor
    assert (d.motion_blur, d.saturation, d.color_cast, d.jpeg_quality) == (0.0, 1.0, 0.0, 0)
    for flag, value, match in (("--motion-blur", "1.5", r"motion blur \(--motion-blur\): expected"),
                               ("--saturation", "-1", r"saturation \(--saturation\): expected"),
                               ("--color-cast", "2", r"colour cast \(--color-cast\): expected"),
                               ("--jpeg-quality", "101", r"jpeg quality \(--jpeg-quality\): expected 1-100")):
        with pytest.raises(InputError, match=match):
            synth.config_from_args(parser.parse_args(["--out", "x", flag, value]))

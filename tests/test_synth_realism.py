"""Frame statistics of odinseg.data.synthetic.realism against analytic values, at 480x640."""

import math

import numpy as np
import pytest

from odinseg.data.synthetic.realism import (
    depth_hole_fraction,
    depth_noise_by_range,
    edge_density,
    frame_statistics,
    mean_saturation,
    rms_contrast,
    sharpness,
)

H, W = 480, 640


def test_hole_fraction_counts_zero_and_non_finite_depth():
    depth = np.full((H, W), 2.0)
    depth[:10] = 0.0
    depth[10:15] = np.nan
    depth[15, :40] = np.inf
    depth[16, :20] = -1.0
    assert depth_hole_fraction(depth) == pytest.approx((15 * W + 40 + 20) / (H * W), abs=0)


@pytest.mark.parametrize("sigma", [0.002, 0.006])
def test_depth_noise_recovers_the_std_of_independent_noise_on_a_slanted_plane(sigma):
    rng = np.random.default_rng(0)
    u = np.arange(W)[None, :]
    plane = np.broadcast_to(1.2 + 0.0008 * u, (H, W))  # 1.2 .. 1.71 m: one bin, slanted
    noise = depth_noise_by_range(plane + rng.normal(0, sigma, (H, W)))
    assert noise["1-2"] == pytest.approx(sigma, rel=0.03)
    assert math.isnan(noise["0.5-1"]) and math.isnan(noise["3-5"])  # no samples there


def test_depth_noise_ignores_holes_and_steps():
    rng = np.random.default_rng(1)
    depth = 2.5 + rng.normal(0, 0.003, (H, W))
    depth[:, ::7] = 0.0  # holes break the triples
    depth[:, 300:] += 0.4  # a step: residuals of 0.2 m, left out by max_jump
    assert depth_noise_by_range(depth)["2-3"] == pytest.approx(0.003, rel=0.05)


def test_contrast_and_saturation_of_known_images():
    half = np.zeros((H, W, 3), np.uint8)
    half[:, W // 2:] = 255
    assert rms_contrast(half) == pytest.approx(0.5, abs=1e-12)
    assert mean_saturation(half) == 0.0  # black and white: no saturation (black counts 0)
    red = np.zeros((H, W, 3), np.uint8)
    red[..., 0] = 200
    assert mean_saturation(red) == pytest.approx(1.0)
    tint = np.full((H, W, 3), (200, 100, 50), np.uint8)
    assert mean_saturation(tint) == pytest.approx(150 / 200)
    assert rms_contrast(tint) == pytest.approx(0.0, abs=1e-12)


def test_edge_density_of_stripes_is_one_line_per_boundary():
    stripes = np.zeros((H, W, 3), np.uint8)
    for start in range(0, W, 16):
        stripes[:, start:start + 8] = 255
    boundaries = 2 * (W // 16) - 1
    # Canny thins each boundary to a one-pixel line over the full height
    assert edge_density(stripes) == pytest.approx(boundaries / W, rel=0.05)
    assert edge_density(np.full((H, W, 3), 90, np.uint8)) == 0.0


def test_sharpness_of_white_noise_and_blur():
    import cv2

    rng = np.random.default_rng(2)
    gray = np.clip(np.rint(128 + rng.normal(0, 20, (H, W))), 0, 255)
    rgb = np.repeat(gray[..., None], 3, axis=2).astype(np.uint8)
    # 4-neighbour Laplacian weights 1,1,1,1,-4: variance 20 x the pixel variance
    assert sharpness(rgb) == pytest.approx(20 * gray.var(), rel=0.02)
    assert sharpness(cv2.GaussianBlur(rgb, (0, 0), 1.5)) < 0.05 * sharpness(rgb)


def test_frame_statistics_names_every_statistic_and_refuses_wrong_shapes():
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    stats = frame_statistics(rgb, np.full((H, W), 1.5))
    assert {"depth_holes", "rms_contrast", "saturation", "edge_density", "sharpness",
            "depth_noise_1-2m"} <= set(stats)
    with pytest.raises(ValueError, match=r"rgb: expected \[H,W,3\]"):
        rms_contrast(rgb[..., 0])


def test_depth_noise_of_stepped_depth_counts_the_steps():
    # a sensor quantising in 1 cm steps (as Kinect's disparity does at 2-3 m): a median of the
    # residuals would be 0 on the flat runs; the rms sees noise and steps, sqrt(s^2 + q^2/12)
    rng = np.random.default_rng(4)
    plane = 2.2 + 0.0003 * np.arange(W)[None, :] + 0.0011 * np.arange(H)[:, None]
    stepped = np.round((plane + rng.normal(0, 0.002, (H, W))) / 0.01) * 0.01
    assert depth_noise_by_range(stepped)["2-3"] == pytest.approx(math.sqrt(0.002 ** 2 + 0.01 ** 2 / 12), rel=0.1)


# ----------------------------------------------------------------------------- the projector shadow


def test_projector_shadow_equals_a_ray_cast_behind_a_near_box():
    from odinseg.data.synthetic.sensor import projector_shadow

    fx, cx, baseline = 525.0, 319.5, 0.075
    depth = np.full((H, W), 3.0)  # a wall at 3 m ...
    depth[100:300, 300:400] = 1.0  # ... and the front face of a box at 1 m
    shadow = projector_shadow(depth, fx, baseline)
    # reference: the segment from the projector (baseline, 0, 0) to each wall point crosses
    # z = 1 m at x = b + (X - b) / 3; it is blocked when that lies on the box's face
    u = np.arange(W)
    x_wall = (u - cx) * 3.0 / fx
    x_cross = baseline + (x_wall - baseline) / 3.0
    face = ((299.5 - cx) / fx, (399.5 - cx) / fx)  # the face's extent at 1 m (pixel edges)
    blocked = (x_cross > face[0]) & (x_cross < face[1]) & ((u < 300) | (u >= 400))
    np.testing.assert_array_equal(shadow[200], blocked)
    # fx b (1/1 - 1/3) = 26.25 px wide, on the box's left only; no shadow on rows without the box
    assert blocked.sum() == 26 and blocked[274:300].all()
    assert not shadow[:100].any() and not shadow[300:].any()


def test_projector_shadow_switch_adds_holes_and_only_removes_readings():
    from odinseg.data.synthetic import LayoutConfig, SensorConfig, SynthConfig
    from odinseg.data.synthetic.generator import generate

    def scene(baseline):
        sensor = SensorConfig.clean()
        sensor.projector_baseline_m = baseline
        config = SynthConfig(num_frames=4, height=96, width=128, sensor=sensor,
                             layout=LayoutConfig(room_size=(3.0, 4.0), min_objects=6, max_objects=10))
        return generate(2, 5, config).scene.depth.numpy()

    plain, shadowed = scene(0.0), scene(0.075)
    kept = shadowed > 0
    np.testing.assert_array_equal(shadowed[kept], plain[kept])
    holes = [depth_hole_fraction(d) for d in (plain, shadowed)]
    assert holes[1] > holes[0] + 0.005  # the statistic the switch moves


def test_registration_border_blanks_exactly_its_bands():
    from odinseg.data.synthetic.sensor import (
        KINECT_REGISTRATION_BORDER,
        SensorConfig,
        border_mask,
        sensor_depth,
    )

    mask = border_mask((H, W), KINECT_REGISTRATION_BORDER)
    expected = np.zeros((H, W), bool)
    expected[:, :6], expected[:, W - 34:], expected[:12], expected[H - 8:] = True, True, True, True
    np.testing.assert_array_equal(mask, expected)  # 6 / 34.5 -> 34 / 11.5 -> 12 / 8.5 -> 8 pixels
    assert not border_mask((H, W), (0.0, 0.0, 0.0, 0.0)).any()
    sensor = SensorConfig.clean()
    sensor.registration_border = KINECT_REGISTRATION_BORDER
    depth = np.full((H, W), 2.0)
    out = sensor_depth(depth, np.ones((H, W)), np.random.default_rng(0), sensor)
    np.testing.assert_array_equal(out == 0, expected)
    assert depth_hole_fraction(out) == pytest.approx(expected.mean())


def test_synth_cli_realism_switches():
    import argparse

    from odinseg.cli import synth
    from odinseg.data.synthetic.sensor import KINECT_REGISTRATION_BORDER
    from odinseg.errors import InputError

    parser = argparse.ArgumentParser()
    synth.add_arguments(parser)
    config = synth.config_from_args(parser.parse_args(["--out", "x", "--projector-shadow", "0.075",
                                                       "--registration-border"]))
    assert config.sensor.projector_baseline_m == 0.075
    assert config.sensor.registration_border == KINECT_REGISTRATION_BORDER
    default = synth.config_from_args(parser.parse_args(["--out", "x"]))
    assert default.sensor.projector_baseline_m == 0.0 and default.sensor.registration_border is None
    with pytest.raises(InputError, match="--projector-shadow: expected a baseline in metres >= 0"):
        synth.config_from_args(parser.parse_args(["--out", "x", "--projector-shadow", "-1"]))

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from odinseg.errors import InputError
from odinseg.model.pixel_decoder import (
    PixelDecoder,
    PixelDecoderConfig,
    encoder_reference_points,
    sine_position_encoding_2d,
)

IN_CHANNELS = {"res2": 8, "res3": 12, "res4": 16, "res5": 20}
TINY = PixelDecoderConfig(dim=16, mask_dim=12, num_layers=2, num_heads=2, num_points=2,
                          ffn_dim=32, norm_groups=4)


def tiny_features(batch=2, H=64, W=96, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return {
        name: torch.randn(batch, channels, H // stride, W // stride, generator=generator)
        for (name, channels), stride in zip(IN_CHANNELS.items(), (4, 8, 16, 32))
    }


def test_shapes_of_encoder_and_output():
    torch.manual_seed(0)
    decoder = PixelDecoder(TINY, IN_CHANNELS)
    features = tiny_features()
    maps = decoder.forward_encoder(features)
    assert [tuple(m.shape) for m in maps] == [(2, 16, 2, 3), (2, 16, 4, 6), (2, 16, 8, 12)]
    upsampled = torch.randn(2, 16, 16, 24)
    mask_features = decoder.forward_output(features["res2"], upsampled)
    assert mask_features.shape == (2, 12, 16, 24)
    mask_features_2d, multi_scale = decoder(features)
    assert mask_features_2d.shape == (2, 12, 16, 24)
    for a, b in zip(multi_scale, maps):
        torch.testing.assert_close(a, b)


def test_forward_is_encoder_bilinear_output():
    torch.manual_seed(0)
    decoder = PixelDecoder(TINY, IN_CHANNELS).eval()
    features = tiny_features()
    maps = decoder.forward_encoder(features)
    upsampled = F.interpolate(maps[-1], size=(16, 24), mode="bilinear", align_corners=False)
    expected = decoder.mask_features(
        decoder.output_conv(decoder.lateral(features["res2"]) + upsampled)
    )
    torch.testing.assert_close(decoder(features)[0], expected)


def test_zero_encoder_layers_returns_projections():
    decoder = PixelDecoder(PixelDecoderConfig(dim=16, num_layers=0, norm_groups=4), IN_CHANNELS)
    features = tiny_features()
    maps = decoder.forward_encoder(features)
    for name, level_map in zip(("res5", "res4", "res3"), maps):
        torch.testing.assert_close(level_map, decoder.input_proj[name](features[name]))


def test_views_are_independent():
    """Each image (view) is decoded on its own: batching must not mix them."""
    torch.manual_seed(0)
    decoder = PixelDecoder(TINY, IN_CHANNELS).eval()
    features = tiny_features(batch=3)
    together = decoder(features)[0]
    alone = decoder({k: v[1:2] for k, v in features.items()})[0]
    torch.testing.assert_close(together[1:2], alone, rtol=1e-5, atol=1e-5)


def test_every_parameter_gets_a_gradient():
    torch.manual_seed(0)
    decoder = PixelDecoder(TINY, IN_CHANNELS)
    # at init the offset/weight projections are zero, so queries (and with them the
    # positions and level embedding) get no gradient yet: move them off zero first
    for layer in decoder.encoder:
        layer.self_attn.sampling_offsets.weight.data.normal_(0, 0.1)
        layer.self_attn.attention_weights.weight.data.normal_(0, 0.1)
    features = tiny_features()
    mask_features, multi_scale = decoder(features)
    (mask_features.square().mean() + sum(m.square().mean() for m in multi_scale)).backward()
    for name, parameter in decoder.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name


def test_runs_in_fp32_under_autocast():
    torch.manual_seed(0)
    decoder = PixelDecoder(TINY, IN_CHANNELS).eval()
    features = tiny_features()
    reference = decoder(features)[0]
    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        half_features = {k: v.bfloat16() for k, v in features.items()}
        out, maps = decoder({k: v.float() for k, v in half_features.items()})
        out_bf16_inputs = decoder(half_features)[0]
    assert out.dtype == torch.float32 and all(m.dtype == torch.float32 for m in maps)
    assert out_bf16_inputs.dtype == torch.float32
    torch.testing.assert_close(out, decoder({k: v.float() for k, v in half_features.items()})[0])
    assert (out - reference).abs().max() < 0.1  # only the bf16 rounding of the inputs differs


def test_output_conv_kernel_options():
    one = PixelDecoder(TINY, IN_CHANNELS)
    assert one.output_conv[0].weight.shape == (16, 16, 1, 1) and one.output_conv[0].bias is not None
    three = PixelDecoder(PixelDecoderConfig(**{**TINY.__dict__, "output_conv_kernel": 3}), IN_CHANNELS)
    assert three.output_conv[0].weight.shape == (16, 16, 3, 3) and three.output_conv[0].bias is None
    features = tiny_features()
    assert three(features)[0].shape == (2, 12, 16, 24)


def test_default_config_is_paper_sized():
    cfg = PixelDecoderConfig()
    assert (cfg.dim, cfg.num_layers, cfg.num_heads, cfg.num_points, cfg.ffn_dim) == (256, 6, 8, 4, 1024)
    decoder = PixelDecoder(cfg, {"res2": 256, "res3": 512, "res4": 1024, "res5": 2048})
    layer = decoder.encoder[0]
    assert layer.self_attn.sampling_offsets.out_features == 8 * 3 * 4 * 2
    assert layer.linear1.out_features == 1024


def test_sine_position_encoding_matches_formula():
    dim, H, W = 8, 3, 5
    pos = sine_position_encoding_2d(2, H, W, dim, dtype=torch.float64)
    assert pos.shape == (2, dim, H, W)
    half = dim // 2
    for i in range(H):
        for j in range(W):
            for axis, coordinate, size in ((0, i, H), (1, j, W)):
                value = (coordinate + 1) / (size + 1e-6) * 2 * math.pi
                for k in range(half):
                    frequency = 10000.0 ** (2 * (k // 2) / half)
                    expected = math.sin(value / frequency) if k % 2 == 0 else math.cos(value / frequency)
                    assert pos[1, axis * half + k, i, j].item() == pytest.approx(expected, abs=1e-5)


def test_reference_points_are_pixel_centres():
    points = encoder_reference_points([(2, 3), (1, 2)])
    expected = torch.tensor([
        [1 / 6, 1 / 4], [3 / 6, 1 / 4], [5 / 6, 1 / 4], [1 / 6, 3 / 4], [3 / 6, 3 / 4], [5 / 6, 3 / 4],
        [1 / 4, 1 / 2], [3 / 4, 1 / 2],
    ])
    torch.testing.assert_close(points, expected)


def test_bad_inputs_raise_input_error():
    with pytest.raises(InputError, match="in_channels"):
        PixelDecoder(TINY, {"res3": 4, "res4": 4, "res5": 4})
    with pytest.raises(InputError, match="norm_groups"):
        PixelDecoder(PixelDecoderConfig(dim=18, norm_groups=4), IN_CHANNELS)
    with pytest.raises(InputError, match="output_conv_kernel"):
        PixelDecoder(PixelDecoderConfig(dim=16, norm_groups=4, output_conv_kernel=5), IN_CHANNELS)
    decoder = PixelDecoder(TINY, IN_CHANNELS)
    features = tiny_features()
    with pytest.raises(InputError, match="res4"):
        decoder.forward_encoder({k: v for k, v in features.items() if k != "res4"})
    with pytest.raises(InputError, match="res5"):
        decoder.forward_encoder({**features, "res5": torch.randn(2, 7, 2, 3)})
    with pytest.raises(InputError, match="batch"):
        decoder.forward_encoder({**features, "res5": torch.randn(1, 20, 2, 3)})
    with pytest.raises(InputError, match="upsampled"):
        decoder.forward_output(features["res2"], torch.randn(2, 16, 8, 12))

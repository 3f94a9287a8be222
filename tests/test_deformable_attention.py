from __future__ import annotations

import math

import pytest
import torch

from odinseg.errors import InputError
from odinseg.model import deformable_attention
from odinseg.model.deformable_attention import (
    DEFORMABLE_SAMPLERS,
    MSDeformAttn,
    default_sampler,
    ms_deform_attn_sample,
)

SAMPLERS = sorted(DEFORMABLE_SAMPLERS)


def bilinear_zero_padded(image: torch.Tensor, x: float, y: float) -> torch.Tensor:
    """image: [D,H,W]; (x, y) normalised with pixel centres at (j+0.5)/W -> [D]."""
    D, H, W = image.shape
    px, py = x * W - 0.5, y * H - 0.5
    x0, y0 = math.floor(px), math.floor(py)
    out = torch.zeros(D, dtype=image.dtype)
    for dy in (0, 1):
        for dx in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            weight = (1 - abs(px - xi)) * (1 - abs(py - yi))
            if 0 <= xi < W and 0 <= yi < H:
                out += weight * image[:, yi, xi]
    return out


def loop_reference(value, shapes, locations, weights):
    """Plain loops over batch, query, head, level, point: value [B,S,M,D] -> [B,Q,M*D]."""
    B, S, M, D = value.shape
    _, Q, _, L, P, _ = locations.shape
    starts = [0]
    for h, w in shapes:
        starts.append(starts[-1] + h * w)
    out = torch.zeros(B, Q, M, D, dtype=value.dtype)
    for b in range(B):
        for q in range(Q):
            for m in range(M):
                for level, (h, w) in enumerate(shapes):
                    image = value[b, starts[level] : starts[level + 1], m].T.reshape(D, h, w)
                    for p in range(P):
                        x, y = locations[b, q, m, level, p].tolist()
                        out[b, q, m] += weights[b, q, m, level, p] * bilinear_zero_padded(image, x, y)
    return out.reshape(B, Q, M * D)


SHAPES = [(2, 3), (4, 5), (7, 6)]


def random_inputs(generator, B=2, Q=5, M=2, D=3, P=3):
    S = sum(h * w for h, w in SHAPES)
    value = torch.randn(B, S, M, D, generator=generator, dtype=torch.float64)
    # include locations outside the map (zero padding) and near borders
    locations = torch.rand(B, Q, M, len(SHAPES), P, 2, generator=generator, dtype=torch.float64)
    locations = locations * 1.4 - 0.2
    weights = torch.rand(B, Q, M, len(SHAPES), P, generator=generator, dtype=torch.float64)
    return value, locations, weights


@pytest.mark.parametrize("impl", SAMPLERS)
def test_sampling_matches_loop_reference_float64(impl):
    generator = torch.Generator().manual_seed(0)
    value, locations, weights = random_inputs(generator)
    fast = ms_deform_attn_sample(value, SHAPES, locations, weights, impl=impl)
    reference = loop_reference(value, SHAPES, locations, weights)
    torch.testing.assert_close(fast, reference, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("impl", SAMPLERS)
def test_sampling_at_pixel_centre_returns_that_pixel(impl):
    value = torch.arange(2 * 3 * 4, dtype=torch.float64).view(1, 12, 1, 2)  # level 3x4, D=2
    i, j = 1, 2
    location = torch.tensor([(j + 0.5) / 4, (i + 0.5) / 3], dtype=torch.float64)
    locations = location.view(1, 1, 1, 1, 1, 2)
    weights = torch.ones(1, 1, 1, 1, 1, dtype=torch.float64)
    out = ms_deform_attn_sample(value, [(3, 4)], locations, weights, impl=impl)
    torch.testing.assert_close(out[0, 0], value[0, i * 4 + j, 0])


@pytest.mark.parametrize("impl", SAMPLERS)
@pytest.mark.parametrize("where", [3.0, -2.5, 1e30, -1e30])
def test_sampling_far_outside_is_zero(impl, where):
    value = torch.randn(1, 6, 1, 2, dtype=torch.float64)
    locations = torch.full((1, 1, 1, 1, 1, 2), where, dtype=torch.float64)
    locations[..., 1] = 0.5  # only x outside: every tap must still read zero
    weights = torch.ones(1, 1, 1, 1, 1, dtype=torch.float64)
    out = ms_deform_attn_sample(value, [(2, 3)], locations, weights, impl=impl)
    assert torch.count_nonzero(out) == 0


def test_gathered_matches_grid_sample_on_non_finite_locations():
    value = torch.randn(1, 6, 1, 2)
    for bad in (float("nan"), float("inf"), -float("inf")):
        locations = torch.tensor([bad, 0.5]).view(1, 1, 1, 1, 1, 2)
        weights = torch.ones(1, 1, 1, 1, 1)
        outs = [ms_deform_attn_sample(value, [(2, 3)], locations, weights, impl=impl) for impl in SAMPLERS]
        torch.testing.assert_close(outs[0], outs[1], equal_nan=True)


def _user_size_inputs(dtype):
    """The encoder's levels of a 480x640 image (strides 32, 16, 8), 4 heads of 32, 4 points,
    offsets of a few pixels around every token's centre (some leave the map)."""
    shapes = [(15, 20), (30, 40), (60, 80)]
    generator = torch.Generator().manual_seed(3)
    B, M, D, P = 1, 4, 32, 4
    S = sum(h * w for h, w in shapes)
    value = torch.randn(B, S, M, D, generator=generator, dtype=dtype)
    reference = torch.cat([torch.stack(torch.meshgrid((torch.arange(h) + 0.5) / h, (torch.arange(w) + 0.5) / w,
                                                      indexing="ij")[::-1], -1).reshape(-1, 2)
                           for h, w in shapes]).to(dtype)  # [S,2] (x, y)
    size = torch.tensor([[w, h] for h, w in shapes], dtype=dtype)  # [L,2]
    offsets = 4 * torch.randn(B, S, M, len(shapes), P, 2, generator=generator, dtype=dtype)
    locations = reference[None, :, None, None, None, :] + offsets / size[:, None, :]
    weights = torch.rand(B, S, M, len(shapes), P, generator=generator, dtype=dtype)
    weights = weights / weights.sum((-1, -2), keepdim=True)
    return value, shapes, locations, weights


def test_gathered_matches_grid_sample_at_user_size():
    """480x640: the gathered sampler equals grid_sample in float64 to 1e-12; in float32 both
    stay within 1e-5 of the largest output of float64 and of each other (float32 locations,
    and the two ways of turning them into pixels, move a sample by up to ~1e-5 pixel)."""
    value, shapes, locations, weights = _user_size_inputs(torch.float64)
    assert ((locations < 0) | (locations > 1)).any()
    reference = ms_deform_attn_sample(value, shapes, locations, weights, impl="grid_sample")
    torch.testing.assert_close(ms_deform_attn_sample(value, shapes, locations, weights, impl="gathered"),
                               reference, rtol=0, atol=1e-12)
    scale = float(reference.abs().max())
    inputs32 = (value.float(), shapes, locations.float(), weights.float())
    outs = {impl: ms_deform_attn_sample(*inputs32, impl=impl).double() for impl in SAMPLERS}
    torch.testing.assert_close(outs["gathered"], outs["grid_sample"], rtol=0, atol=1e-5 * scale)
    for out in outs.values():
        torch.testing.assert_close(out, reference, rtol=0, atol=1e-5 * scale)


def test_gathered_int64_rows_match(monkeypatch):
    """Tables too large for int32 rows switch to int64 indices (forced here)."""
    generator = torch.Generator().manual_seed(4)
    value, locations, weights = random_inputs(generator)
    expected = ms_deform_attn_sample(value, SHAPES, locations, weights, impl="gathered")
    monkeypatch.setattr(deformable_attention, "_INT32_ROWS", 0)
    torch.testing.assert_close(ms_deform_attn_sample(value, SHAPES, locations, weights, impl="gathered"),
                               expected, rtol=0, atol=0)


def test_default_sampler_gathers_without_gradients_only():
    assert default_sampler(needs_grad=False) == "gathered"
    assert default_sampler(needs_grad=True) == "grid_sample"
    with pytest.raises(InputError, match="impl"):
        ms_deform_attn_sample(torch.randn(1, 6, 1, 2), [(2, 3)], torch.rand(1, 1, 1, 1, 1, 2),
                              torch.ones(1, 1, 1, 1, 1), impl="cuda")
    with pytest.raises(InputError, match="impl"):
        MSDeformAttn(dim=8, num_heads=2, impl="cuda")


@pytest.mark.parametrize("impl", SAMPLERS)
def test_sampling_gradcheck(impl):
    generator = torch.Generator().manual_seed(1)
    value, locations, weights = random_inputs(generator, B=1, Q=2, M=1, D=2, P=2)
    value.requires_grad_(True)
    weights.requires_grad_(True)
    locations.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda v, loc, w: ms_deform_attn_sample(v, SHAPES, loc, w, impl=impl), (value, locations, weights)
    )


@pytest.mark.parametrize("impl", [None, *SAMPLERS])
def test_module_matches_reference_composition(impl):
    torch.manual_seed(0)
    attn = MSDeformAttn(dim=8, num_levels=3, num_heads=2, num_points=3, impl=impl).double()
    for parameter in attn.parameters():  # move off the structured init
        parameter.data.normal_(0, 0.3)
    B, Q = 2, 4
    S = sum(h * w for h, w in SHAPES)
    query = torch.randn(B, Q, 8, dtype=torch.float64)
    reference = torch.rand(B, Q, 3, 2, dtype=torch.float64)
    value_input = torch.randn(B, S, 8, dtype=torch.float64)
    with torch.no_grad():
        out = attn(query, reference, value_input, SHAPES)

    value = attn.value_proj(value_input).view(B, S, 2, 4)
    offsets = attn.sampling_offsets(query).view(B, Q, 2, 3, 3, 2)
    weights = attn.attention_weights(query).view(B, Q, 2, 9).softmax(-1).view(B, Q, 2, 3, 3)
    locations = torch.empty_like(offsets)
    for level, (h, w) in enumerate(SHAPES):
        locations[:, :, :, level, :, 0] = reference[:, :, None, level, None, 0] + offsets[:, :, :, level, :, 0] / w
        locations[:, :, :, level, :, 1] = reference[:, :, None, level, None, 1] + offsets[:, :, :, level, :, 1] / h
    expected = attn.output_proj(loop_reference(value, SHAPES, locations, weights))
    torch.testing.assert_close(out, expected.detach(), rtol=1e-10, atol=1e-10)


def test_initial_offsets_ring_and_uniform_weights():
    attn = MSDeformAttn(dim=16, num_levels=2, num_heads=4, num_points=2)
    bias = attn.sampling_offsets.bias.view(4, 2, 2, 2)
    # head 0 points along +x, head 1 along +y (directions scaled to unit max-norm), point k at k+1
    torch.testing.assert_close(bias[0, 0], torch.tensor([[1.0, 0.0], [2.0, 0.0]]))
    torch.testing.assert_close(bias[1, 1], torch.tensor([[0.0, 1.0], [0.0, 2.0]]), atol=1e-6, rtol=0)
    torch.testing.assert_close(bias[2, 0], torch.tensor([[-1.0, 0.0], [-2.0, 0.0]]), atol=1e-6, rtol=0)
    query = torch.randn(1, 3, 16)
    weights = attn.attention_weights(query).view(1, 3, 4, 4).softmax(-1)
    torch.testing.assert_close(weights, torch.full_like(weights, 0.25))


def test_bad_inputs_raise_input_error():
    with pytest.raises(InputError):
        MSDeformAttn(dim=10, num_heads=4)
    attn = MSDeformAttn(dim=8, num_levels=3, num_heads=2, num_points=1)
    with pytest.raises(InputError, match="levels"):
        attn(torch.randn(1, 2, 8), torch.rand(1, 2, 3, 2), torch.randn(1, 6, 8), [(2, 3)])
    with pytest.raises(InputError, match="tokens"):
        ms_deform_attn_sample(
            torch.randn(1, 5, 1, 2), [(2, 3)], torch.rand(1, 1, 1, 1, 1, 2), torch.ones(1, 1, 1, 1, 1)
        )

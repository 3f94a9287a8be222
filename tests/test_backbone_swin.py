"""Swin internals against brute-force references (float64)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from odinseg.model.swin import (
    SHIFT_MASK_VALUE,
    PatchMerging,
    SwinBlock,
    SwinTransformer,
    relative_position_index,
    shifted_window_mask,
    window_partition,
    window_reverse,
)


def test_relative_position_index_matches_pairwise_offsets():
    for window in (3, 12):
        index = relative_position_index(window)
        cells = [(i, j) for i in range(window) for j in range(window)]  # row-major in a window
        for a, (ia, ja) in enumerate(cells):
            for b, (ib, jb) in enumerate(cells):
                expected = (ia - ib + window - 1) * (2 * window - 1) + (ja - jb + window - 1)
                assert index[a, b].item() == expected
        assert index.max().item() == (2 * window - 1) ** 2 - 1


def test_window_partition_is_row_major_and_reversible():
    x = torch.arange(2 * 4 * 6 * 1, dtype=torch.float64).view(2, 4, 6, 1)
    windows = window_partition(x, 2)  # [2*2*3, 4, 1]
    assert windows.shape == (12, 4, 1)
    # window 4 = image 0, window row 1, window col 1 -> pixels (2,2) (2,3) (3,2) (3,3)
    torch.testing.assert_close(windows[4, :, 0], x[0, 2:4, 2:4, 0].reshape(-1))
    torch.testing.assert_close(window_reverse(windows, 2, 4, 6), x)


def region_label(coordinate: int, size: int, window: int, shift: int) -> int:
    return 0 if coordinate < size - window else (1 if coordinate < size - shift else 2)


def test_shifted_window_mask_matches_region_rule():
    Hp, Wp, window, shift = 6, 9, 3, 1
    mask = shifted_window_mask(Hp, Wp, window, shift, "cpu")
    assert mask.shape == ((Hp // window) * (Wp // window), window * window, window * window)
    for w_index in range(mask.shape[0]):
        top, left = (w_index // (Wp // window)) * window, (w_index % (Wp // window)) * window
        cells = [(top + i, left + j) for i in range(window) for j in range(window)]
        for a, (ia, ja) in enumerate(cells):
            for b, (ib, jb) in enumerate(cells):
                same = (region_label(ia, Hp, window, shift) == region_label(ib, Hp, window, shift)
                        and region_label(ja, Wp, window, shift) == region_label(jb, Wp, window, shift))
                assert mask[w_index, a, b].item() == (0.0 if same else SHIFT_MASK_VALUE)


def brute_window_attention(block: SwinBlock, x: torch.Tensor) -> torch.Tensor:
    """Attention branch of a Swin block, token by token, in un-shifted coordinates.

    x: [1,H,W,C]. Pads to the window multiple (padded tokens are zero after norm1), then each
    token attends to the tokens of its window on the cyclically shifted grid that come from
    the same region (official: others get -100, i.e. a weight of e^-100 ~ 0).
    """
    window, shift, attn = block.window, block.shift, block.attn
    _, H, W, C = x.shape
    y = block.norm1(x)[0]
    Hp, Wp = H + (-H) % window, W + (-W) % window
    padded = torch.zeros(Hp, Wp, C, dtype=x.dtype)
    padded[:H, :W] = y
    heads, dh = attn.num_heads, C // attn.num_heads
    qkv = attn.qkv(padded)  # [Hp,Wp,3C]
    q, k, v = qkv[..., :C], qkv[..., C:2 * C], qkv[..., 2 * C:]
    table = attn.relative_position_bias_table  # [(2w-1)^2, heads]
    out = torch.zeros(Hp, Wp, C, dtype=x.dtype)

    def shifted(i: int, j: int) -> tuple[int, int]:
        return (i - shift) % Hp, (j - shift) % Wp

    def region(si: int, sj: int) -> tuple[int, int]:
        if not shift:
            return 0, 0
        return region_label(si, Hp, window, shift), region_label(sj, Wp, window, shift)

    for i in range(Hp):
        for j in range(Wp):
            si, sj = shifted(i, j)
            partners = []
            for pi in range(Hp):
                for pj in range(Wp):
                    ti, tj = shifted(pi, pj)
                    if (ti // window, tj // window) == (si // window, sj // window) and region(ti, tj) == region(si, sj):
                        partners.append((pi, pj, ti, tj))
            for h in range(heads):
                sl = slice(h * dh, (h + 1) * dh)
                logits = []
                for _, _, ti, tj in partners:
                    bias_index = (si % window - ti % window + window - 1) * (2 * window - 1) + (sj % window - tj % window + window - 1)
                    logits.append(table[bias_index, h])
                keys = torch.stack([k[pi, pj, sl] for pi, pj, _, _ in partners])
                values = torch.stack([v[pi, pj, sl] for pi, pj, _, _ in partners])
                scores = keys @ q[i, j, sl] / dh**0.5 + torch.stack(logits)
                out[i, j, sl] = scores.softmax(0) @ values
    return attn.proj(out)[:H, :W][None]


def make_block(shift: int) -> SwinBlock:
    torch.manual_seed(0)
    block = SwinBlock(8, num_heads=2, window=3, shift=shift, drop_path=0.0).double().eval()
    for parameter in block.parameters():
        parameter.data.normal_(0, 0.5)
    return block


def test_shifted_block_matches_brute_force():
    block = make_block(shift=1)
    x = torch.randn(1, 6, 6, 8, dtype=torch.float64)
    mask = shifted_window_mask(6, 6, 3, 1, "cpu").double()
    with torch.no_grad():
        out = block(x, mask)
        expected = x + brute_window_attention(block, x)
        expected = expected + block.mlp(block.norm2(expected))
    torch.testing.assert_close(out, expected, rtol=1e-9, atol=1e-9)


def test_padded_block_matches_brute_force():
    block = make_block(shift=0)
    x = torch.randn(1, 5, 4, 8, dtype=torch.float64)  # padded to 6 x 6 inside the block
    with torch.no_grad():
        out = block(x, None)
        expected = x + brute_window_attention(block, x)
        expected = expected + block.mlp(block.norm2(expected))
    torch.testing.assert_close(out, expected, rtol=1e-9, atol=1e-9)


def test_patch_merging_concatenation_order_and_odd_sizes():
    merge = PatchMerging(2)
    captured = {}
    merge.norm.register_forward_hook(lambda module, args, out: captured.update(x=args[0]))
    x = torch.randn(1, 5, 3, 2)
    out = merge(x)
    assert out.shape == (1, 3, 2, 4)
    # official order: (0,0), (1,0), (0,1), (1,1) of each 2x2 cell; odd sizes padded with zeros
    torch.testing.assert_close(captured["x"][0, 0, 0], torch.cat([x[0, 0, 0], x[0, 1, 0], x[0, 0, 1], x[0, 1, 1]]))
    torch.testing.assert_close(captured["x"][0, 2, 1], torch.cat([x[0, 4, 2], torch.zeros(6)]))
    assert isinstance(merge.reduction, nn.Linear) and merge.reduction.bias is None


# Numbers from the official Mask2Former SwinTransformer (segmentation Swin) run outside this
# repository: embed 16, depths 2/2/2/2, heads 1/2/2/4, window 4, no drop path, every weight
# (sorted by name, relative_position_index excluded) filled with 0.1 sin(0.7 i + key index),
# input sin(0.05 i) of shape [2,3,50,70] (padding in the patch embedding and the windows).
# Per output: (shape, sum, sum |x|, x.flatten()[0, 7, n // 3, n - 1]).
OFFICIAL_SWIN = {
    "res2": ([2, 16, 13, 18], 491.99062573651327, 642.9926301503278, [-0.02578537, -0.02817154, 0.20040348, 0.03353985]),
    "res3": ([2, 32, 7, 9], -53.44392137811519, 325.1076534332242, [0.05172503, 0.05289882, -0.18711741, -0.06967674]),
    "res4": ([2, 64, 4, 5], -25.467478930251673, 228.8900343591813, [0.09443913, 0.09308054, 0.09359069, -0.06557698]),
    "res5": ([2, 128, 2, 3], 4.946087256306782, 132.45579079876188, [-0.13205425, -0.08703966, 0.04631699, -0.06149099]),
}


def test_swin_forward_matches_official_numbers():
    model = SwinTransformer(embed_dim=16, depths=(2, 2, 2, 2), num_heads=(1, 2, 2, 4), window=4,
                            drop_path_rate=0.0).eval()
    state = model.state_dict()
    assert len(state) == 133 - 8  # the official dict minus its 8 relative_position_index buffers
    for index, key in enumerate(sorted(state)):
        n = state[key].numel()
        state[key] = (0.1 * torch.sin(0.7 * torch.arange(n, dtype=torch.float64) + index)).float().view(state[key].shape)
    model.load_state_dict(state)
    x = torch.sin(0.05 * torch.arange(2 * 3 * 50 * 70, dtype=torch.float64)).float().view(2, 3, 50, 70)
    with torch.no_grad():
        out = model(x)
    for name, (shape, total, absolute, values) in OFFICIAL_SWIN.items():
        flat = out[name].double().flatten()
        assert list(out[name].shape) == shape
        assert flat.sum().item() == pytest.approx(total, rel=1e-4, abs=1e-3)
        assert flat.abs().sum().item() == pytest.approx(absolute, rel=1e-5)
        picked = flat[[0, 7, flat.numel() // 3, flat.numel() - 1]]
        torch.testing.assert_close(picked, torch.tensor(values, dtype=torch.float64), rtol=1e-4, atol=2e-6)

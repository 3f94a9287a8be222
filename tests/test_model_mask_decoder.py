"""Mask decoder: attention-mask rules, 3D mask interpolation, token sampling, class head."""

from __future__ import annotations

import pytest
import torch

from odinseg.errors import InputError
from odinseg.geometry import interpolate_idw, knn
from odinseg.model.mask_decoder import (
    CrossAttentionLayer,
    DecoderLevel3D,
    LinearClassHead,
    MaskDecoder,
    MaskDecoderConfig,
    MaskTargets3D,
    TextTokens,
    attention_mask_3d,
    finalize_attention_mask,
    idw_weights,
    pad_by_offsets,
)


def test_finalize_attention_mask_rules():
    mask = torch.tensor([[[True, False, True], [True, True, True]],
                         [[True, True, True], [False, True, True]]])
    padding = torch.tensor([[False, False, True], [True, True, True]])
    out = finalize_attention_mask(mask, padding)
    # scene 0: padding masked; the all-masked query sees every real token
    assert out[0].tolist() == [[True, False, True], [False, False, True]]
    # scene 1 has no real token: nothing masked (its update is dropped by the caller)
    assert not out[1].any()
    assert finalize_attention_mask(torch.ones(1, 1, 2, dtype=torch.bool)).tolist() == [[[False, False]]]


def test_masked_cross_attention_reads_only_unmasked_tokens():
    torch.manual_seed(0)
    layer = CrossAttentionLayer(8, 2)
    x = torch.randn(1, 2, 8)
    memory = torch.randn(1, 4, 8)
    mask = torch.tensor([[[True, False, True, True], [False, True, True, True]]])
    out = layer(x, memory, query_pos=torch.zeros(1, 2, 8), mask=mask)
    for q, token in ((0, 1), (1, 0)):  # one visible token: attention returns its value
        only = layer(x[:, q:q + 1], memory[:, token:token + 1], query_pos=torch.zeros(1, 1, 8))
        torch.testing.assert_close(out[:, q], only[:, 0])


def test_attention_mask_3d_is_idw_of_voxel_logits():
    gen = torch.Generator().manual_seed(0)
    target_xyz = torch.rand(20, 3, generator=gen)
    target_offsets = torch.tensor([0, 8, 20])
    level_xyz = torch.rand(15, 3, generator=gen)
    level_offsets = torch.tensor([0, 6, 15])
    voxel_to_token = [torch.tensor([0, 0, 1, 2, 2, 1, 0, 1]), torch.arange(12) // 3]
    logits = [torch.randn(4, 3, generator=gen), torch.randn(4, 4, generator=gen)]
    distances, indices = knn(level_xyz, target_xyz, 3, query_offsets=level_offsets, reference_offsets=target_offsets)
    local = torch.where(indices >= 0, indices - torch.tensor([0] * 6 + [8] * 9)[:, None], 0)
    rows = [torch.tensor([0, 2, 5]), torch.arange(6, 15)]
    mask = attention_mask_3d(logits, voxel_to_token, (local, idw_weights(distances, indices)), rows, width=9)
    voxel_logits = torch.cat([logits[b][:, voxel_to_token[b]] for b in range(2)], 1)  # [4, 20]
    for b in range(2):
        scene_level = slice(int(level_offsets[b]), int(level_offsets[b + 1]))
        scene_target = slice(int(target_offsets[b]), int(target_offsets[b + 1]))
        expected = interpolate_idw(target_xyz[scene_target], voxel_logits[:, scene_target].T,
                                   level_xyz[scene_level], 3).T < 0  # [4, n_level]
        chosen = rows[b] - level_offsets[b]
        assert torch.equal(mask[b, :, :chosen.numel()], expected[:, chosen])
        assert mask[b, :, chosen.numel():].all()


def test_pad_by_offsets():
    values = torch.arange(10.0).view(5, 2)
    padded, padding = pad_by_offsets(values, torch.tensor([0, 3, 3, 5]))
    assert padded.shape == (3, 3, 2)
    assert padding.tolist() == [[False] * 3, [True] * 3, [False, False, True]]
    assert torch.equal(padded[0], values[:3]) and torch.equal(padded[2, :2], values[3:])
    assert (padded[padding] == 0).all()
    empty, empty_padding = pad_by_offsets(values[:0], torch.tensor([0, 0]))
    assert empty.shape == (1, 1, 2) and empty_padding.all()


def _decoder(**changes) -> MaskDecoder:
    torch.manual_seed(0)
    config = MaskDecoderConfig(dim=16, heads=2, ffn_dim=32, num_queries=5, layers=4, mask_dim=16,
                               train_token_samples=(3, 4, 5), **changes)
    return MaskDecoder(config, in_channels=16, num_classes=3)


def _scene_inputs(seed=0):
    gen = torch.Generator().manual_seed(seed)
    levels = []
    for n0, n1 in ((4, 6), (7, 9), (12, 20)):
        n = n0 + n1
        levels.append(DecoderLevel3D(feats=torch.randn(n, 16, generator=gen), xyz=torch.rand(n, 3, generator=gen),
                                     offsets=torch.tensor([0, n0, n]), pixel_xyz=torch.rand(2 * n, 3, generator=gen),
                                     pixel_to_voxel=torch.arange(2 * n) // 2, pixel_offsets=torch.tensor([0, 2 * n0, 2 * n])))
    targets = MaskTargets3D(token_feats=[torch.randn(5, 16, generator=gen), torch.randn(7, 16, generator=gen)],
                            voxel_to_token=[torch.arange(10) // 2, torch.arange(14) // 2],
                            voxel_xyz=torch.rand(24, 3, generator=gen), voxel_offsets=torch.tensor([0, 10, 24]))
    return levels, targets


def test_decoder_3d_shapes_sampling_and_determinism():
    decoder = _decoder().eval()
    levels, targets = _scene_inputs()
    classes, masks = decoder.forward_3d(levels, targets)
    assert classes.shape == (5, 2, 5, 4)
    assert [m.shape for m in masks] == [(5, 5, 5), (5, 5, 7)]
    # the first output comes from the learned queries alone: identical for both scenes
    torch.testing.assert_close(classes[0, 0], classes[0, 1])
    decoder.train()
    rows = decoder._token_rows(torch.tensor([0, 2, 30]), level=2, generator=torch.Generator().manual_seed(0))
    assert rows[0].tolist() == [0, 1]  # fewer than the limit: all tokens
    assert rows[1].numel() == 5 and len(set(rows[1].tolist())) == 5
    assert ((rows[1] >= 2) & (rows[1] < 30)).all()
    a = decoder.forward_3d(levels, targets, generator=torch.Generator().manual_seed(3))
    b = decoder.forward_3d(levels, targets, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a[0], b[0])


def test_decoder_2d_shapes_and_text_slot():
    decoder = _decoder(text_cross_attention=True).eval()
    multi_scale = [torch.randn(2, 16, h, w) for h, w in ((1, 2), (2, 4), (4, 8))]
    mask_features = torch.randn(2, 16, 8, 16)
    classes, masks = decoder.forward_2d(multi_scale, mask_features)
    assert classes.shape == (5, 2, 5, 4) and masks.shape == (5, 2, 5, 8, 16)
    text = TextTokens(feats=torch.randn(2, 3, 16), padding=torch.tensor([[False, False, True]] * 2))
    with_text, _ = decoder.forward_2d(multi_scale, mask_features, text=text)
    assert not torch.allclose(with_text[1:], classes[1:])
    with pytest.raises(InputError, match="text cross-attention"):
        _decoder().forward_2d(multi_scale, mask_features, text=text)


def test_class_head_is_exchangeable():
    class Constant(LinearClassHead):
        def forward(self, queries, text=None):
            return torch.zeros(*queries.shape[:2], self.num_classes + 1)

    torch.manual_seed(0)
    config = MaskDecoderConfig(dim=16, heads=2, ffn_dim=32, num_queries=5, layers=1, mask_dim=16)
    decoder = MaskDecoder(config, in_channels=32, num_classes=3, class_head=Constant(16, 3))
    classes, _ = decoder.forward_2d([torch.randn(1, 32, 2, 2)] * 3, torch.randn(1, 16, 4, 4))
    assert (classes == 0).all()
    assert len(decoder.input_proj[0].weight.shape) == 4  # 32 -> 16 needs a projection

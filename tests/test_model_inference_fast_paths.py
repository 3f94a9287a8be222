"""The inference fast paths compute the reference mathematics.

Fast paths: the gathered deformable-attention sampler (``default_sampler`` without
gradients), frozen BN as one ``addcmul``, and the channels-last ResNet convolutions
(``resnet.CHANNELS_LAST``, an option off by default; tested at 480x640). References: grid_sample, contiguous (NCHW) convolutions, x * scale + shift. The
whole model (the small preset at its real widths, two views at 64x96) runs both ways in
3D and 2D mode.
"""

from __future__ import annotations

import pytest
import torch

from odinseg.model import deformable_attention, resnet
from odinseg.model.batch import SceneBatch
from odinseg.model.odin import ODIN
from odinseg.model.presets import odin_tiny

H, W = 64, 96


def _frozen_bn_two_passes(self, x: torch.Tensor) -> torch.Tensor:
    scale = self.weight * (self.running_var + self.eps).rsqrt()
    shift = self.bias - self.running_mean * scale
    return x * scale.view(1, -1, 1, 1).to(x.dtype) + shift.view(1, -1, 1, 1).to(x.dtype)


def _use_references(monkeypatch) -> None:
    monkeypatch.setattr(deformable_attention, "default_sampler", lambda needs_grad: "grid_sample")
    monkeypatch.setattr(resnet, "CHANNELS_LAST", False)
    monkeypatch.setattr(resnet.FrozenBatchNorm2d, "forward", _frozen_bn_two_passes)


def _batch(views: int = 2) -> SceneBatch:
    """Cameras 2 m above a bumpy floor, looking down, 0.25 m apart; random colours."""
    gen = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (views, 3, H, W), dtype=torch.uint8, generator=gen)
    depth = 2.0 + 0.3 * torch.rand(views, H, W, generator=gen)
    K = torch.tensor([[70.0, 0, (W - 1) / 2], [0, 70.0, (H - 1) / 2], [0, 0, 1]]).expand(views, 3, 3).clone()
    pose = torch.eye(4).repeat(views, 1, 1)
    pose[:, 0, 3] = torch.arange(views) * 0.25
    return SceneBatch(rgb, depth, K, pose, torch.tensor([0, views]))


def _model(dtype: torch.dtype) -> ODIN:
    torch.manual_seed(0)
    model = ODIN(odin_tiny(num_classes=5)).eval().to(dtype)
    for module in model.modules():  # frozen BN off its identity init, so the fold is exercised
        if isinstance(module, resnet.FrozenBatchNorm2d):
            module.weight.uniform_(0.5, 1.5)
            module.bias.normal_(0, 0.1)
            module.running_mean.normal_(0, 0.1)
            module.running_var.uniform_(0.5, 2.0)
    return model


def _outputs(model: ODIN, batch: SceneBatch) -> dict[str, torch.Tensor]:
    with torch.no_grad():
        out3d, out2d = model(batch, mode="3d"), model(batch, mode="2d")
    return {"3d class": out3d.class_logits, "3d masks": out3d.mask_logits[0],
            "2d class": out2d.class_logits, "2d masks": out2d.mask_logits}


@pytest.mark.parametrize("dtype, tolerance", [
    pytest.param(torch.float64, 1e-10, marks=pytest.mark.slow),  # float64 convolutions have no fast kernel
    (torch.float32, 2e-4),
])
def test_fast_paths_equal_references(monkeypatch, dtype, tolerance):
    """Every output (all decoder layers' class and mask logits, 3D and 2D) of the fast paths
    equals the references' to ``tolerance`` of that output's largest magnitude: 1e-10 in
    float64 (the same mathematics; only the order of the sums differs) and 2e-4 in float32
    (that reordering's round-off, carried through the whole network)."""
    batch = _batch()
    model = _model(dtype)
    fast = _outputs(model, batch)
    _use_references(monkeypatch)
    reference = _outputs(model, batch)
    for name, expected in reference.items():
        scale = float(expected.abs().max())
        torch.testing.assert_close(fast[name], expected, rtol=0, atol=tolerance * scale, msg=name)


def test_backbone_channels_last_and_frozen_bn_at_user_size(monkeypatch):
    """ResNet-18 features of one 480x640 image: channels-last + addcmul against NCHW + two
    passes, to 1e-5 of each level's largest value (float32)."""
    torch.manual_seed(0)
    backbone = resnet.ResNet(depth=18).eval()
    for module in backbone.modules():
        if isinstance(module, resnet.FrozenBatchNorm2d):
            module.weight.uniform_(0.5, 1.5)
            module.bias.normal_(0, 0.1)
    image = torch.randn(1, 3, 480, 640)
    monkeypatch.setattr(resnet, "CHANNELS_LAST", True)  # the option, off by default
    with torch.no_grad():
        fast = backbone(image)
        _use_references(monkeypatch)
        reference = backbone(image)
    assert fast["res2"].is_contiguous(memory_format=torch.channels_last)
    for name, expected in reference.items():
        torch.testing.assert_close(fast[name], expected, rtol=0, atol=1e-5 * float(expected.abs().max()), msg=name)

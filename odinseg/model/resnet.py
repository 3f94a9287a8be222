"""ResNet-18/34/50 backbones returning res2..res5 (strides 4, 8, 16, 32).

Parameter names follow torchvision (``conv1``, ``bn1``, ``layer1`` .. ``layer4``, blocks with
``conv{i}``/``bn{i}``/``downsample.{0,1}``), so torchvision ImageNet state dicts load with only
the classifier dropped; ``odinseg.model.convert`` maps the detectron2 (``stem``/``res2``)
layout onto these names. The stride sits in the 3x3 convolution (ResNet v1.5, torchvision and
detectron2's converted ``R-50.pkl``; not the MSRA ``stride_in_1x1`` variant).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from odinseg.errors import InputError

# stage block counts and block type per depth
RESNET_SPECS: dict[int, tuple[str, tuple[int, int, int, int]]] = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
}

StageHook = Callable[[str, torch.Tensor], torch.Tensor]


def check_images(x: torch.Tensor) -> None:
    """Backbone input: a float [B,3,H,W] batch (ImageNet-normalised RGB)."""
    if not isinstance(x, torch.Tensor) or x.dim() != 4 or x.shape[1] != 3 or not x.is_floating_point():
        got = f"{x.dtype} {list(x.shape)}" if isinstance(x, torch.Tensor) else type(x).__name__
        raise InputError(f"backbone input: expected a float [B,3,H,W] tensor, got {got}")


def apply_stage_hook(stage_hook: StageHook, name: str, feat: torch.Tensor) -> torch.Tensor:
    """Run the hook on one stage output; it must return a tensor of the same shape."""
    out = stage_hook(name, feat)
    if not isinstance(out, torch.Tensor) or out.shape != feat.shape:
        got = list(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise InputError(f"stage_hook({name!r}): expected a tensor of shape {list(feat.shape)}, got {got}")
    return out


# The one place that picks the convolutions' layout. True: without gradients (inference),
# channels-last (NHWC) input runs oneDNN's fast CPU kernels (R50 backbone at 25 x 240x320, one
# thread: about 1.5x) with the same sums up to float32 round-off, features channels-last too.
# Off by default: through the interleaved 3D layers that round-off moved a 16 cm-shifted scene's
# class logits by 1e-4 (8e-7 in NCHW), so it changes results; training always keeps NCHW.
CHANNELS_LAST = False


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm2d with fixed statistics and affine parameters (buffers, not parameters).

    Same buffer names as ``nn.BatchNorm2d`` (minus ``num_batches_tracked``) so BN weights load
    directly.
    """

    def __init__(self, num_features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.num_features = num_features
        self.eps = eps
        self.register_buffer("weight", torch.ones(num_features))
        self.register_buffer("bias", torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B,C,H,W] -> [B,C,H,W]"""
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        shift = self.bias - self.running_mean * scale
        # one pass over x (x * scale + shift); keeps x's memory format
        return torch.addcmul(shift.view(1, -1, 1, 1).to(x.dtype), x, scale.view(1, -1, 1, 1).to(x.dtype))

    def extra_repr(self) -> str:
        return f"{self.num_features}, eps={self.eps}"


def make_norm(norm: str, channels: int) -> nn.Module:
    """``"frozen_bn"`` (pre-trained statistics kept fixed, detectron2's default) or ``"bn"``."""
    if norm == "frozen_bn":
        return FrozenBatchNorm2d(channels)
    if norm == "bn":
        return nn.BatchNorm2d(channels)
    raise InputError(f"backbone norm: expected 'frozen_bn' or 'bn', got {norm!r}")


def conv3x3(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)


def conv1x1(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, in_channels: int, planes: int, *, stride: int, norm: str) -> None:
        super().__init__()
        self.conv1 = conv3x3(in_channels, planes, stride)
        self.bn1 = make_norm(norm, planes)
        self.conv2 = conv3x3(planes, planes)
        self.bn2 = make_norm(norm, planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or in_channels != planes:
            self.downsample = nn.Sequential(
                conv1x1(in_channels, planes, stride), make_norm(norm, planes)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, in_channels: int, planes: int, *, stride: int, norm: str) -> None:
        super().__init__()
        out_channels = planes * self.expansion
        self.conv1 = conv1x1(in_channels, planes)
        self.bn1 = make_norm(norm, planes)
        self.conv2 = conv3x3(planes, planes, stride)
        self.bn2 = make_norm(norm, planes)
        self.conv3 = conv1x1(planes, out_channels)
        self.bn3 = make_norm(norm, out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                conv1x1(in_channels, out_channels, stride), make_norm(norm, out_channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """ResNet trunk without the classifier.

    ``forward(x [B,3,H,W], stage_hook=None) -> {"res2": [B,C2,H/4,W/4], ..., "res5":
    [B,C5,H/32,W/32]}``; ``stage_hook(name, feat) -> feat`` runs on res3, res4 and res5 and its
    output is both returned and fed to the next stage.
    """

    def __init__(self, *, depth: int = 50, norm: str = "frozen_bn") -> None:
        super().__init__()
        if depth not in RESNET_SPECS:
            raise InputError(f"resnet depth: expected one of {sorted(RESNET_SPECS)}, got {depth}")
        block_type, blocks = RESNET_SPECS[depth]
        block = BasicBlock if block_type == "basic" else Bottleneck
        self.depth = depth
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = make_norm(norm, 64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        in_channels = 64
        self.out_channels: dict[str, int] = {}
        for index, (num_blocks, planes) in enumerate(zip(blocks, (64, 128, 256, 512))):
            stride = 1 if index == 0 else 2
            layers = []
            for block_index in range(num_blocks):
                layers.append(
                    block(in_channels, planes, stride=stride if block_index == 0 else 1, norm=norm)
                )
                in_channels = planes * block.expansion
            self.add_module(f"layer{index + 1}", nn.Sequential(*layers))
            self.out_channels[f"res{index + 2}"] = in_channels
        self.strides = {"res2": 4, "res3": 8, "res4": 16, "res5": 32}
        self._init_weights()

    def _init_weights(self) -> None:
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def stem_modules(self) -> list[nn.Module]:
        return [self.conv1, self.bn1]

    def stage_modules(self) -> list[nn.Module]:
        """Modules of res2..res5, in order (used by frozen_stages)."""
        return [self.layer1, self.layer2, self.layer3, self.layer4]

    def forward(
        self, x: torch.Tensor, stage_hook: StageHook | None = None
    ) -> dict[str, torch.Tensor]:
        check_images(x)
        if CHANNELS_LAST and not torch.is_grad_enabled():
            x = x.contiguous(memory_format=torch.channels_last)
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        features: dict[str, torch.Tensor] = {}
        for name, stage in zip(("res2", "res3", "res4", "res5"), self.stage_modules()):
            x = stage(x)
            if stage_hook is not None and name != "res2":
                x = apply_stage_hook(stage_hook, name, x)
            features[name] = x
        return features

"""Model presets: the paper's ODIN-R50 and ODIN-SwinB, and the CPU-sized ``odin_tiny``.

Each is a function registered by name with :func:`register_preset` (as timm registers its
models) and returns an :class:`ODINConfig`; :func:`build_preset` builds one by name and
:func:`preset_names` lists them, for the CLI, the API, conversion and training alike
(override fields with ``odinseg.config.apply_overrides``).
Paper defaults (docs/design.md#presets): d = 256, 3D fusion 2/6/2 layers after res3/res4/res5
and one per pixel-decoder scale, 6 deformable layers (8 heads, 4 points, FFN 1024), 9
decoder layers with 100 queries and FFN 2048. ``odin_tiny`` (docs/design.md#working-at-cpu-scale) is the
shipped demo / test model: ResNet-18 (or MobileNetV2), d = 96, fusion 1/2/1, 3 deformable
layers, 6 decoder layers, 50 queries; it is meant for 120x160 input (``TINY_IMAGE_SIZE``).
``mask2former_r50`` and ``mask2former_swin_b`` are Mask2Former's COCO instance models (2D
only), the targets of ``convert-weights --format mask2former``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from odinseg.errors import InputError

# The factories import the model's config classes when called: listing the presets (the
# CLI's --help and choices) then stays free of torch.
if TYPE_CHECKING:
    from odinseg.model.odin import ODINConfig

TINY_IMAGE_SIZE = (120, 160)  # (H, W) the tiny preset is trained and tested at

PresetFactory = Callable[..., "ODINConfig"]
_REGISTRY: dict[str, PresetFactory] = {}


def register_preset(factory: PresetFactory) -> PresetFactory:
    """Decorator: register ``factory`` under its function name (``factory(num_classes=...,
    **options) -> ODINConfig``)."""
    name = factory.__name__
    if name in _REGISTRY:
        raise ValueError(f"preset {name!r}: registered twice")
    _REGISTRY[name] = factory
    return factory


def preset_names() -> tuple[str, ...]:
    """The registered preset names, sorted."""
    return tuple(sorted(_REGISTRY))


def build_preset(name: str, **options) -> ODINConfig:
    """The ODINConfig of preset ``name`` (``options``: its keywords, e.g. ``num_classes``);
    InputError naming the available presets when there is none of that name."""
    factory = _REGISTRY.get(name)
    if factory is None:
        raise InputError(f"unknown model preset {name!r} (available: {', '.join(preset_names())})")
    return factory(**options)


@register_preset
def odin_r50(num_classes: int = 20, *, backbone_weights: str = "") -> ODINConfig:
    """ODIN-R50: ResNet-50 (frozen BN), paper defaults."""
    from odinseg.model.backbone import BackboneConfig
    from odinseg.model.odin import ODINConfig

    return ODINConfig(num_classes=num_classes,
                      backbone=BackboneConfig(name="resnet50", weights=backbone_weights))


@register_preset
def odin_swin_b(num_classes: int = 20, *, backbone_weights: str = "") -> ODINConfig:
    """ODIN-SwinB: Swin-B (embed 128, depths 2/2/18/2, window 12, drop path 0.3), paper defaults."""
    from odinseg.model.backbone import BackboneConfig
    from odinseg.model.odin import ODINConfig

    return ODINConfig(num_classes=num_classes,
                      backbone=BackboneConfig(name="swin_base", weights=backbone_weights))


@register_preset
def mask2former_r50(num_classes: int = 80, *, backbone_weights: str = "") -> ODINConfig:
    """Mask2Former R50 (configs/coco/instance-segmentation/maskformer2_R50_bs16_50ep.yaml): the
    paper-default sizes, the 3x3 output conv of its pixel decoder, no 3D layers (2D only)."""
    from odinseg.model.backbone import BackboneConfig
    from odinseg.model.fusion import FusionConfig
    from odinseg.model.odin import ODINConfig
    from odinseg.model.pixel_decoder import PixelDecoderConfig

    return ODINConfig(num_classes=num_classes,
                      backbone=BackboneConfig(name="resnet50", weights=backbone_weights),
                      pixel_decoder=PixelDecoderConfig(output_conv_kernel=3),
                      fusion=FusionConfig(mode="none"), only_2d=True)


@register_preset
def mask2former_swin_b(num_classes: int = 80, *, backbone_weights: str = "") -> ODINConfig:
    """Mask2Former Swin-B (configs/coco/instance-segmentation/swin/
    maskformer2_swin_base_IN21k_384_bs16_50ep.yaml: embed 128, depths 2/2/18/2, heads
    4/8/16/32, window 12, drop path 0.3, no absolute position embedding), otherwise as
    ``mask2former_r50``: 3x3 pixel-decoder output conv, no 3D layers (2D only)."""
    from odinseg.model.backbone import BackboneConfig
    from odinseg.model.fusion import FusionConfig
    from odinseg.model.odin import ODINConfig
    from odinseg.model.pixel_decoder import PixelDecoderConfig

    return ODINConfig(num_classes=num_classes,
                      backbone=BackboneConfig(name="swin_base", weights=backbone_weights),
                      pixel_decoder=PixelDecoderConfig(output_conv_kernel=3),
                      fusion=FusionConfig(mode="none"), only_2d=True)


@register_preset
def odin_tiny(num_classes: int = 20, *, backbone: str = "resnet18", backbone_weights: str = "",
              dim: int = 96) -> ODINConfig:
    """The small CPU preset (``backbone``: "resnet18" or "mobilenet_v2"; ``dim`` 96-128)."""
    from odinseg.model.backbone import BackboneConfig
    from odinseg.model.fusion import FusionConfig
    from odinseg.model.mask_decoder import MaskDecoderConfig
    from odinseg.model.odin import ODINConfig
    from odinseg.model.pixel_decoder import PixelDecoderConfig

    return ODINConfig(
        num_classes=num_classes,
        backbone=BackboneConfig(name=backbone, weights=backbone_weights),
        pixel_decoder=PixelDecoderConfig(dim=dim, mask_dim=dim, num_layers=3, num_heads=8, num_points=4,
                                         ffn_dim=4 * dim),
        fusion=FusionConfig(dim=dim, heads=8, backbone_layers=(1, 2, 1), decoder_layers=1),
        decoder=MaskDecoderConfig(dim=dim, heads=8, ffn_dim=4 * dim, num_queries=50, layers=6,
                                  mask_dim=dim),
    )

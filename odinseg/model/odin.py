"""ODIN: one model for 2D images and posed multi-view RGB-D scenes (Jain et al., CVPR 2024).

Data flow (docs/design.md#the-model), 3D mode on a :class:`SceneBatch`:
ImageNet normalisation and padding to a multiple of 32 -> backbone res2..res5 with a
cross-view fusion block after res3, res4 and res5 (``backbone_fusion``) -> deformable pixel
decoder over strides 32/16/8 -> one 3D layer per scale (``decoder_fusion``) -> the stride-4
level on the target voxels (IDW of the stride-8 voxel features + the unprojected res2 skip,
the pixel decoder's output convs) -> segment pooling -> the shared mask decoder over the
voxels of strides 32/16/8. 2D mode on an :class:`ImageBatch` (or a SceneBatch's colour with
``mode="2d"``) skips every 3D layer and never reads depth or poses: bilinear upsampling to
stride 4 and a per-pixel mask decoder, with the same weights otherwise.

``forward = forward_head(forward_features(batch))``: the split lets training reuse the
visual features (e.g. several class heads) and lets tools inspect them.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn
from torch.nn import functional as F

from odinseg.errors import InputError
from odinseg.geometry import unproject
from odinseg.model.backbone import BackboneConfig, build_backbone, freeze_stages
from odinseg.model.batch import ImageBatch, SceneBatch
from odinseg.model.fusion import (
    FUSION_MODES,
    CrossViewAttention,
    CrossViewFusion,
    FusionConfig,
    VoxelLevel,
    build_voxel_level,
    frame_origins,
)
from odinseg.model.mask_decoder import (
    ClassHead,
    DecoderLevel3D,
    MaskDecoder,
    MaskDecoderConfig,
    MaskTargets3D,
    TextTokens,
)
from odinseg.model.open_vocab import ClassHeadConfig, build_class_head
from odinseg.model.pixel_decoder import PixelDecoder, PixelDecoderConfig
from odinseg.model.target import (
    TargetConfig,
    TargetTokens,
    build_targets,
    pool_tokens,
    transfer_to_targets,
)

FUSED_STAGES = ("res3", "res4", "res5")
STAGE_STRIDES = {"res2": 4, "res3": 8, "res4": 16, "res5": 32}
DECODER_STRIDES = (32, 16, 8)


@dataclass
class ODINConfig:
    """The whole model: one typed config per component.

    num_classes: C (the class head predicts C + 1, the last being no-object).
    freeze_backbone: freeze the backbone and the pixel decoder's input projections and
        deformable encoder (the paper's ablation); the 3D layers stay trainable.
    size_divisibility: images are padded (bottom/right) to a multiple of this.
    pixel_mean / pixel_std: ImageNet statistics in 0-255 RGB, applied inside the model.
    class_head: "linear" (closed vocabulary) or "text" (open vocabulary, odinseg.model.open_vocab).
    token_mode: which sensor pixels become 3D tokens, in which frame (docs/model.md#token-modes-ours-and-the-official-semantics).
        "valid" (ours, the default): only pixels with a depth reading, in the internal frame
        (origin snapped to 16 cm); the others keep their 2D feature. "official" (the official
        code's semantics, set by ``convert-weights --format odin``): depth holes are inpainted
        (Telea, radius 5, in whole millimetres), every pixel of the padded image is a token
        (padding at world xyz 0, unfilled holes at the camera centre), so fusion, GroupNorm and
        the decoder's 3D position encoding see all of them, and everything runs in world xyz.
    only_2d: a 2D-only model (Mask2Former, e.g. converted from a COCO checkpoint by
        ``convert-weights --preset mask2former_r50``): no 3D layers at all (no fusion, no 3D
        position encoding; ``fusion`` is ignored), so ``pixel_decoder.output_conv_kernel`` may
        be Mask2Former's 3; 3D mode raises InputError.
    """

    num_classes: int = 20
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    pixel_decoder: PixelDecoderConfig = field(default_factory=PixelDecoderConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    decoder: MaskDecoderConfig = field(default_factory=MaskDecoderConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    freeze_backbone: bool = False
    size_divisibility: int = 32
    pixel_mean: tuple[float, float, float] = (123.675, 116.28, 103.53)
    pixel_std: tuple[float, float, float] = (58.395, 57.12, 57.375)
    class_head: ClassHeadConfig = field(default_factory=ClassHeadConfig)
    token_mode: Literal["valid", "official"] = "valid"
    only_2d: bool = False


TOKEN_MODES = ("valid", "official")
# Telea inpainting radius of the official ScanNet preprocessing (odin/utils/inpaint_depth.py)
OFFICIAL_INPAINT_RADIUS = 5.0


@dataclass
class ODINOutput:
    """Predictions of every decoder output (L = decoder layers + 1; the last is final).

    class_logits: [L,B,Q,C+1] (last column = no object).
    mask_logits: 2D ``[L,B,Q,h,w]`` at stride 4 of the padded input (``padded_hw``, the
        input size ``image_hw``); 3D a per-scene list of ``[L,Q,T_b]`` over target tokens
        (segments when segments are given, else 2 cm target voxels).
    3D only: ``point_to_token[b] [M_b]`` maps every target point to its token;
        ``target_points[b] [M_b,3]`` (world frame) are the given points or, without points,
        the 2 cm sensor voxel centres; ``point_to_voxel[b]`` / ``voxel_to_token[b]`` expose
        the 2 cm target voxels in between (ground-truth segment masks are built from them).
    How to read it (``odinseg.model.postprocess``), set by the token mode: ``scores_over_points``:
    an instance's score averages its mask over target points, not tokens (official: True);
    ``skips_classes_2d``: the stuff classes never become 2D instances (official: False, its
    SKIP_CLASSES_2D is unset).
    """

    class_logits: torch.Tensor
    mask_logits: torch.Tensor | list[torch.Tensor]
    padded_hw: tuple[int, int] | None = None
    image_hw: tuple[int, int] | None = None
    point_to_token: list[torch.Tensor] | None = None
    target_points: list[torch.Tensor] | None = None
    point_to_voxel: list[torch.Tensor] | None = None
    voxel_to_token: list[torch.Tensor] | None = None
    scores_over_points: bool = False
    skips_classes_2d: bool = True

    @property
    def is_3d(self) -> bool:
        return isinstance(self.mask_logits, list)


@dataclass
class ODINFeatures:
    """Everything the mask decoder reads (``ODIN.forward_features``'s result).

    2D: ``multi_scale`` maps [B,d,h,w] at strides 32, 16, 8 and ``mask_features [B,m,h4,w4]``.
    3D: ``levels`` (decoder tokens of strides 32, 16, 8), ``mask_targets`` (per-scene token
    features) and ``targets`` (the target voxels/tokens), ``origins [B,3]`` of the internal
    frames, ``target_points`` world-frame target points per scene.
    """

    mode: Literal["2d", "3d"]
    image_hw: tuple[int, int]
    padded_hw: tuple[int, int]
    multi_scale: list[torch.Tensor] | None = None
    mask_features: torch.Tensor | None = None
    levels: list[DecoderLevel3D] | None = None
    mask_targets: MaskTargets3D | None = None
    targets: TargetTokens | None = None
    origins: torch.Tensor | None = None
    target_points: list[torch.Tensor] | None = None


class ODIN(nn.Module):
    """ODIN (see the module docstring). ``forward(batch, *, mode=None, text=None,
    class_names=None, generator=None) -> ODINOutput``; ``mode`` defaults to "2d" for an
    ImageBatch and "3d" for a SceneBatch; an open-vocabulary model scores ``class_names``
    (or the encoded ``text``; neither: its default label set)."""

    def __init__(self, config: ODINConfig, *, class_head: ClassHead | None = None) -> None:
        super().__init__()
        if config.fusion.mode not in FUSION_MODES:
            raise InputError(f"fusion.mode: expected one of {FUSION_MODES}, got {config.fusion.mode!r}")
        if config.token_mode not in TOKEN_MODES:
            raise InputError(f"token_mode: expected one of {TOKEN_MODES}, got {config.token_mode!r}")
        if config.size_divisibility % 32:
            raise InputError(f"size_divisibility: expected a multiple of 32, got {config.size_divisibility}")
        if config.pixel_decoder.output_conv_kernel != 1 and not config.only_2d:
            raise InputError("pixel_decoder.output_conv_kernel: ODIN's 3D stride-4 level runs on target "
                             "points and needs 1 (a 1x1 conv; 3 only with only_2d=true), got "
                             f"{config.pixel_decoder.output_conv_kernel}")
        if config.pixel_decoder.mask_dim != config.decoder.mask_dim:
            raise InputError(f"decoder.mask_dim: expected pixel_decoder.mask_dim = "
                             f"{config.pixel_decoder.mask_dim}, got {config.decoder.mask_dim}")
        self.config = config
        fusion = config.fusion
        self.backbone = build_backbone(config.backbone)
        channels = self.backbone.out_channels
        self.pixel_decoder = PixelDecoder(config.pixel_decoder, channels)
        dim = config.pixel_decoder.dim
        self.backbone_fusion = nn.ModuleDict({
            name: CrossViewFusion(channels[name], fusion.dim, layers, heads=fusion.heads,
                                  ffn_dim=fusion.ffn_dim, k=fusion.k)
            for name, layers in zip(FUSED_STAGES, fusion.backbone_layers)
            if fusion.mode == "interleaved" and layers > 0 and not config.only_2d
        })
        self.decoder_fusion = nn.ModuleList(
            CrossViewAttention(dim, fusion.decoder_layers, heads=fusion.heads, ffn_dim=fusion.ffn_dim, k=fusion.k)
            for _ in DECODER_STRIDES
        ) if fusion.mode != "none" and fusion.decoder_layers > 0 and not config.only_2d else None
        if class_head is None:
            class_head = build_class_head(config.class_head, dim=config.decoder.dim,
                                          num_classes=config.num_classes,
                                          text_cross_attention=config.decoder.text_cross_attention)
        self.mask_decoder = MaskDecoder(config.decoder, in_channels=dim, num_classes=config.num_classes,
                                        class_head=class_head, position_3d=not config.only_2d)
        self.register_buffer("pixel_mean", torch.tensor(config.pixel_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(config.pixel_std).view(1, 3, 1, 1), persistent=False)
        if config.freeze_backbone:
            self.freeze_backbone()

    def freeze_backbone(self) -> None:
        """Stop gradients of the backbone and of the pixel decoder's input projections, level
        embedding and deformable encoder (ODIN's frozen-backbone ablation)."""
        freeze_stages(self.backbone, 5)
        frozen = [self.backbone, self.pixel_decoder.input_proj, self.pixel_decoder.encoder]
        for module in frozen:
            for parameter in module.parameters():
                parameter.requires_grad_(False)
        self.pixel_decoder.level_embed.requires_grad_(False)

    def three_d_modules(self) -> list[nn.Module]:
        """The modules only 3D mode uses (2D mode gives them no gradient)."""
        modules: list[nn.Module] = list(self.backbone_fusion.values())
        if self.mask_decoder.pe_layer is not None:
            modules.append(self.mask_decoder.pe_layer)
        if self.decoder_fusion is not None:
            modules.append(self.decoder_fusion)
        return modules

    # ------------------------------------------------------------------ input

    @property
    def dtype(self) -> torch.dtype:
        return self.pixel_mean.dtype

    @property
    def needs_world_frame(self) -> bool:
        """Whether the outputs depend on where the world origin is, so a caller must pass
        coordinates unmoved: the official token mode encodes world xyz (padding at world 0);
        ours re-centres every scene itself and only needs coordinates exact to float32 near
        its frame (docs/design.md#input-and-the-internal-frame)."""
        return self.config.token_mode == "official"

    def _normalise(self, rgb: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int], tuple[int, int]]:
        """uint8 [N,3,H,W] -> normalised, zero-padded [N,3,Hp,Wp]; (H, W); (Hp, Wp)."""
        height, width = rgb.shape[-2:]
        div = self.config.size_divisibility
        padded = (-(-height // div) * div, -(-width // div) * div)
        x = (rgb.to(self.dtype) - self.pixel_mean) / self.pixel_std
        x = F.pad(x, (0, padded[1] - width, 0, padded[0] - height))
        return x, (height, width), padded

    # ------------------------------------------------------------------ forward

    def forward(
        self,
        batch: ImageBatch | SceneBatch,
        *,
        mode: Literal["2d", "3d"] | None = None,
        text: TextTokens | None = None,
        class_names: Sequence[str] | None = None,
        generator: torch.Generator | None = None,
    ) -> ODINOutput:
        if class_names is not None:  # encoded inside forward, so DistributedDataParallel sees it
            if text is not None:
                raise InputError("text / class_names: pass one of them, not both")
            from odinseg.model.open_vocab import encode_classes

            text = encode_classes(self, class_names)
        return self.forward_head(self.forward_features(batch, mode=mode), text=text, generator=generator)

    def forward_features(self, batch: ImageBatch | SceneBatch, *,
                         mode: Literal["2d", "3d"] | None = None) -> ODINFeatures:
        if mode is None:
            mode = "3d" if isinstance(batch, SceneBatch) else "2d"
        if mode == "2d":
            if not isinstance(batch, (ImageBatch, SceneBatch)):
                raise InputError(f"batch: expected an ImageBatch or SceneBatch, got {type(batch).__name__}")
            return self._features_2d(batch.rgb)
        if mode != "3d":
            raise InputError(f"mode: expected '2d' or '3d', got {mode!r}")
        if not isinstance(batch, SceneBatch):
            raise InputError(f"batch: 3D mode needs a SceneBatch (depth and poses), got {type(batch).__name__}")
        if self.config.only_2d:
            raise InputError("mode: this model is 2D-only (only_2d=true, e.g. a converted Mask2Former): "
                             "it segments images, not posed RGB-D scenes")
        return self._features_3d(batch)

    def forward_head(self, features: ODINFeatures, *, text: TextTokens | None = None,
                     generator: torch.Generator | None = None) -> ODINOutput:
        official = self.config.token_mode == "official"
        if features.mode == "2d":
            class_logits, mask_logits = self.mask_decoder.forward_2d(
                features.multi_scale, features.mask_features, text=text)
            return ODINOutput(class_logits=class_logits, mask_logits=mask_logits,
                              padded_hw=features.padded_hw, image_hw=features.image_hw,
                              skips_classes_2d=not official)
        class_logits, mask_logits = self.mask_decoder.forward_3d(
            features.levels, features.mask_targets, text=text, generator=generator)
        targets = features.targets
        return ODINOutput(class_logits=class_logits, mask_logits=mask_logits,
                          padded_hw=features.padded_hw, image_hw=features.image_hw,
                          point_to_token=targets.point_to_token, target_points=features.target_points,
                          point_to_voxel=targets.point_to_voxel, voxel_to_token=targets.voxel_to_token,
                          scores_over_points=official)

    def _features_2d(self, rgb: torch.Tensor) -> ODINFeatures:
        x, image_hw, padded_hw = self._normalise(rgb)
        mask_features, multi_scale = self.pixel_decoder(self.backbone(x))
        return ODINFeatures(mode="2d", image_hw=image_hw, padded_hw=padded_hw,
                            multi_scale=multi_scale, mask_features=mask_features)

    def _levels(self, batch: SceneBatch, padded_hw: tuple[int, int]
                ) -> tuple[dict[int, VoxelLevel], torch.Tensor, VoxelLevel | None]:
        """Voxel levels of strides 4, 8, 16, 32 in each scene's frame, the frame origins [B,3]
        and, in official token mode, the stride-4 level of the real readings only (the targets
        when the batch has no target points; None otherwise)."""
        height, width = batch.depth.shape[-2:]
        official = self.config.token_mode == "official"
        depth = batch.depth
        if official:
            from odinseg.data.depth import inpaint_depth  # OpenCV, imported only when needed

            depth = torch.nan_to_num(depth.float(), nan=0.0, posinf=0.0, neginf=0.0).clamp(min=0)
            with warnings.catch_warnings():  # a frame without readings stays at its camera centre
                warnings.simplefilter("ignore")
                depth = inpaint_depth(depth, OFFICIAL_INPAINT_RADIUS, official=True)
        depth = F.pad(depth.to(torch.float64), (0, padded_hw[1] - width, 0, padded_hw[0] - height))
        xyz, valid = unproject(depth, batch.intrinsics.to(torch.float64), batch.cam_to_world.to(torch.float64),
                               stride=4)  # [V,Hp/4,Wp/4,3]
        readings = None
        if official:
            # the official loader pads the unprojected xyz with zeros: padding sits at world 0
            inside = torch.zeros_like(valid)
            inside[:, :-(-height // 4), :-(-width // 4)] = True
            xyz = torch.where(inside[..., None], xyz, torch.zeros((), dtype=xyz.dtype, device=xyz.device))
            readings = valid
            valid = torch.ones_like(valid)
            origins = xyz.new_zeros(batch.num_scenes, 3)
        else:
            origins = frame_origins(xyz, valid, batch.view_offsets, batch.points, batch.point_offsets)
            per_view = origins.repeat_interleave(batch.view_offsets.diff(), dim=0)  # [V,3]
            xyz = xyz - per_view[:, None, None, :]
        levels = {}
        knn_rule = "knnquery" if official else "exact"  # the official kernel's ties and short lists
        for stride in (4, 8, 16, 32):
            step = stride // 4  # the stride-s sample of a cell is the stride-4 sample at (step*i, step*j)
            levels[stride] = build_voxel_level(
                xyz[:, ::step, ::step], valid[:, ::step, ::step], batch.view_offsets, stride=stride,
                voxel_size=self.config.fusion.voxel_size(stride), dtype=self.dtype, knn_rule=knn_rule)
        sensor_targets = None
        if official and batch.points is None:
            sensor_targets = build_voxel_level(xyz, readings, batch.view_offsets, stride=4,
                                               voxel_size=self.config.fusion.voxel_size(4), dtype=self.dtype,
                                               knn_rule=knn_rule)
        return levels, origins, sensor_targets

    def _features_3d(self, batch: SceneBatch) -> ODINFeatures:
        x, image_hw, padded_hw = self._normalise(batch.rgb)
        levels, origins, sensor_targets = self._levels(batch, padded_hw)

        def stage_hook(name: str, feat: torch.Tensor) -> torch.Tensor:
            if name in self.backbone_fusion:
                return self.backbone_fusion[name](feat, levels[STAGE_STRIDES[name]])
            return feat

        features = self.backbone(x, stage_hook=stage_hook)
        multi_scale = self.pixel_decoder.forward_encoder(features)
        if self.decoder_fusion is not None:
            multi_scale = [layer(maps, levels[stride])
                           for layer, maps, stride in zip(self.decoder_fusion, multi_scale, DECODER_STRIDES)]

        points = None
        if batch.points is not None:
            per_point = origins.repeat_interleave(batch.point_offsets.diff(), dim=0)
            points = batch.points.to(torch.float64) - per_point
        targets = build_targets(levels[4] if sensor_targets is None else sensor_targets, points=points, point_offsets=batch.point_offsets,
                                segments=batch.segments, voxel_size=self.config.target.voxel_size,
                                dtype=self.dtype)
        k = self.config.target.k
        stride8, stride4 = levels[8], levels[4]
        upsampled = transfer_to_targets(targets, stride8, stride8.pool(stride8.maps_to_rows(multi_scale[2])), k)
        skip = transfer_to_targets(targets, stride4, stride4.pool(stride4.maps_to_rows(features["res2"])), k)
        bounds = targets.voxel_offsets.tolist()
        counts = targets.voxel_offsets.diff().tolist()
        voxel_feats = torch.cat([
            # the stride-4 level as a [1,C,1,T_b] "image": 1x1 convs, GroupNorm over the scene's voxels
            self.pixel_decoder.forward_output(_row_image(skip_b), _row_image(upsampled_b))[0, :, 0, :].T
            for skip_b, upsampled_b in zip(skip.split(counts), upsampled.split(counts))
        ])  # [sum Tv_b, mask_dim]
        mask_targets = MaskTargets3D(token_feats=pool_tokens(targets, voxel_feats),
                                     voxel_to_token=targets.voxel_to_token, voxel_xyz=targets.voxel_xyz,
                                     voxel_offsets=targets.voxel_offsets, knn_rule=stride4.knn_rule)
        decoder_levels = []
        for maps, stride in zip(multi_scale, DECODER_STRIDES):
            level = levels[stride]
            valid = level.pixel_valid
            decoder_levels.append(DecoderLevel3D(
                feats=level.pool(level.maps_to_rows(maps)), xyz=level.voxel_xyz, offsets=level.voxel_offsets,
                pixel_xyz=level.pixel_xyz[valid], pixel_to_voxel=level.pixel_to_voxel[valid],
                pixel_offsets=_valid_offsets(valid, level.pixel_offsets)))

        if batch.points is not None:
            target_points = [batch.points[batch.points_of(b)] for b in range(batch.num_scenes)]
        else:
            target_points = [(targets.voxel_xyz[s:e].to(torch.float64) + origins[b]).to(batch.depth.dtype)
                             for b, (s, e) in enumerate(zip(bounds, bounds[1:]))]
        return ODINFeatures(mode="3d", image_hw=image_hw, padded_hw=padded_hw, levels=decoder_levels,
                            mask_targets=mask_targets, targets=targets, origins=origins,
                            target_points=target_points)


def _row_image(rows: torch.Tensor) -> torch.Tensor:
    """Token rows [T,C] as a [1,C,1,T] channels-last image, a view: CPU convolutions then run
    as one matrix product (a [1,C,T,1] column takes a slow path)."""
    return rows[None, None].permute(0, 3, 1, 2)


def _valid_offsets(valid: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Offsets [B+1] of the valid rows, given the offsets of all rows."""
    counts = torch.stack([valid[s:e].sum() for s, e in zip(offsets.tolist(), offsets.tolist()[1:])])
    return torch.cat([counts.new_zeros(1), counts.cumsum(0)])

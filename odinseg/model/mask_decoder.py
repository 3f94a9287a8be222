"""The mask decoder shared by 2D and 3D (Mask2Former's masked-attention decoder, as in ODIN).

Q learnable queries (``query_feat``, with a learned position ``query_embed``) go through L
layers; layer i attends to one visual level (round robin over strides 32, 16, 8):
optional text cross-attention (the open-vocabulary slot), masked cross-attention to the
level's tokens, self-attention, FFN; post-norm, dropout 0. Predictions come from the initial
queries and after every layer (L + 1 outputs): class logits from an exchangeable
:class:`ClassHead` and mask logits = dot(MLP3(query), per-token mask features).

Visual tokens: 2D, the pixels of each level with a 2D sine position; 3D, the level's voxels
(features and the xyz-MLP position averaged per voxel, several scenes padded to one length).
Attention masks come from the previous prediction: bilinear resize of the stride-4 mask
logits to the level (2D) or inverse-distance kNN (k=8) of the target-token logits onto the
level's voxels (3D); a token is masked where sigmoid < 0.5 (logit < 0) and a query whose
whole row is masked attends everywhere. In training, 3D cross-attention reads a random
subset of at most ``train_token_samples`` tokens per level and scene (ODIN's sampled
cross-attention).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import nn
from torch.nn import functional as F

from odinseg.errors import InputError
from odinseg.geometry import scatter_mean
from odinseg.geometry.interpolate import IDW_EPS
from odinseg.geometry.knnquery import knn_with_rule
from odinseg.model.position import XYZPositionEncoding, sine_position_2d


@dataclass
class MaskDecoderConfig:
    """dim: query width d; heads; ffn_dim: FFN hidden width; num_queries: Q; layers: L
    decoder layers (L + 1 outputs); mask_dim: width of the mask features (the pixel
    decoder's); train_token_samples: at most this many 3D tokens per level (strides 32, 16, 8)
    as cross-attention keys in training; interpolation_k: neighbours of the 3D attention-mask
    interpolation; text_cross_attention: build the per-layer text cross-attention (the
    open-vocabulary slot); enforce_input_project: a 1x1 input projection even when the
    pixel-decoder width equals ``dim`` (Mask2Former: identity then).
    """

    dim: int = 256
    heads: int = 8
    ffn_dim: int = 2048
    num_queries: int = 100
    layers: int = 9
    mask_dim: int = 256
    train_token_samples: tuple[int, int, int] = (800, 3200, 12800)
    interpolation_k: int = 8
    text_cross_attention: bool = False
    enforce_input_project: bool = False


# ---------------------------------------------------------------------------- layers


def _xavier_(module: nn.Module) -> None:
    for parameter in module.parameters():
        if parameter.dim() > 1:
            nn.init.xavier_uniform_(parameter)


class SelfAttentionLayer(nn.Module):
    """Post-norm self-attention: x = LN(x + MHA(x + pos, x + pos, x))."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm = nn.LayerNorm(dim)
        _xavier_(self)

    def forward(self, x: torch.Tensor, query_pos: torch.Tensor) -> torch.Tensor:
        """x: [B,Q,d]; query_pos: [B,Q,d] or [Q,d]."""
        q = x + query_pos
        return self.norm(x + self.self_attn(q, q, x, need_weights=False)[0])


class CrossAttentionLayer(nn.Module):
    """Post-norm cross-attention: x = LN(x + MHA(x + query_pos, memory + pos, memory, mask))."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.multihead_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm = nn.LayerNorm(dim)
        _xavier_(self)

    def forward(
        self,
        x: torch.Tensor,
        memory: torch.Tensor,
        *,
        query_pos: torch.Tensor,
        pos: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        key_padding: torch.Tensor | None = None,
        keep: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """x: [B,Q,d]; memory, pos: [B,N,d]; mask: [B,Q,N] bool (True = may not attend);
        key_padding: [B,N] bool (True = padding); keep: [B] bool, False drops the attention
        update of that batch row (a scene without tokens at this level)."""
        batch, num_queries, _ = x.shape
        key = memory if pos is None else memory + pos
        attn_mask = None
        if mask is not None:
            attn_mask = mask[:, None].expand(batch, self.heads, num_queries, mask.shape[-1])
            attn_mask = attn_mask.reshape(batch * self.heads, num_queries, mask.shape[-1])
        update = self.multihead_attn(x + query_pos, key, memory, attn_mask=attn_mask,
                                     key_padding_mask=key_padding, need_weights=False)[0]
        if keep is not None:
            update = torch.where(keep[:, None, None], update, torch.zeros_like(update))
        return self.norm(x + update)


class FFNLayer(nn.Module):
    """Feed-forward block: post-norm LN(x + W2 relu(W1 x)), or pre-norm x + W2 relu(W1 LN(x))."""

    def __init__(self, dim: int, hidden: int, *, normalize_before: bool = False) -> None:
        super().__init__()
        self.linear1 = nn.Linear(dim, hidden)
        self.linear2 = nn.Linear(hidden, dim)
        self.norm = nn.LayerNorm(dim)
        self.normalize_before = normalize_before
        _xavier_(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.normalize_before:
            return x + self.linear2(F.relu(self.linear1(self.norm(x))))
        return self.norm(x + self.linear2(F.relu(self.linear1(x))))


class MLP(nn.Module):
    """Linear layers with ReLU between them (Mask2Former's ``mask_embed`` with 3 layers)."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int, num_layers: int) -> None:
        super().__init__()
        dims = [in_dim] + [hidden] * (num_layers - 1) + [out_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims, dims[1:]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x) if i == len(self.layers) - 1 else F.relu(layer(x))
        return x


# ---------------------------------------------------------------------------- class heads


@dataclass
class TextTokens:
    """Encoded text for the open-vocabulary slot: feats [B,S,d], padding [B,S] bool (True =
    padding) or None, pos [B,S,d] or None (a learned token position)."""

    feats: torch.Tensor
    padding: torch.Tensor | None = None
    pos: torch.Tensor | None = None


class ClassHead(nn.Module):
    """Interface of the exchangeable class head: ``forward(queries [B,Q,d] (after the decoder
    norm), text: TextTokens | None) -> logits [B,Q,C+1]`` (last column = no object)."""

    num_classes: int

    def forward(self, queries: torch.Tensor, text: TextTokens | None = None) -> torch.Tensor:
        raise NotImplementedError(f"{type(self).__name__} must implement forward")

    def default_text(self) -> TextTokens | None:
        """The text the decoder uses when a forward gets none (an open-vocabulary head's
        default label set); None for closed-vocabulary heads."""
        return None


class LinearClassHead(ClassHead):
    """Closed vocabulary: Linear(d, C+1)."""

    def __init__(self, dim: int, num_classes: int) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.class_embed = nn.Linear(dim, num_classes + 1)

    def forward(self, queries: torch.Tensor, text: TextTokens | None = None) -> torch.Tensor:
        return self.class_embed(queries)


# ---------------------------------------------------------------------------- 3D helpers


def pad_by_offsets(values: torch.Tensor, offsets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows of B scenes, concatenated, as a padded batch.

    values: [N,C]; offsets: [B+1]. Returns ``padded [B,W,C]`` (W = max(Nmax, 1), zeros in
    padding) and ``padding [B,W]`` bool (True = padding).
    """
    counts = offsets.diff()  # [B]
    # at least one (padding) column, so attention always has a key
    batch, width = counts.numel(), max(int(counts.max()) if counts.numel() else 0, 1)
    slot = torch.arange(width, device=values.device)  # [Nmax]
    padding = slot[None, :] >= counts[:, None]  # [B,Nmax]
    rows = (offsets[:-1, None] + slot[None, :]).clamp(max=max(values.shape[0] - 1, 0))
    padded = values.new_zeros(batch, width, values.shape[1])
    if values.shape[0]:
        padded = torch.where(padding[..., None], padded, values[rows])
    return padded, padding


def idw_weights(distances: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """Normalised inverse-distance weights [M,k] (w = 1/(d+1e-8); missing neighbours 0), the
    rule of ``odinseg.geometry.interpolate_idw`` for neighbours that are reused many times."""
    found = indices >= 0
    weights = torch.where(found, 1.0 / (distances.to(torch.float64) + IDW_EPS), 0.0)
    total = weights.sum(dim=1, keepdim=True)
    return weights / torch.where(total > 0, total, 1.0)


@dataclass
class DecoderLevel3D:
    """One visual level of a 3D batch: voxel ``feats [N,C]`` (pooled per voxel), voxel
    centres ``xyz [N,3]`` with ``offsets [B+1]``, and the level's valid pixels (their xyz
    ``pixel_xyz [P,3]``, voxel ``pixel_to_voxel [P]``, ``pixel_offsets [B+1]``) from which
    the position encoding is computed and averaged per voxel."""

    feats: torch.Tensor
    xyz: torch.Tensor
    offsets: torch.Tensor
    pixel_xyz: torch.Tensor
    pixel_to_voxel: torch.Tensor
    pixel_offsets: torch.Tensor


@dataclass
class MaskTargets3D:
    """What 3D masks are predicted on, per scene b: ``token_feats[b] [T_b,C]`` (segments or
    target voxels), ``voxel_to_token[b] [Tv_b]`` (each target voxel's token), the target
    voxel centres ``voxel_xyz [sum Tv_b,3]`` with ``voxel_offsets [B+1]``; ``knn_rule``: how
    the attention masks find their target voxels ("exact" or the official "knnquery",
    ``odinseg.geometry.knnquery``)."""

    token_feats: list[torch.Tensor]
    voxel_to_token: list[torch.Tensor]
    voxel_xyz: torch.Tensor
    voxel_offsets: torch.Tensor
    knn_rule: str = "exact"


# ---------------------------------------------------------------------------- decoder


class MaskDecoder(nn.Module):
    """ODIN / Mask2Former masked-attention decoder (see the module docstring).

    ``forward_2d(multi_scale, mask_features)`` and ``forward_3d(levels, targets)`` return
    ``(class_logits [L+1,B,Q,C+1], mask_logits)`` with mask_logits ``[L+1,B,Q,h,w]`` (2D) or a
    per-scene list of ``[L+1,Q,T_b]`` (3D). ``position_3d=False`` builds a 2D-only decoder
    (Mask2Former's): no 3D position encoding ``pe_layer``, and ``forward_3d`` raises.
    """

    num_levels = 3

    def __init__(
        self,
        config: MaskDecoderConfig,
        *,
        in_channels: int,
        num_classes: int,
        class_head: ClassHead | None = None,
        position_3d: bool = True,
    ) -> None:
        super().__init__()
        d = config.dim
        if d % config.heads:
            raise InputError(f"decoder.dim: expected a multiple of decoder.heads={config.heads}, got {d}")
        if config.layers < 0:
            raise InputError(f"decoder.layers: expected >= 0, got {config.layers}")
        self.config = config
        self.num_queries = config.num_queries
        # the 3D position encoding; None in a 2D-only decoder (Mask2Former), which has no 3D path
        self.pe_layer = XYZPositionEncoding(d) if position_3d else None
        self.transformer_self_attention_layers = nn.ModuleList(
            SelfAttentionLayer(d, config.heads) for _ in range(config.layers))
        self.transformer_cross_attention_layers = nn.ModuleList(
            CrossAttentionLayer(d, config.heads) for _ in range(config.layers))
        self.transformer_ffn_layers = nn.ModuleList(
            FFNLayer(d, config.ffn_dim) for _ in range(config.layers))
        self.transformer_text_cross_attention_layers = nn.ModuleList(
            CrossAttentionLayer(d, config.heads) for _ in range(config.layers)
        ) if config.text_cross_attention else None
        self.decoder_norm = nn.LayerNorm(d)
        self.query_feat = nn.Embedding(config.num_queries, d)
        self.query_embed = nn.Embedding(config.num_queries, d)
        self.level_embed = nn.Embedding(self.num_levels, d)
        self.input_proj = nn.ModuleList()
        for _ in range(self.num_levels):
            if in_channels != d or config.enforce_input_project:
                conv = nn.Conv2d(in_channels, d, kernel_size=1)
                nn.init.kaiming_uniform_(conv.weight, a=1)  # detectron2's c2_xavier_fill
                nn.init.zeros_(conv.bias)
                self.input_proj.append(conv)
            else:
                self.input_proj.append(nn.Sequential())
        self.class_head = class_head if class_head is not None else LinearClassHead(d, num_classes)
        self.mask_embed = MLP(d, d, config.mask_dim, 3)

    # ------------------------------------------------------------------ token preparation

    def _project_tokens(self, level: int, feats: torch.Tensor) -> torch.Tensor:
        """input_proj (a 1x1 conv) on token rows feats [N,C] -> [N,d]."""
        proj = self.input_proj[level]
        if isinstance(proj, nn.Conv2d):
            feats = F.linear(feats, proj.weight.flatten(1), proj.bias)
        return feats + self.level_embed.weight[level]

    def memories_2d(self, multi_scale: list[torch.Tensor]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per level (strides 32, 16, 8): tokens [B,h*w,d] and sine positions [1,h*w,d]."""
        out = []
        for level, x in enumerate(multi_scale):
            tokens = self.input_proj[level](x).flatten(2).transpose(1, 2) + self.level_embed.weight[level]
            h, w = x.shape[-2:]
            pos = sine_position_2d(1, h, w, self.config.dim, device=x.device, dtype=tokens.dtype)
            out.append((tokens, pos.flatten(2).transpose(1, 2)))  # [1,h*w,d]
        return out

    # ------------------------------------------------------------------ heads

    def _heads(self, output: torch.Tensor, text: TextTokens | None) -> tuple[torch.Tensor, torch.Tensor]:
        normed = self.decoder_norm(output)
        return self.class_head(normed, text), self.mask_embed(normed)

    def _check_text(self, text: TextTokens | None, batch: int) -> TextTokens | None:
        """text (or the class head's default) with its batch matching the queries' (one
        prompt [1,S,d] is shared by all)."""
        if text is None:
            text = self.class_head.default_text()
        if text is None:
            return None
        if self.transformer_text_cross_attention_layers is None:
            raise InputError("text: this decoder has no text cross-attention "
                             "(set decoder.text_cross_attention=true)")
        rows = text.feats.shape[0]
        if rows == batch:
            return text
        if rows != 1:
            raise InputError(f"text: expected 1 or {batch} prompt rows, got feats {tuple(text.feats.shape)}")

        def expand(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x.expand(batch, *x.shape[1:])

        return replace(text, feats=expand(text.feats), padding=expand(text.padding), pos=expand(text.pos))

    def _layer(
        self,
        i: int,
        output: torch.Tensor,
        query_pos: torch.Tensor,
        memory: torch.Tensor,
        pos: torch.Tensor,
        mask: torch.Tensor,
        key_padding: torch.Tensor | None,
        keep: torch.Tensor | None,
        text: TextTokens | None,
    ) -> torch.Tensor:
        if text is not None:
            output = self.transformer_text_cross_attention_layers[i](
                output, text.feats, query_pos=query_pos, pos=text.pos, key_padding=text.padding)
        output = self.transformer_cross_attention_layers[i](
            output, memory, query_pos=query_pos, pos=pos, mask=mask, key_padding=key_padding, keep=keep)
        output = self.transformer_self_attention_layers[i](output, query_pos)
        return self.transformer_ffn_layers[i](output)

    def _initial_queries(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        output = self.query_feat.weight[None].expand(batch, -1, -1)  # [B,Q,d]
        return output, self.query_embed.weight[None].expand(batch, -1, -1)

    # ------------------------------------------------------------------ 2D

    def forward_2d(
        self,
        multi_scale: list[torch.Tensor],
        mask_features: torch.Tensor,
        *,
        text: TextTokens | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """multi_scale: [B,C,h_l,w_l] for strides 32, 16, 8; mask_features: [B,mask_dim,h4,w4].
        Returns class logits [L+1,B,Q,C+1] and mask logits [L+1,B,Q,h4,w4]."""
        text = self._check_text(text, mask_features.shape[0])
        memories = self.memories_2d(multi_scale)
        sizes = [x.shape[-2:] for x in multi_scale]
        output, query_pos = self._initial_queries(mask_features.shape[0])
        classes, masks = [], []

        def predict(out: torch.Tensor) -> None:
            class_logits, embed = self._heads(out, text)
            classes.append(class_logits)
            masks.append(torch.einsum("bqc,bchw->bqhw", embed, mask_features))

        predict(output)
        for i in range(self.config.layers):
            level = i % self.num_levels
            memory, pos = memories[level]
            with torch.no_grad():
                resized = F.interpolate(masks[-1], size=sizes[level], mode="bilinear", align_corners=False)
                mask = finalize_attention_mask(resized.flatten(2) < 0)  # sigmoid < 0.5, [B,Q,h*w]
            output = self._layer(i, output, query_pos, memory, pos, mask, None, None, text)
            predict(output)
        return torch.stack(classes), torch.stack(masks)

    # ------------------------------------------------------------------ 3D

    def memories_3d(self, levels: list[DecoderLevel3D]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per level: projected tokens [N,d] and positions [N,d] (rows of all scenes)."""
        out = []
        for level, lv in enumerate(levels):
            pos = scatter_mean(self.pe_layer(lv.pixel_xyz, lv.pixel_offsets), lv.pixel_to_voxel,
                               lv.xyz.shape[0])
            out.append((self._project_tokens(level, lv.feats), pos))
        return out

    def forward_3d(
        self,
        levels: list[DecoderLevel3D],
        targets: MaskTargets3D,
        *,
        text: TextTokens | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """levels: strides 32, 16, 8 (voxel tokens); targets: the mask tokens per scene.
        Returns class logits [L+1,B,Q,C+1] and a per-scene list of mask logits [L+1,Q,T_b]."""
        if self.pe_layer is None:
            raise InputError("mask decoder: built without the 3D position encoding (2D only)")
        batch = targets.voxel_offsets.numel() - 1
        text = self._check_text(text, batch)
        memories = self.memories_3d(levels)
        k = self.config.interpolation_k
        # Target voxels each level voxel reads its attention-mask logit from (fixed per forward).
        interpolation = []
        with torch.no_grad():
            for lv in levels:
                distances, indices = knn_with_rule(lv.xyz, targets.voxel_xyz, k, rule=targets.knn_rule,
                                                   query_offsets=lv.offsets,
                                                   reference_offsets=targets.voxel_offsets)
                local = torch.where(indices >= 0, indices - targets.voxel_offsets[:-1].repeat_interleave(
                    lv.offsets.diff())[:, None], 0)  # scene-local target voxel, [N,k]
                interpolation.append((local, idw_weights(distances, indices)))

        output, query_pos = self._initial_queries(batch)
        classes: list[torch.Tensor] = []
        masks: list[list[torch.Tensor]] = []

        def predict(out: torch.Tensor) -> None:
            class_logits, embed = self._heads(out, text)
            classes.append(class_logits)
            masks.append([embed[b] @ feats.T for b, feats in enumerate(targets.token_feats)])

        predict(output)
        for i in range(self.config.layers):
            level = i % self.num_levels
            lv = levels[level]
            tokens, pos = memories[level]
            rows = self._token_rows(lv.offsets, level, generator)  # per scene
            memory, key_padding = pad_by_offsets(tokens[torch.cat(rows)], _offsets_of(rows))
            pos_padded, _ = pad_by_offsets(pos[torch.cat(rows)], _offsets_of(rows))
            with torch.no_grad():
                mask = attention_mask_3d(masks[-1], targets.voxel_to_token, interpolation[level], rows,
                                         key_padding.shape[1])
                mask = finalize_attention_mask(mask, key_padding)
            empty = key_padding.all(-1)  # scenes without tokens at this level: no update
            output = self._layer(i, output, query_pos, memory, pos_padded, mask, None, ~empty, text)
            predict(output)
        per_scene = [torch.stack([m[b] for m in masks]) for b in range(batch)]
        return torch.stack(classes), per_scene

    def _token_rows(self, offsets: torch.Tensor, level: int,
                    generator: torch.Generator | None) -> list[torch.Tensor]:
        """Global token rows each scene's queries attend to: all, or a random subset in training."""
        limit = self.config.train_token_samples[level]
        rows = []
        for start, end in zip(offsets.tolist(), offsets.tolist()[1:]):
            count = end - start
            if self.training and count > limit:
                device = offsets.device if generator is None else generator.device
                pick = torch.randperm(count, generator=generator, device=device)[:limit].to(offsets.device)
                rows.append(start + pick.sort().values)
            else:
                rows.append(torch.arange(start, end, device=offsets.device))
        return rows


def attention_mask_3d(
    logits: list[torch.Tensor],
    voxel_to_token: list[torch.Tensor],
    interpolation: tuple[torch.Tensor, torch.Tensor],
    rows: list[torch.Tensor],
    width: int,
) -> torch.Tensor:
    """Attention mask [B,Q,width] (True = masked, padding True) of the chosen level tokens.

    logits[b]: [Q,T_b] target-token mask logits of scene b; voxel_to_token[b]: [Tv_b];
    interpolation: (neighbors [N,k] scene-local target voxels, weights [N,k]) of every level
    token; rows[b]: the level tokens (global rows) scene b attends to. Each token reads the
    IDW mix of its neighbouring target voxels' logits; masked where that is < 0.
    """
    neighbors, weights = interpolation
    out = []
    for b, scene_rows in enumerate(rows):
        token_logits = logits[b].T.contiguous()  # [T_b,Q]: gathering rows is cache friendly
        idx = voxel_to_token[b][neighbors[scene_rows]]  # [n,k] token of each neighbouring voxel
        w = weights[scene_rows].to(token_logits.dtype)  # [n,k]
        value = token_logits.new_zeros(idx.shape[0], token_logits.shape[1])  # [n,Q]
        for j in range(idx.shape[1]):
            value = value + w[:, j:j + 1] * token_logits.index_select(0, idx[:, j])
        out.append(F.pad(value.T < 0, (0, width - idx.shape[0]), value=True))
    return torch.stack(out)


def finalize_attention_mask(mask: torch.Tensor, key_padding: torch.Tensor | None = None) -> torch.Tensor:
    """mask [B,Q,N] (True = masked) with padding [B,N] masked too; a query whose every real
    token is masked attends to all real tokens; a batch row without real tokens attends to
    everything (its update is dropped by the caller), so no softmax row is empty."""
    if key_padding is None:
        return mask & ~mask.all(-1, keepdim=True)
    padding = key_padding[:, None, :]  # [B,1,N]
    mask = mask | padding
    mask = torch.where(mask.all(-1, keepdim=True), padding.expand_as(mask), mask)
    return mask & ~key_padding.all(-1)[:, None, None]


def _offsets_of(rows: list[torch.Tensor]) -> torch.Tensor:
    counts = torch.tensor([0] + [r.numel() for r in rows], device=rows[0].device)
    return counts.cumsum(0)


__all__ = [
    "ClassHead",
    "CrossAttentionLayer",
    "DecoderLevel3D",
    "FFNLayer",
    "LinearClassHead",
    "MLP",
    "MaskDecoder",
    "MaskDecoderConfig",
    "MaskTargets3D",
    "SelfAttentionLayer",
    "TextTokens",
    "attention_mask_3d",
    "finalize_attention_mask",
    "idw_weights",
    "pad_by_offsets",
]

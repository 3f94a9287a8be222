"""ODIN's 3D cross-view fusion: kNN attention over the voxelized sensor points of all views.

A 3D layer works on one stride's feature maps of a scene batch: every pixel with a depth
reading is lifted to 3D (``odinseg.geometry.unproject``, top-left pixel of each stride x
stride cell), the points are voxelized (2 / 4 / 8 / 16 cm for strides 4 / 8 / 16 / 32) in
the scene's internal frame and features and xyz are mean-pooled per voxel. Each voxel attends
to its k = 8 nearest voxels (itself included; computed once per level and reused): keys =
neighbour feature + MLP(p_j - p_i), values = neighbour feature, query = LN(x) + MLP(0),
8 heads, then a pre-norm FFN (4d) and a LayerNorm. Each pixel then takes its voxel's
feature; pixels without depth make no token and keep their 2D feature.

Internal frame: a scene's origin is the minimum corner of its valid stride-4 points (and
target points) snapped down to the 16 cm grid. Every voxel size divides 16 cm, so the voxel
grid and every coordinate the network sees are unchanged by a global translation of the
input by a multiple of 16 cm, and shift by less than one coarse voxel otherwise.

``CrossViewAttention`` is the bare stack (the pixel decoder's per-scale 3D layer);
``CrossViewFusion`` wraps it for a backbone stage: 1x1 conv + GroupNorm to d, the stack,
1x1 conv + GroupNorm back, residual add (at pixels with depth).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn
from torch.nn import functional as F

from odinseg.errors import InputError
from odinseg.geometry import scatter_mean, voxelize
from odinseg.geometry.knnquery import KNN_RULES, knn_with_rule
from odinseg.model.mask_decoder import FFNLayer

# The grid (metres) the internal frame is snapped to; every voxel size divides it.
FRAME_GRID = 0.16
# Queries per chunk of the kNN attention (bounds the [chunk,k,d] working set).
ATTENTION_CHUNK = 32768


@dataclass
class FusionConfig:
    """mode: "interleaved" (3D layers after res3/res4/res5 and in the pixel decoder),
    "after_backbone" (pixel decoder only: the paper's "no interleaving"), "none" (no 3D
    layers; 3D upsampling and the 3D decoder stay).
    dim: width d of the backbone fusion blocks; heads; ffn_dim (None = 4d); k neighbours;
    backbone_layers: 3D layers after res3, res4, res5; decoder_layers: per pixel-decoder scale.
    voxel_sizes: metres for strides 4, 8, 16, 32.
    """

    mode: Literal["interleaved", "after_backbone", "none"] = "interleaved"
    dim: int = 256
    heads: int = 8
    ffn_dim: int | None = None
    k: int = 8
    backbone_layers: tuple[int, int, int] = (2, 6, 2)
    decoder_layers: int = 1
    voxel_sizes: tuple[float, float, float, float] = (0.02, 0.04, 0.08, 0.16)

    def voxel_size(self, stride: int) -> float:
        return self.voxel_sizes[(4, 8, 16, 32).index(stride)]


FUSION_MODES = ("interleaved", "after_backbone", "none")


# ---------------------------------------------------------------------------- geometry


def frame_origins(
    xyz: torch.Tensor,
    valid: torch.Tensor,
    view_offsets: torch.Tensor,
    points: torch.Tensor | None = None,
    point_offsets: torch.Tensor | None = None,
    grid: float = FRAME_GRID,
) -> torch.Tensor:
    """Internal-frame origin of each scene: [B,3] float64.

    xyz: [V,h,w,3] world points, valid: [V,h,w]; optional target points [M,3] with
    point_offsets. The origin is the minimum corner of the scene's valid points (and target
    points) rounded down to a multiple of ``grid``. A scene with no valid point and no
    target point is an InputError.
    """
    origins = []
    bounds = view_offsets.tolist()
    for b, (start, end) in enumerate(zip(bounds, bounds[1:])):
        candidates = [xyz[start:end][valid[start:end]].to(torch.float64)]
        if points is not None:
            candidates.append(points[int(point_offsets[b]):int(point_offsets[b + 1])].to(torch.float64))
        scene = torch.cat(candidates)
        if scene.shape[0] == 0:
            raise InputError(f"depth: scene {b} has no valid depth reading in any view "
                             "(expected depth > 0 somewhere for 3D mode)")
        if points is not None and bool(valid[start:end].sum() == 0):
            raise InputError(f"depth: scene {b} has target points but no valid depth reading "
                             "to take features from")
        origins.append(torch.floor(scene.min(0).values / grid) * grid)
    return torch.stack(origins)


@dataclass
class VoxelLevel:
    """One stride's sensor points of a scene batch, voxelized in the internal frame.

    Pixels are the rows of the flattened maps [V*h*w] (view-major, then row, column).
    ``pixel_xyz [V*h*w,3]`` internal-frame points (finite; meaningless where invalid),
    ``pixel_valid [V*h*w]``, ``pixel_to_voxel [V*h*w]`` (-1 where invalid), ``pixel_offsets``
    and ``voxel_offsets`` [B+1], ``voxel_xyz [N,3]`` mean point per voxel. ``knn_rule``:
    how neighbours among these voxels, and interpolation from them, are found ("exact" or
    "knnquery", :meth:`neighbors`).
    """

    stride: int
    voxel_size: float
    shape: tuple[int, int, int]
    pixel_xyz: torch.Tensor
    pixel_valid: torch.Tensor
    pixel_to_voxel: torch.Tensor
    pixel_offsets: torch.Tensor
    voxel_xyz: torch.Tensor
    voxel_offsets: torch.Tensor
    knn_rule: str = "exact"
    _neighbors: dict[int, torch.Tensor] = field(default_factory=dict, repr=False)

    @property
    def num_voxels(self) -> int:
        return int(self.voxel_xyz.shape[0])

    def neighbors(self, k: int) -> torch.Tensor:
        """k nearest voxels of each voxel within its scene (itself among them): [N,k].
        ``knn_rule`` "exact" (ours): ties by index, -1 in the slots of a scene with fewer
        than k voxels; "knnquery" (the official kernel, ``odinseg.geometry.knnquery``): the
        heap's choice among tied voxels, and the scene's first voxel in those slots."""
        if k not in self._neighbors:
            self._neighbors[k] = knn_with_rule(self.voxel_xyz, self.voxel_xyz, k, rule=self.knn_rule,
                                               query_offsets=self.voxel_offsets,
                                               reference_offsets=self.voxel_offsets)[1]
        return self._neighbors[k]

    def pool(self, pixel_feats: torch.Tensor) -> torch.Tensor:
        """Mean per voxel of pixel rows [V*h*w,C] -> [N,C]."""
        return scatter_mean(pixel_feats, self.pixel_to_voxel, self.num_voxels)

    def scatter_back(self, voxel_feats: torch.Tensor, pixel_feats: torch.Tensor) -> torch.Tensor:
        """Each valid pixel takes its voxel's row; invalid pixels keep ``pixel_feats``: [V*h*w,C]."""
        gathered = voxel_feats[self.pixel_to_voxel.clamp(min=0)]
        return torch.where(self.pixel_valid[:, None], gathered, pixel_feats)

    def maps_to_rows(self, maps: torch.Tensor) -> torch.Tensor:
        """[V,C,h,w] -> [V*h*w,C]."""
        return maps.permute(0, 2, 3, 1).reshape(-1, maps.shape[1])

    def rows_to_maps(self, rows: torch.Tensor) -> torch.Tensor:
        """[V*h*w,C] -> [V,C,h,w]."""
        views, h, w = self.shape
        return rows.view(views, h, w, -1).permute(0, 3, 1, 2)


def build_voxel_level(
    xyz: torch.Tensor,
    valid: torch.Tensor,
    view_offsets: torch.Tensor,
    *,
    stride: int,
    voxel_size: float,
    dtype: torch.dtype,
    knn_rule: str = "exact",
) -> VoxelLevel:
    """Voxelize each scene's valid points of one stride.

    xyz: [V,h,w,3] internal-frame points (float64 preferred), valid: [V,h,w], view_offsets
    [B+1]. Voxels never merge across scenes; they are numbered scene by scene. knn_rule:
    "exact" or "knnquery", how neighbours are found (see :meth:`VoxelLevel.neighbors`).
    """
    if knn_rule not in KNN_RULES:
        raise InputError(f"knn_rule: expected one of {KNN_RULES}, got {knn_rule!r}")
    views, h, w, _ = xyz.shape
    rows = xyz.reshape(-1, 3)
    valid_rows = valid.reshape(-1)
    pixel_offsets = view_offsets * (h * w)
    index = torch.full_like(valid_rows, -1, dtype=torch.int64)
    counts = [0]
    bounds = pixel_offsets.tolist()
    for start, end in zip(bounds, bounds[1:]):
        scene_index, num = voxelize(rows[start:end], voxel_size, valid_rows[start:end])
        index[start:end] = torch.where(scene_index >= 0, scene_index + sum(counts), scene_index)
        counts.append(num)
    voxel_offsets = torch.tensor(counts, device=xyz.device).cumsum(0)
    num_voxels = int(voxel_offsets[-1])
    voxel_xyz = scatter_mean(rows.to(torch.float64), index, num_voxels).to(dtype)
    safe_rows = torch.where(valid_rows[:, None], rows, torch.zeros((), dtype=rows.dtype, device=rows.device))
    return VoxelLevel(stride=stride, voxel_size=voxel_size, shape=(views, h, w),
                      pixel_xyz=safe_rows.to(dtype), pixel_valid=valid_rows, pixel_to_voxel=index,
                      pixel_offsets=pixel_offsets, voxel_xyz=voxel_xyz, voxel_offsets=voxel_offsets,
                      knn_rule=knn_rule)


# ---------------------------------------------------------------------------- attention


def relative_position_mlp(dim: int) -> nn.Sequential:
    """Linear(3,d) - LayerNorm - ReLU - Linear(d,d): embeds p_j - p_i (and 0 for the query)."""
    mlp = nn.Sequential(nn.Linear(3, dim), nn.LayerNorm(dim), nn.ReLU(), nn.Linear(dim, dim))
    for parameter in mlp.parameters():
        if parameter.dim() > 1:
            nn.init.xavier_uniform_(parameter)
    return mlp


def knn_attention_reference(
    query: torch.Tensor,
    feats: torch.Tensor,
    neighbors: torch.Tensor,
    pos_hidden: torch.Tensor,
    pos_weight: torch.Tensor,
    pos_bias: torch.Tensor,
    in_proj_weight: torch.Tensor,
    in_proj_bias: torch.Tensor,
    out_proj_weight: torch.Tensor,
    out_proj_bias: torch.Tensor,
    heads: int,
) -> torch.Tensor:
    """Plain kNN attention with relative-position keys.

    key_pos[i,j] = pos_weight @ pos_hidden[i,j] + pos_bias (the last Linear of the position
    MLP); keys = W_k (feats[j] + key_pos[i,j]) + b_k, values = W_v feats[j] + b_v.
    query: [N,d] (normalised, query position added); feats: [T,d] the tokens neighbours index;
    neighbors: [N,k] rows of feats (-1 = missing, ignored); pos_hidden: [N,k,d]. Attention
    weights in nn.MultiheadAttention's layout. Returns [N,d].
    """
    num, dim = query.shape
    k = neighbors.shape[1]
    head_dim = dim // heads
    wq, wk, wv = in_proj_weight.chunk(3)
    bq, bk, bv = in_proj_bias.chunk(3)
    found = neighbors >= 0
    gathered = feats[neighbors.clamp(min=0)]  # [N,k,d]
    key_pos = F.linear(pos_hidden, pos_weight, pos_bias)  # [N,k,d]
    q = F.linear(query, wq, bq).view(num, heads, head_dim)
    keys = F.linear(gathered + key_pos, wk, bk).view(num, k, heads, head_dim)
    values = F.linear(gathered, wv, bv).view(num, k, heads, head_dim)
    scores = torch.einsum("nhc,nkhc->nhk", q, keys) / math.sqrt(head_dim)
    scores = scores.masked_fill(~found[:, None, :], float("-inf"))
    out = torch.einsum("nhk,nkhc->nhc", scores.softmax(-1), values).reshape(num, dim)
    return F.linear(out, out_proj_weight, out_proj_bias)


def knn_attention_factorized(
    query: torch.Tensor,
    feats: torch.Tensor,
    neighbors: torch.Tensor,
    pos_hidden: torch.Tensor,
    pos_weight: torch.Tensor,
    pos_bias: torch.Tensor,
    in_proj_weight: torch.Tensor,
    in_proj_bias: torch.Tensor,
    out_proj_weight: torch.Tensor,
    out_proj_bias: torch.Tensor,
    heads: int,
    chunk: int = ATTENTION_CHUNK,
) -> torch.Tensor:
    """Same result as :func:`knn_attention_reference` with no per-neighbour projection.

    Per head h the score is q_h . (W_k,h (x_j + P h_ij + p) + b_k,h) = u_h . x_j
    + w_h . h_ij + const, with u_h = W_k,h^T q_h, w_h = (W_k,h P)^T q_h (P, p: the position
    MLP's last Linear) and a constant per (i, h) that softmax ignores. Values: the weighted
    mean of the raw neighbour features is projected once, W_v,h (sum_j a_j x_j) + b_v,h,
    since the weights sum to 1. Only raw features are gathered and every matrix product runs
    per token, not per neighbour (N*d*d work instead of N*k*d*d). ``chunk`` queries at a time.
    """
    num, dim = query.shape
    head_dim = dim // heads
    wq, wk, wv = in_proj_weight.chunk(3)
    bq, _, bv = in_proj_bias.chunk(3)
    # [h,c,2d]: q_h -> (u_h, w_h), one batched product over heads (c = d / h)
    to_uw = torch.cat([wk, wk @ pos_weight], dim=1).view(heads, head_dim, 2 * dim)
    wv_heads = wv.view(heads, head_dim, dim)  # [h,c,d]
    scale = 1.0 / math.sqrt(head_dim)
    outputs = []
    for start in range(0, num, chunk):
        end = min(start + chunk, num)
        idx = neighbors[start:end]
        n, k = idx.shape
        found = idx >= 0
        gathered = feats.index_select(0, idx.clamp(min=0).flatten()).view(n, k, dim)  # [n,k,d]
        q = F.linear(query[start:end], wq, bq).view(n, heads, head_dim).transpose(0, 1)  # [h,n,c]
        uw = torch.bmm(q, to_uw).permute(1, 2, 0)  # [n,2d,h]
        scores = torch.bmm(gathered, uw[:, :dim]) + torch.bmm(pos_hidden[start:end], uw[:, dim:])
        scores = (scores * scale).masked_fill(~found[:, :, None], float("-inf"))  # [n,k,h]
        mixed = torch.bmm(scores.softmax(1).transpose(1, 2), gathered)  # [n,h,d]
        values = torch.einsum("nhd,hcd->nhc", mixed, wv_heads).reshape(n, dim) + bv
        outputs.append(values)
    out = torch.cat(outputs) if len(outputs) != 1 else outputs[0]
    return F.linear(out, out_proj_weight, out_proj_bias)


def knn_attention_gathered(
    query: torch.Tensor,
    feats: torch.Tensor,
    neighbors: torch.Tensor,
    pos_hidden: torch.Tensor,
    pos_weight: torch.Tensor,
    pos_bias: torch.Tensor,
    in_proj_weight: torch.Tensor,
    in_proj_bias: torch.Tensor,
    out_proj_weight: torch.Tensor,
    out_proj_bias: torch.Tensor,
    heads: int,
) -> torch.Tensor:
    """Same result as :func:`knn_attention_reference`, projecting tokens before gathering.

    Keys W_k (x_j + P h_ij + p) + b_k = (W_k x_j) + (W_k P) h_ij + (W_k p + b_k): the feature
    part and the values W_v x_j are projected once per token and gathered; the position part
    is one large matrix product over all (i, j) pairs. Scores and the weighted sum of values
    are elementwise products over [N,k,d] (CPU: large GEMMs instead of the factorized
    form's N tiny batched ones, about 1.6x faster forward + backward at N = 3.4k, d = 96).
    """
    num, dim = query.shape
    k = neighbors.shape[1]
    head_dim = dim // heads
    wq, wk, wv = in_proj_weight.chunk(3)
    bq, bk, bv = in_proj_bias.chunk(3)
    found = neighbors >= 0
    projected = F.linear(feats, torch.cat([wk, wv]))  # [T,2d]: W_k x, W_v x per token
    gathered = projected.index_select(0, neighbors.clamp(min=0).flatten()).view(num, k, 2 * dim)
    key_pos = F.linear(pos_hidden, wk @ pos_weight, wk @ pos_bias + bk)  # [N,k,d]
    keys = (gathered[..., :dim] + key_pos).view(num, k, heads, head_dim)
    q = F.linear(query, wq, bq).view(num, 1, heads, head_dim) / math.sqrt(head_dim)
    scores = (keys * q).sum(-1).masked_fill(~found[:, :, None], float("-inf"))  # [N,k,h]
    values = gathered[..., dim:].view(num, k, heads, head_dim)
    out = (scores.softmax(1)[..., None] * values).sum(1).reshape(num, dim) + bv
    return F.linear(out, out_proj_weight, out_proj_bias)


# The one place that picks the implementation ("gathered" is the fast path on CPU).
KNN_ATTENTION = {"gathered": knn_attention_gathered, "factorized": knn_attention_factorized,
                 "reference": knn_attention_reference}


class KNNAttention(nn.Module):
    """Multi-head attention of each token to its k neighbours with relative-position keys.

    Parameters in nn.MultiheadAttention's layout (``in_proj_weight [3d,d]``, ``in_proj_bias``,
    ``out_proj``) so official weights map one to one.
    """

    def __init__(self, dim: int, heads: int, impl: str = "gathered") -> None:
        super().__init__()
        if dim % heads:
            raise InputError(f"fusion dim: expected a multiple of heads={heads}, got {dim}")
        if impl not in KNN_ATTENTION:
            raise InputError(f"impl: expected one of {sorted(KNN_ATTENTION)}, got {impl!r}")
        self.heads = heads
        self.impl = impl
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        self.out_proj = nn.Linear(dim, dim)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.xavier_uniform_(self.out_proj.weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, query: torch.Tensor, feats: torch.Tensor, neighbors: torch.Tensor,
                pos_hidden: torch.Tensor, pos_linear: nn.Linear) -> torch.Tensor:
        """query: [N,d]; feats: [N,d] (keys/values before projection); neighbors: [N,k];
        pos_hidden: [N,k,d] the position MLP before its last Linear ``pos_linear``. -> [N,d]"""
        return KNN_ATTENTION[self.impl](query, feats, neighbors, pos_hidden, pos_linear.weight,
                                        pos_linear.bias, self.in_proj_weight, self.in_proj_bias,
                                        self.out_proj.weight, self.out_proj.bias, self.heads)


class CrossViewLayer(nn.Module):
    """x = x + Attn(LN(x) + qpos, keys x_j + kpos_ij, values x_j); x = x + FFN(LN(x)); x = LN(x)."""

    def __init__(self, dim: int, heads: int, ffn_dim: int) -> None:
        super().__init__()
        self.attn = KNNAttention(dim, heads)
        self.norm = nn.LayerNorm(dim)
        self.ffn = FFNLayer(dim, ffn_dim, normalize_before=True)
        self.norm_out = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, neighbors: torch.Tensor, pos_hidden: torch.Tensor,
                pos_linear: nn.Linear, query_pos: torch.Tensor) -> torch.Tensor:
        """x: [N,d]; neighbors: [N,k]; pos_hidden: [N,k,d] with the MLP's last layer
        ``pos_linear`` (kpos = pos_linear(pos_hidden)); query_pos: [d]. Returns [N,d]."""
        x = x + self.attn(self.norm(x) + query_pos, x, neighbors, pos_hidden, pos_linear)
        return self.norm_out(self.ffn(x))


class CrossViewAttention(nn.Module):
    """A stack of 3D layers over one level's voxels, sharing the relative-position MLP and
    the neighbours (ODIN's cross-view block)."""

    def __init__(self, dim: int, num_layers: int, *, heads: int = 8, ffn_dim: int | None = None,
                 k: int = 8) -> None:
        super().__init__()
        self.k = k
        self.pe_layer = relative_position_mlp(dim)
        self.layers = nn.ModuleList(CrossViewLayer(dim, heads, ffn_dim or 4 * dim) for _ in range(num_layers))

    def forward_tokens(self, tokens: torch.Tensor, xyz: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
        """tokens: [N,d] voxel features; xyz: [N,3]; neighbors: [N,k] (-1 = none). Returns [N,d]."""
        found = neighbors >= 0
        relative = xyz[neighbors.clamp(min=0)] - xyz[:, None]  # [N,k,3], p_j - p_i
        relative = torch.where(found[..., None], relative, torch.zeros_like(relative))
        pos_hidden = self.pe_layer[:-1](relative)  # [N,k,d]; the last Linear folds into the attention
        query_pos = self.pe_layer(xyz.new_zeros(1, 3))[0]  # [d]
        for layer in self.layers:
            tokens = layer(tokens, neighbors, pos_hidden, self.pe_layer[-1], query_pos)
        return tokens

    def forward(self, maps: torch.Tensor, level: VoxelLevel) -> torch.Tensor:
        """maps: [V,d,h,w] -> [V,d,h,w]; pixels without depth are returned unchanged."""
        rows = level.maps_to_rows(maps)
        if level.num_voxels == 0:
            return maps
        tokens = self.forward_tokens(level.pool(rows), level.voxel_xyz, level.neighbors(self.k))
        return level.rows_to_maps(level.scatter_back(tokens, rows))


def _groups(channels: int) -> int:
    return math.gcd(32, channels)


class CrossViewFusion(nn.Module):
    """Backbone-stage fusion: x + [valid] * GN(conv1x1(CrossView(GN(conv1x1(x)))))."""

    def __init__(self, in_channels: int, dim: int, num_layers: int, *, heads: int = 8,
                 ffn_dim: int | None = None, k: int = 8) -> None:
        super().__init__()
        self.res_to_trans = nn.Sequential(nn.Conv2d(in_channels, dim, 1), nn.GroupNorm(_groups(dim), dim))
        self.cross_view_attn = CrossViewAttention(dim, num_layers, heads=heads, ffn_dim=ffn_dim, k=k)
        self.trans_to_res = nn.Sequential(nn.Conv2d(dim, in_channels, 1),
                                          nn.GroupNorm(_groups(in_channels), in_channels))
        for conv in (self.res_to_trans[0], self.trans_to_res[0]):
            nn.init.kaiming_uniform_(conv.weight, a=1)  # detectron2's c2_xavier_fill
            nn.init.zeros_(conv.bias)

    def forward(self, maps: torch.Tensor, level: VoxelLevel) -> torch.Tensor:
        """maps: [V,C,h,w] -> [V,C,h,w]."""
        mixed = self.trans_to_res(self.cross_view_attn(self.res_to_trans(maps), level))
        valid = level.pixel_valid.view(level.shape)[:, None].to(maps.dtype)  # [V,1,h,w]
        return maps + mixed * valid


__all__ = [
    "FUSION_MODES",
    "CrossViewAttention",
    "CrossViewFusion",
    "CrossViewLayer",
    "FusionConfig",
    "KNNAttention",
    "VoxelLevel",
    "build_voxel_level",
    "frame_origins",
    "knn_attention_factorized",
    "knn_attention_gathered",
    "knn_attention_reference",
    "relative_position_mlp",
]

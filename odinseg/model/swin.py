"""Swin Transformer backbone (Swin-T / Swin-B) returning res2..res5 (strides 4, 8, 16, 32).

Parameter names follow the official Swin / Mask2Former ``D2SwinTransformer``
(``patch_embed.proj``, ``layers.{i}.blocks.{j}.attn.qkv``, ``layers.{i}.downsample.reduction``,
output norms ``norm0`` .. ``norm3``), so those checkpoints load after dropping their derived
buffers (``relative_position_index``, ``attn_mask``) and the classifier (see
``odinseg.model.convert``). As in the segmentation Swin, feature maps are padded to a multiple
of the window inside every block, so any input size works.

``stage_hook(name, feat [B,C,h,w])`` runs on res3..res5 after the stage's blocks, before patch
merging and before the output norm (ODIN's interleaving point).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from odinseg.model.resnet import StageHook, apply_stage_hook, check_images

# preset name -> (embed_dim, depths, num_heads, window_size, default drop_path_rate)
SWIN_SPECS: dict[str, tuple[int, tuple[int, ...], tuple[int, ...], int, float]] = {
    "swin_tiny": (96, (2, 2, 6, 2), (3, 6, 12, 24), 7, 0.3),
    "swin_base": (128, (2, 2, 18, 2), (4, 8, 16, 32), 12, 0.3),
}
SHIFT_MASK_VALUE = -100.0  # the official value for pairs across shifted-window regions


def window_partition(x: torch.Tensor, window: int) -> torch.Tensor:
    """x: [B,H,W,C] (H, W multiples of window) -> [B*nW, window*window, C]"""
    B, H, W, C = x.shape
    x = x.view(B, H // window, window, W // window, window, C)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(-1, window * window, C)


def window_reverse(windows: torch.Tensor, window: int, H: int, W: int) -> torch.Tensor:
    """windows: [B*nW, window*window, C] -> [B,H,W,C]"""
    C = windows.shape[-1]
    x = windows.view(-1, H // window, W // window, window, window, C)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(-1, H, W, C)


def relative_position_index(window: int) -> torch.Tensor:
    """[window^2, window^2] index into the (2*window-1)^2 bias table (official ordering)."""
    coords = torch.stack(
        torch.meshgrid(torch.arange(window), torch.arange(window), indexing="ij")
    ).flatten(1)  # [2, window^2]
    relative = (coords[:, :, None] - coords[:, None, :]).permute(1, 2, 0) + (window - 1)
    return relative[..., 0] * (2 * window - 1) + relative[..., 1]


def shifted_window_mask(Hp: int, Wp: int, window: int, shift: int, device) -> torch.Tensor:
    """[nW, window^2, window^2] additive mask: 0 within a region, -100 across regions."""
    regions = torch.zeros(1, Hp, Wp, 1, device=device)
    bounds = (slice(0, -window), slice(-window, -shift), slice(-shift, None))
    label = 0
    for h in bounds:
        for w in bounds:
            regions[:, h, w, :] = label
            label += 1
    windows = window_partition(regions, window).squeeze(-1)  # [nW, window^2]
    different = windows.unsqueeze(1) != windows.unsqueeze(2)
    return torch.zeros(different.shape, device=device).masked_fill(different, SHIFT_MASK_VALUE)


class DropPath(nn.Module):
    """Stochastic depth: drops the residual branch per sample with probability ``p``."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        mask = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep)
        return x * mask / keep

    def extra_repr(self) -> str:
        return f"p={self.p}"


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class WindowAttention(nn.Module):
    """Multi-head self-attention inside windows with a learned relative position bias."""

    def __init__(self, dim: int, *, num_heads: int, window: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.window = window
        self.relative_position_bias_table = nn.Parameter(
            torch.zeros((2 * window - 1) ** 2, num_heads)
        )
        # derived from the window size; official checkpoints store it, we rebuild it
        self.register_buffer(
            "relative_position_index", relative_position_index(window), persistent=False
        )
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        nn.init.trunc_normal_(self.relative_position_bias_table, std=0.02)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """x: [B*nW, N, C] (N = window^2); mask: [nW, N, N] additive or None -> [B*nW, N, C]"""
        Bw, N, C = x.shape
        qkv = self.qkv(x).view(Bw, N, 3, self.num_heads, C // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each [B*nW, heads, N, C/heads]
        bias = self.relative_position_bias_table[self.relative_position_index.view(-1)]
        bias = bias.view(N, N, -1).permute(2, 0, 1).to(q.dtype)  # [heads, N, N]
        if mask is None:
            attn_bias = bias.unsqueeze(0).expand(Bw, -1, -1, -1)
        else:
            nW = mask.shape[0]
            attn_bias = bias.unsqueeze(0) + mask.to(q.dtype).unsqueeze(1)  # [nW, heads, N, N]
            attn_bias = attn_bias.repeat(Bw // nW, 1, 1, 1)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_bias)
        return self.proj(out.transpose(1, 2).reshape(Bw, N, C))


class SwinBlock(nn.Module):
    def __init__(
        self, dim: int, *, num_heads: int, window: int, shift: int, drop_path: float,
        mlp_ratio: float = 4.0,
    ) -> None:
        super().__init__()
        self.window = window
        self.shift = shift
        self.norm1 = nn.LayerNorm(dim)
        self.attn = WindowAttention(dim, num_heads=num_heads, window=window)
        self.drop_path = DropPath(drop_path)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, shift_mask: torch.Tensor | None) -> torch.Tensor:
        """x: [B,H,W,C] -> [B,H,W,C]; shift_mask: [nW, N, N] for the padded size."""
        B, H, W, C = x.shape
        y = self.norm1(x)
        pad_b, pad_r = (-H) % self.window, (-W) % self.window
        y = F.pad(y, (0, 0, 0, pad_r, 0, pad_b))
        Hp, Wp = H + pad_b, W + pad_r
        if self.shift:
            y = torch.roll(y, shifts=(-self.shift, -self.shift), dims=(1, 2))
        windows = self.attn(window_partition(y, self.window), shift_mask if self.shift else None)
        y = window_reverse(windows, self.window, Hp, Wp)
        if self.shift:
            y = torch.roll(y, shifts=(self.shift, self.shift), dims=(1, 2))
        x = x + self.drop_path(y[:, :H, :W])
        return x + self.drop_path(self.mlp(self.norm2(x)))


class PatchMerging(nn.Module):
    """2x2 neighbourhood concat (official order x00, x10, x01, x11) -> LayerNorm -> Linear."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(4 * dim)
        self.reduction = nn.Linear(4 * dim, 2 * dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B,H,W,C] -> [B,ceil(H/2),ceil(W/2),2C]"""
        H, W = x.shape[1:3]
        x = F.pad(x, (0, 0, 0, W % 2, 0, H % 2))
        x = torch.cat(
            [x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], dim=-1
        )
        return self.reduction(self.norm(x))


class SwinStage(nn.Module):
    def __init__(
        self, dim: int, *, depth: int, num_heads: int, window: int, drop_paths: list[float],
        downsample: bool,
    ) -> None:
        super().__init__()
        self.window = window
        self.blocks = nn.ModuleList(
            SwinBlock(dim, num_heads=num_heads, window=window,
                      shift=0 if index % 2 == 0 else window // 2, drop_path=drop_paths[index])
            for index in range(depth)
        )
        self.downsample = PatchMerging(dim) if downsample else None

    def forward_blocks(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B,H,W,C] -> [B,H,W,C]"""
        H, W = x.shape[1:3]
        Hp, Wp = H + (-H) % self.window, W + (-W) % self.window
        mask = None
        if len(self.blocks) > 1:
            mask = shifted_window_mask(Hp, Wp, self.window, self.window // 2, x.device)
        for block in self.blocks:
            x = block(x, mask)
        return x


class PatchEmbed(nn.Module):
    def __init__(self, dim: int, patch: int = 4) -> None:
        super().__init__()
        self.patch = patch
        self.proj = nn.Conv2d(3, dim, patch, stride=patch)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B,3,H,W] -> [B,ceil(H/4),ceil(W/4),C]"""
        H, W = x.shape[-2:]
        x = F.pad(x, (0, (-W) % self.patch, 0, (-H) % self.patch))
        return self.norm(self.proj(x).permute(0, 2, 3, 1))


class SwinTransformer(nn.Module):
    """``forward(x [B,3,H,W], stage_hook=None) -> {"res2": [B,C,H/4,W/4], ..., "res5":
    [B,8C,H/32,W/32]}`` (each after its output norm ``norm{i}``)."""

    # the output norms exist only in the segmentation Swin: ImageNet checkpoints lack them
    segmentation_only_prefixes = ("norm0.", "norm1.", "norm2.", "norm3.")

    def __init__(
        self, *, embed_dim: int = 128, depths: tuple[int, ...] = (2, 2, 18, 2),
        num_heads: tuple[int, ...] = (4, 8, 16, 32), window: int = 12,
        drop_path_rate: float = 0.3,
    ) -> None:
        super().__init__()
        self.patch_embed = PatchEmbed(embed_dim)
        drop_paths = torch.linspace(0, drop_path_rate, sum(depths), device="cpu").tolist()
        self.layers = nn.ModuleList()
        self.out_channels: dict[str, int] = {}
        for index, (depth, heads) in enumerate(zip(depths, num_heads)):
            dim = embed_dim * 2**index
            start = sum(depths[:index])
            self.layers.append(
                SwinStage(dim, depth=depth, num_heads=heads, window=window,
                          drop_paths=drop_paths[start : start + depth],
                          downsample=index < len(depths) - 1)
            )
            self.add_module(f"norm{index}", nn.LayerNorm(dim))
            self.out_channels[f"res{index + 2}"] = dim
        self.strides = {"res2": 4, "res3": 8, "res4": 16, "res5": 32}
        self.apply(_init_weights)

    def stem_modules(self) -> list[nn.Module]:
        return [self.patch_embed]

    def stage_modules(self) -> list[nn.Module]:
        """Modules of res2..res5, in order (stage blocks, its patch merging, its output norm)."""
        return [
            nn.ModuleList([stage, getattr(self, f"norm{index}")])
            for index, stage in enumerate(self.layers)
        ]

    def forward(
        self, x: torch.Tensor, stage_hook: StageHook | None = None
    ) -> dict[str, torch.Tensor]:
        check_images(x)
        x = self.patch_embed(x)  # [B,h,w,C]
        features: dict[str, torch.Tensor] = {}
        for index, stage in enumerate(self.layers):
            name = f"res{index + 2}"
            x = stage.forward_blocks(x)
            if stage_hook is not None and name != "res2":
                x = apply_stage_hook(stage_hook, name, x.permute(0, 3, 1, 2)).permute(0, 2, 3, 1)
            norm = getattr(self, f"norm{index}")
            features[name] = norm(x).permute(0, 3, 1, 2).contiguous()
            if stage.downsample is not None:
                x = stage.downsample(x)
        return features


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)

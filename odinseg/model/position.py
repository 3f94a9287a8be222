"""Position encodings: 2D sine for image tokens, a learned xyz MLP for 3D tokens.

2D (DETR / Mask2Former): per pixel, sin/cos of the row and column index normalised to
(0, 2*pi], half the channels each (row first). One implementation serves the pixel decoder
and the mask decoder: ``sine_position_2d`` is ``pixel_decoder.sine_position_encoding_2d``.
3D (ODIN's decoder): Conv1d(3,d) - GroupNorm(1,d) - ReLU - Conv1d(d,d) on the per-pixel
xyz of a scene, the caller averaging it per voxel. GroupNorm(1,d) normalises over all of a
scene's points and channels, so the encoding of a point depends on its scene: it is
computed scene by scene.
"""

from __future__ import annotations

import torch
from torch import nn

from odinseg.model.pixel_decoder import sine_position_encoding_2d as sine_position_2d

__all__ = ["XYZPositionEncoding", "sine_position_2d"]


class XYZPositionEncoding(nn.Module):
    """Learned 3D position encoding: Conv1d(3,d) - GroupNorm(1,d) - ReLU - Conv1d(d,d).

    ``forward(xyz [N,3], offsets [B+1]) -> [N,d]``: GroupNorm statistics are taken over the
    points of each scene separately (rows offsets[b]:offsets[b+1]).
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.position_embedding_head = nn.Sequential(
            nn.Conv1d(3, dim, kernel_size=1),
            nn.GroupNorm(1, dim),
            nn.ReLU(),
            nn.Conv1d(dim, dim, kernel_size=1),
        )
        for parameter in self.parameters():
            if parameter.dim() > 1:
                nn.init.xavier_uniform_(parameter)

    def forward(self, xyz: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        bounds = offsets.tolist()
        pieces = []
        for start, end in zip(bounds, bounds[1:]):
            if end == start:  # GroupNorm of an empty scene is undefined; it has no tokens
                pieces.append(xyz.new_zeros(0, self.dim))
                continue
            scene = xyz[start:end].T[None]  # [1,3,n]
            pieces.append(self.position_embedding_head(scene)[0].T)  # [n,d]
        return torch.cat(pieces) if len(pieces) > 1 else pieces[0]

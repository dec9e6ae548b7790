"""Edge generator of RGM: a small transformer whose embeddings define a soft adjacency per cloud.

One encoder layer (self-attention within each cloud) and one decoder layer (self-attention, then
cross-attention to the other cloud), shared by both clouds; no dropout, no positional encoding.
The embeddings T only build E = softmax(T T^T / sqrt(d)); they are not used as node features.
"""
from __future__ import annotations

import math

import torch
from torch import nn


class EdgeGenerator(nn.Module):
    def __init__(self, dim: int, num_heads: int = 4, ff_dim: int = 1024):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"feature size {dim} must be divisible by num_heads {num_heads}")
        self.encoder = nn.TransformerEncoderLayer(dim, num_heads, ff_dim, dropout=0.0, batch_first=True)
        self.decoder = nn.TransformerDecoderLayer(dim, num_heads, ff_dim, dropout=0.0, batch_first=True)

    def embed(self, fx: torch.Tensor, fy: torch.Tensor, mask_x: torch.Tensor, mask_y: torch.Tensor):
        """fx (B, n, d), fy (B, m, d), masks (B, n) / (B, m) bool (True = real) -> T_X, T_Y."""
        pad_x, pad_y = _padding(mask_x), _padding(mask_y)
        ex = self.encoder(fx, src_key_padding_mask=pad_x)
        ey = self.encoder(fy, src_key_padding_mask=pad_y)
        tx = self.decoder(ex, ey, tgt_key_padding_mask=pad_x, memory_key_padding_mask=pad_y)
        ty = self.decoder(ey, ex, tgt_key_padding_mask=pad_y, memory_key_padding_mask=pad_x)
        return tx, ty

    def forward(self, fx: torch.Tensor, fy: torch.Tensor, mask_x: torch.Tensor, mask_y: torch.Tensor):
        """-> soft adjacencies E_X (B, n, n), E_Y (B, m, m); rows sum to 1 over real nodes, 0 on padding."""
        tx, ty = self.embed(fx, fy, mask_x, mask_y)
        return soft_adjacency(tx, mask_x), soft_adjacency(ty, mask_y)


def _padding(mask: torch.Tensor):
    """The key-padding mask of ``mask`` (B, n) bool (True = real): None at inference when nothing is
    padded (one pair, as the benchmark and rgm-register run), so that attention takes torch's fused
    path: 2.9x faster head on CPU (0.28 -> 0.09 s on a real pair), the same values to float rounding
    (C within 5e-7). Training keeps the mask (no fused path with gradients, so nothing to gain)."""
    if not torch.is_grad_enabled() and bool(mask.all()):
        return None
    return ~mask


def soft_adjacency(t: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """E = softmax(T T^T / sqrt(d)) row-wise over real nodes. t (B, n, d), mask (B, n) -> (B, n, n)."""
    logits = t @ t.transpose(1, 2) / math.sqrt(t.shape[-1])
    logits = logits.masked_fill(~mask[:, None, :], float("-inf"))
    # Padded rows would be all -inf (NaN after softmax) without this fill; they are zeroed below.
    logits = logits.masked_fill(~mask[:, :, None], 0.0)
    e = torch.softmax(logits, dim=-1)
    return e * (mask[:, :, None] & mask[:, None, :]).to(e.dtype)

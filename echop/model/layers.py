"""The post-norm attention block used by the SSR head and the world model (DETR style: positional
encodings are added to queries and keys, never to values)."""

from __future__ import annotations

import torch
from torch import nn


class AttentionLayer(nn.Module):
    """attention -> LN -> FFN (ReLU) -> LN. Self-attention when ``memory`` is None, else cross-attention."""

    def __init__(self, dim: int, heads: int, ffn: int, dropout: float = 0.0):
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ffn, dim))
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None, memory: torch.Tensor | None = None,
                memory_pos: torch.Tensor | None = None) -> torch.Tensor:
        """x [B, Q, C]; memory [B, K, C] (defaults to x). Returns [B, Q, C]."""
        q = x if pos is None else x + pos
        if memory is None:
            k, v = q, x
        else:
            k, v = (memory if memory_pos is None else memory + memory_pos), memory
        x = self.norm1(x + self.attn(q, k, v, need_weights=False)[0])
        return self.norm2(x + self.ffn(x))

"""The latent world model: MLN conditioned on a trajectory, self-attention, and a TokenFuser back to a
dense BEV (spec architecture.md section 6). Used for Current -> Future and, in EchoP's echo pass,
Future -> Current."""

from __future__ import annotations

import torch
from torch import nn

from .layers import AttentionLayer


class MLN(nn.Module):
    """Motion-aware layer norm: gamma(c) * LN(x) + beta(c), c = ReLU(Linear(trajectory)); identity at init."""

    def __init__(self, cond_dim: int, dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)
        self.cond = nn.Sequential(nn.Linear(cond_dim, dim), nn.ReLU())
        self.gamma, self.beta = nn.Linear(dim, dim), nn.Linear(dim, dim)
        nn.init.zeros_(self.gamma.weight), nn.init.ones_(self.gamma.bias)
        nn.init.zeros_(self.beta.weight), nn.init.zeros_(self.beta.bias)

    def forward(self, x: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
        """x [B, N_s, C], trajectory [B, N_t, 2] -> [B, N_s, C]."""
        c = self.cond(trajectory.flatten(1))[:, None]
        return self.gamma(c) * self.norm(x) + self.beta(c)


class TokenFuser(nn.Module):
    """Scene tokens [B, N_s, C] + a dense "original" map [B, HW, C] -> dense BEV [B, HW, C] (no residual)."""

    def __init__(self, dim: int, num_tokens: int, bottleneck: int = 64):
        super().__init__()
        self.norm_tokens = nn.GroupNorm(1, dim)
        self.mix_tokens = nn.Linear(num_tokens, bottleneck)
        self.norm_mixed = nn.GroupNorm(1, dim)
        self.norm_original = nn.GroupNorm(1, dim)
        self.mask = nn.Sequential(nn.Linear(dim, bottleneck), nn.GELU(), nn.Linear(bottleneck, bottleneck), nn.Sigmoid())

    def forward(self, tokens: torch.Tensor, original: torch.Tensor) -> torch.Tensor:
        u = self.norm_mixed(self.mix_tokens(self.norm_tokens(tokens.transpose(1, 2))))  # [B, C, K]
        m = self.mask(self.norm_original(original.transpose(1, 2)).transpose(1, 2))  # [B, HW, K]
        return m @ u.transpose(1, 2)  # [B, HW, C]


class WorldModel(nn.Module):
    """(scene tokens, trajectory, original map) -> predicted dense BEV."""

    def __init__(self, dim: int, heads: int, ffn: int, num_tokens: int, steps: int, layers: int):
        super().__init__()
        self.mln = MLN(2 * steps, dim)
        self.layers = nn.ModuleList(AttentionLayer(dim, heads, ffn) for _ in range(layers))
        self.fuser = TokenFuser(dim, num_tokens)

    def tokens(self, s: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
        x = self.mln(s, trajectory)
        for layer in self.layers:
            x = layer(x)
        return x

    def forward(self, s: torch.Tensor, trajectory: torch.Tensor, original: torch.Tensor) -> torch.Tensor:
        return self.fuser(self.tokens(s, trajectory), original)

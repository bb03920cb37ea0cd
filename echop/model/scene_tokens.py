"""SSR's sparse scene representation: command gate, Scene TokenLearner and latent self-attention
(spec architecture.md sections 5.1-5.3)."""

from __future__ import annotations

import torch
from torch import nn

from .layers import AttentionLayer


class NavigationGate(nn.Module):
    """SE-style channel gate from the command alone: B_navi = B * sigmoid(MLP(embed[cmd]))."""

    def __init__(self, dim: int, num_commands: int = 3):
        super().__init__()
        self.embedding = nn.Parameter(torch.randn(num_commands, dim))
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim), nn.Sigmoid())

    def forward(self, bev: torch.Tensor, cmd: torch.Tensor) -> torch.Tensor:
        """bev [B, HW, C], cmd [B] (command index) -> [B, HW, C]."""
        return bev * self.mlp(self.embedding[cmd])[:, None]


class TokenLearner(nn.Module):
    """TokenLearner v1.1 (MLP variant) over concat(BEV, pos): [B, HW, 2C] -> [B, N_s, 2C].

    ``faithful_view``: reproduce SSR's raw ``view`` of the [HW, N_s] scores as [N_s, HW] (each token's
    logits then come from a strip of cells) instead of the clean transpose (spec 5.2)."""

    def __init__(self, in_dim: int, num_tokens: int, hidden: int = 64, faithful_view: bool = False):
        super().__init__()
        self.norm = nn.GroupNorm(1, in_dim, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, num_tokens))
        self.num_tokens, self.faithful_view = num_tokens, faithful_view

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, HW, C = x.shape
        scores = self.mlp(self.norm(x.transpose(1, 2)).transpose(1, 2))  # [B, HW, N_s]
        scores = scores.reshape(B, self.num_tokens, HW) if self.faithful_view else scores.transpose(1, 2)
        return scores.softmax(-1) @ x  # [B, N_s, 2C], weights applied to the un-normalised input


class SceneEncoder(nn.Module):
    """BEV + command -> scene tokens S [B, N_s, C] and their positional part S_pos [B, N_s, C]."""

    def __init__(self, dim: int, heads: int, ffn: int, num_tokens: int, layers: int, num_commands: int = 3,
                 faithful_view: bool = False):
        super().__init__()
        self.dim = dim
        self.gate = NavigationGate(dim, num_commands)
        self.token_learner = TokenLearner(2 * dim, num_tokens, faithful_view=faithful_view)
        self.latent = nn.ModuleList(AttentionLayer(dim, heads, ffn) for _ in range(layers))

    def forward(self, bev: torch.Tensor, bev_pos: torch.Tensor, cmd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        tokens = self.token_learner(torch.cat([self.gate(bev, cmd), bev_pos.expand_as(bev)], -1))  # [B, N_s, 2C]
        s, s_pos = tokens[..., : self.dim], tokens[..., self.dim :]
        for layer in self.latent:
            s = layer(s, s_pos)
        return s, s_pos

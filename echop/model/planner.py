"""SSR's planning decoder: N_c x N_t waypoint queries cross-attend to the scene tokens; an MLP
regresses per-step offsets (spec architecture.md sections 5.4-5.5)."""

from __future__ import annotations

import torch
from torch import nn

from .layers import AttentionLayer


class WaypointQueries(nn.Module):
    """A learned table [N_c * N_t, 2C]: the first C channels are positional, the last C content."""

    def __init__(self, dim: int, num_commands: int, steps: int):
        super().__init__()
        self.table = nn.Parameter(torch.randn(num_commands * steps, 2 * dim))
        self.dim = dim

    def forward(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.table[:, self.dim :], self.table[:, : self.dim]  # content, pos


class WaypointDecoder(nn.Module):
    """Queries + scene tokens -> trajectories [B, N_c, N_t, 2] (per-step offsets, lidar frame)."""

    def __init__(self, dim: int, heads: int, ffn: int, num_commands: int, steps: int):
        super().__init__()
        self.cross = AttentionLayer(dim, heads, ffn)
        self.regress = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, 2))
        self.num_commands, self.steps = num_commands, steps

    def forward(self, queries: WaypointQueries, s: torch.Tensor, s_pos: torch.Tensor) -> torch.Tensor:
        content, pos = queries()
        B = s.shape[0]
        x = self.cross(content[None].expand(B, -1, -1), pos[None], memory=s, memory_pos=s_pos)  # [B, N_c*N_t, C]
        return self.regress(x).view(B, self.num_commands, self.steps, 2)


def select_command(trajs: torch.Tensor, cmd: torch.Tensor) -> torch.Tensor:
    """[B, N_c, N_t, 2] -> the commanded mode [B, N_t, 2]."""
    return trajs[torch.arange(trajs.shape[0], device=trajs.device), cmd]


def trajectory_loss(trajs: torch.Tensor, gt: torch.Tensor, cmd: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """SSR's L1: weight one-hot(cmd) x mask, mean over all B * N_c * N_t * 2 elements (spec 5.5)."""
    w = nn.functional.one_hot(cmd, trajs.shape[1]).to(trajs)[:, :, None, None] * mask[:, None, :, None]
    return (w * (trajs - gt[:, None]).abs()).sum() / trajs.numel()

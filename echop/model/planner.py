"""SSR's planning decoder: N_c x N_t waypoint queries cross-attend to the scene tokens; an MLP
regresses per-step offsets (spec architecture.md sections 5.4-5.5)."""

from __future__ import annotations

import numpy as np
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
    """Queries + scene tokens -> trajectories [B, N_c, N_t, 2] (per-step offsets, lidar frame).

    ``normalized``: the MLP regresses offsets standardised by the training set's statistics per command,
    step and axis (buffers ``offset_mean``/``offset_std`` [N_c, N_t, 2], set by :meth:`set_offset_stats`
    and saved with the weights), mapped back to metres here: each mode starts at its command's mean
    trajectory and learns the input-dependent part in units of its spread. SSR regresses metres directly
    (False): all modes then start near 0 m, about 20x below the targets, and Adam, which moves a weight by
    about lr per step, needs thousands of steps before the modes turn apart."""

    def __init__(self, dim: int, heads: int, ffn: int, num_commands: int, steps: int, normalized: bool = False,
                 ego_dim: int = 0):
        """``ego_dim`` > 0: the regression MLP also reads an ego-status vector of that size, concatenated to each
        query's output (VAD's ``ego_lcf_feat`` option; SSR: 0)."""
        super().__init__()
        self.cross = AttentionLayer(dim, heads, ffn)
        self.regress = nn.Sequential(nn.Linear(dim + ego_dim, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, 2))
        self.num_commands, self.steps, self.normalized = num_commands, steps, normalized
        if normalized:
            self.register_buffer("offset_mean", torch.zeros(num_commands, steps, 2))
            self.register_buffer("offset_std", torch.ones(num_commands, steps, 2))

    def set_offset_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Mean and standard deviation [N_c, N_t, 2] (m) of the training set's per-step offsets (``offset_stats``)."""
        if not self.normalized:
            raise ValueError("set_offset_stats needs a decoder built with normalized=True (model.traj_norm)")
        self.offset_mean.copy_(mean), self.offset_std.copy_(std)

    def forward(self, queries: WaypointQueries, s: torch.Tensor, s_pos: torch.Tensor, ego: torch.Tensor | None = None) -> torch.Tensor:
        """s, s_pos [B, N_s, C]; ego [B, ego_dim] or None -> offsets [B, N_c, N_t, 2]."""
        content, pos = queries()
        B = s.shape[0]
        x = self.cross(content[None].expand(B, -1, -1), pos[None], memory=s, memory_pos=s_pos)  # [B, N_c*N_t, C]
        if ego is not None:
            x = torch.cat([x, ego[:, None].expand(-1, x.shape[1], -1).to(x.dtype)], -1)  # [B, N_c*N_t, C + ego_dim]
        out = self.regress(x).view(B, self.num_commands, self.steps, 2)
        return out * self.offset_std + self.offset_mean if self.normalized else out  # metres


MIN_OFFSET_STD = 0.05  # [m] floor of a normalising standard deviation (a command seen once, a step that never moves)


def offset_stats(trajs, masks, cmds, num_commands: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and standard deviation [N_c, N_t, 2] of GT per-step offsets ``trajs`` [N, N_t, 2] per command
    (``cmds`` [N] indices) and step, over the steps where ``masks`` [N, N_t] is 1. A command with fewer
    than two samples at a step takes the statistics of all commands there."""
    t = torch.as_tensor(np.asarray(trajs), dtype=torch.float64)
    m = torch.as_tensor(np.asarray(masks), dtype=torch.float64) > 0
    c = torch.as_tensor(np.asarray(cmds), dtype=torch.long)
    if int(m.sum()) < 2:
        raise ValueError("need at least two valid GT steps to normalise the trajectories (model.traj_norm)")
    mean = torch.zeros(num_commands, t.shape[1], 2, dtype=torch.float64)
    std = torch.ones_like(mean)
    for step in range(t.shape[1]):
        everyone = t[m[:, step], step]
        for k in range(num_commands):
            sel = t[m[:, step] & (c == k), step]
            sel = sel if len(sel) >= 2 else everyone
            mean[k, step] = sel.mean(0)
            std[k, step] = sel.std(0) if len(sel) >= 2 else torch.ones(2)
    return mean.float(), std.clamp(min=MIN_OFFSET_STD).float()


def select_command(trajs: torch.Tensor, cmd: torch.Tensor) -> torch.Tensor:
    """[B, N_c, N_t, 2] -> the commanded mode [B, N_t, 2]."""
    return trajs[torch.arange(trajs.shape[0], device=trajs.device), cmd]


def trajectory_loss(trajs: torch.Tensor, gt: torch.Tensor, cmd: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """SSR's L1: weight one-hot(cmd) x mask, mean over all B * N_c * N_t * 2 elements (spec 5.5)."""
    w = nn.functional.one_hot(cmd, trajs.shape[1]).to(trajs)[:, :, None, None] * mask[:, None, :, None]
    return (w * (trajs - gt[:, None]).abs()).sum() / trajs.numel()

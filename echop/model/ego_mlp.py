"""An ego-status-only planner in the style of AD-MLP: an honest baseline that sees no image at all.

Input (current frame): CAN-bus acceleration, rotation rate and velocity (``can_bus[7:16]``), the last
two ego displacements (``ego_his_trajs``), ``ego_lcf_feat`` and the command one-hot. Output: per-step
offsets for each of the 3 commands, trained with the same L1 as SSR's planner.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .planner import select_command, trajectory_loss


@dataclass(frozen=True)
class EgoMLPConfig:
    hidden: int = 512
    steps: int = 6
    num_commands: int = 3


class EgoStatusMLP(nn.Module):
    IN_DIM = 9 + 4 + 9 + 3

    def __init__(self, cfg: EgoMLPConfig = EgoMLPConfig()):
        super().__init__()
        self.cfg = cfg
        self.mlp = nn.Sequential(nn.Linear(self.IN_DIM, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, cfg.hidden), nn.ReLU(),
                                 nn.Linear(cfg.hidden, cfg.num_commands * cfg.steps * 2))

    @staticmethod
    def inputs(batch: dict) -> torch.Tensor:
        """The ego status and the command of the current frame -> [B, 25]."""
        return torch.cat([batch["can_bus"][:, -1, 7:16], batch["ego_his_trajs"].flatten(1), batch["ego_lcf_feat"],
                          batch["ego_fut_cmd"]], -1)

    def forward(self, batch: dict) -> dict:
        trajs = self.mlp(self.inputs(batch)).view(-1, self.cfg.num_commands, self.cfg.steps, 2)
        cmd = batch["ego_fut_cmd"].argmax(-1)
        out = {"trajs": trajs, "traj": select_command(trajs, cmd)}
        if self.training:
            loss = trajectory_loss(trajs, batch["ego_fut_trajs"], cmd, batch["ego_fut_masks"])
            out["losses"] = {"traj": loss, "total": loss}
        return out

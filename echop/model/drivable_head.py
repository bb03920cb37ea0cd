"""Map supervision of the BEV (training only; a departure from SSR and EchoP, whose BEV is shaped by the planning
and world-model losses alone, in the manner of VAD's and UniAD's map heads).

Each BEV cell predicts, with a linear head, whether its centre lies on the map's drivable area
(``data/drivable.py`` builds the target from the map expansion). A BEV that must say where the road is in the
scene in front of it has to carry the road from the cameras: docs/cameras.md measures whether the planner then
uses it.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


class DrivableHead(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.head = nn.Linear(dim, 1)

    def logits(self, bev: torch.Tensor) -> torch.Tensor:
        """bev [B, HW, C] -> drivable-area logits [B, HW]."""
        return self.head(bev)[..., 0]

    def forward(self, bev: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """bev [B, HW, C], target [B, HW] (1: drivable) -> the binary cross-entropy over all cells."""
        return F.binary_cross_entropy_with_logits(self.logits(bev), target.to(bev.dtype))

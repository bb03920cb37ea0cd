"""Label-free supervision of the BEV by its own cameras (training only; a departure from SSR and EchoP, whose
BEV is shaped by the planning and world-model losses alone).

Each BEV cell predicts, with a linear head, the colour that the cameras see at its centre on the ground plane
(``lidar`` frame, the ground ``lidar_height`` below the sensor): the normalised RGB of the current frame's
images, box-filtered over ``pool`` x ``pool`` pixels, averaged over the cameras whose image holds the point.
A BEV that must reproduce the asphalt, the grass, the markings and whatever stands on the ground (a vehicle
hides the ground behind it, and its colour is the target there) has to carry the scene's layout; the
planning loss alone does not make it (docs/cameras.md). The target needs no label: the same images and
calibration as the input, on nuScenes as on the synthetic world.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


class GroundAppearance(nn.Module):
    def __init__(self, dim: int, pool: int = 4):
        super().__init__()
        self.head = nn.Linear(dim, 3)
        self.pool = pool

    @torch.no_grad()
    def target(self, img: torch.Tensor, lidar2img: torch.Tensor, cells: torch.Tensor, lidar_height: torch.Tensor,
               image_wh: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """img [B, N, 3, H, W] (normalised, zero-padded to H x W), lidar2img [B, N, 4, 4], cells [HW, 2] cell centres
        (lidar frame), lidar_height [B] (m above the ground), image_wh: the image's size before padding ->
        colour [B, HW, 3] and seen [B, HW] bool (some camera holds the cell's ground point)."""
        B, N, _, H, W = img.shape
        HW = cells.shape[0]
        ground = torch.cat([cells[None].expand(B, HW, 2), -lidar_height.to(cells)[:, None, None].expand(B, HW, 1),
                            cells.new_ones(B, HW, 1)], -1)  # [B, HW, 4]
        cam = torch.einsum("bnij,bhj->bnhi", lidar2img.to(cells), ground)  # [B, N, HW, 4]
        depth = cam[..., 2]
        uv = cam[..., :2] / depth.clamp(min=1e-5)[..., None]  # pixels
        inside = (depth > 0.1) & (uv[..., 0] >= 0) & (uv[..., 0] < image_wh[0]) & (uv[..., 1] >= 0) & (uv[..., 1] < image_wh[1])
        blurred = F.avg_pool2d(img.flatten(0, 1), self.pool, stride=1, padding=self.pool // 2, count_include_pad=False)
        grid = (uv / uv.new_tensor([W, H]) * 2 - 1).flatten(0, 1)[:, None]  # [B*N, 1, HW, 2]
        colour = F.grid_sample(blurred[..., :H, :W], grid.to(img.dtype), align_corners=False).view(B, N, 3, HW)
        weight = inside.to(colour.dtype)[:, :, None]  # [B, N, 1, HW]
        seen = inside.any(1)  # [B, HW]
        mean = (colour * weight).sum(1) / weight.sum(1).clamp(min=1)  # [B, 3, HW]
        return mean.transpose(1, 2), seen

    def forward(self, bev: torch.Tensor, img: torch.Tensor, lidar2img: torch.Tensor, cells: torch.Tensor,
                lidar_height: torch.Tensor, image_wh: tuple[int, int]) -> torch.Tensor:
        """bev [B, HW, C] -> the MSE between the predicted and the seen ground colour (0 when no cell is seen)."""
        colour, seen = self.target(img, lidar2img, cells, lidar_height, image_wh)
        if not bool(seen.any()):
            return bev.sum() * 0.0
        return F.mse_loss(self.head(bev)[seen], colour[seen])

"""Multi-scale deformable attention (Deformable DETR / BEVFormer) in pure PyTorch, via ``grid_sample``.

This is the reference formulation that mmcv's CUDA kernel computes: for every query, head, level and
sampling point, bilinearly sample the value map at a normalised location (zero outside the map,
``align_corners=False``), then sum the samples with the softmax-normalised attention weights.
Nothing needs compiling; gradients flow to the values, the locations and the weights.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def ms_deform_attn(value: torch.Tensor, spatial_shapes: list[tuple[int, int]], sampling_locations: torch.Tensor,
                   attention_weights: torch.Tensor) -> torch.Tensor:
    """Deformable attention core.

    :param value: [B, S, M, D] values of all levels, flattened row-major per level (S = sum H_l * W_l),
        M heads of D channels.
    :param spatial_shapes: (H_l, W_l) of each of the L levels.
    :param sampling_locations: [B, Q, M, L, P, 2] (x, y) in [0, 1] of each level's map (outside = zeros).
    :param attention_weights: [B, Q, M, L, P], already normalised over (L, P).
    :return: [B, Q, M * D].
    """
    B, S, M, D = value.shape
    _, Q, _, L, P, _ = sampling_locations.shape
    if sum(h * w for h, w in spatial_shapes) != S:
        raise ValueError(f"spatial_shapes {spatial_shapes} do not add up to the {S} value tokens")
    values = value.split([h * w for h, w in spatial_shapes], dim=1)
    grids = 2 * sampling_locations - 1  # grid_sample wants [-1, 1]
    samples = []
    for lvl, (h, w) in enumerate(spatial_shapes):
        v = values[lvl].permute(0, 2, 3, 1).reshape(B * M, D, h, w)  # [B*M, D, H_l, W_l]
        g = grids[:, :, :, lvl].transpose(1, 2).reshape(B * M, Q, P, 2)  # [B*M, Q, P, 2]
        samples.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False))  # [B*M, D, Q, P]
    sampled = torch.stack(samples, dim=-2).flatten(-2)  # [B*M, D, Q, L*P]
    weights = attention_weights.transpose(1, 2).reshape(B * M, 1, Q, L * P)
    out = (sampled * weights).sum(-1)  # [B*M, D, Q]
    return out.view(B, M * D, Q).transpose(1, 2).contiguous()

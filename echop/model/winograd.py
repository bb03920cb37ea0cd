"""Winograd F(4x4, 3x3) convolution, for the backbone's inference on the CPU.

Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks" (CVPR 2016): a 3x3 convolution computed
on 6x6 input tiles that overlap by 2 gives each 4x4 output tile from 36 elementwise products per (input,
output) channel pair instead of 144 multiplies, so its GEMMs do 2.25 multiply-adds per output pixel and
channel pair where the direct convolution does 9:

    Y = A^T [ (G g G^T) * (B^T d B) ] A        (g: 3x3 filter, d: 6x6 input tile, *: elementwise)

The transforms are Lavin & Gray's for F(4x4, 3x3) (interpolation points 0, +-1, +-2 and infinity); the filter
transform is done once, in float64. oneDNN (PyTorch's CPU convolutions) has Winograd kernels only for
AVX-512 CPUs and PyTorch asks it for direct convolution, so the algorithm is written here in PyTorch ops:
each of the two input transforms is one batched matrix product over tiles read as the rows of a strided
view (no unfold), the 36 products are one ``bmm`` and the output transform two more matrix products.

Measured alone against oneDNN's direct convolution (channels-last, 6 maps, 2 threads; ``python -m
benchmarks.bench_model --presets`` prints it, two runs on 2026-12-18) at the paper preset's ResNet-50
shapes: 128 channels at 48x80 x1.38 / x1.38, 256 at 24x40 x1.81 / x2.02, 512 at 12x20 x2.47 / x2.31, but 64
at 96x160 x0.90 / x0.83 (the transforms' memory traffic outweighs the GEMM work they save at 64 channels),
hence ``MIN_CHANNELS``; the tiny preset's ResNet-18 shapes x1.15 / x1.16 (128 at 8x16), x1.63 / x1.39 (256
at 4x8) and x1.05 / x0.91 (512 at 2x4: one tile, half of it padding). Its float32 error, 2-3e-5 there on
outputs of about 3, is 3-7 times the direct convolution's; ``tests/test_winograd.py`` bounds it against
float64.
"""

from __future__ import annotations

import torch
from torch import nn

TILE_OUT = 4  # m: output tile side
TILE_IN = TILE_OUT + 2  # alpha: input tile side (m + 3 - 1)
MIN_CHANNELS = 128  # narrower convolutions stay direct (slower by Winograd on this CPU, see above)

B_T = torch.tensor([[4, 0, -5, 0, 1, 0],
                    [0, -4, -4, 1, 1, 0],
                    [0, 4, -4, -1, 1, 0],
                    [0, -2, -1, 2, 1, 0],
                    [0, 2, -1, -2, 1, 0],
                    [0, 4, 0, -5, 0, 1]], dtype=torch.float64)  # [alpha, alpha] input transform
G = torch.tensor([[1 / 4, 0, 0],
                  [-1 / 6, -1 / 6, -1 / 6],
                  [-1 / 6, 1 / 6, -1 / 6],
                  [1 / 24, 1 / 12, 1 / 6],
                  [1 / 24, -1 / 12, 1 / 6],
                  [0, 0, 1]], dtype=torch.float64)  # [alpha, 3] filter transform
A_T = torch.tensor([[1, 1, 1, 1, 1, 0],
                    [0, 1, -1, 2, -2, 0],
                    [0, 1, 1, 4, 4, 0],
                    [0, 1, -1, 8, -8, 1]], dtype=torch.float64)  # [m, alpha] output transform


def eligible(conv: nn.Module) -> bool:
    """A 3x3 convolution with stride 1, padding 1 (zeros), no dilation or groups: what F(4x4, 3x3) computes."""
    return (isinstance(conv, nn.Conv2d) and conv.kernel_size == (3, 3) and conv.stride == (1, 1)
            and conv.padding == (1, 1) and conv.dilation == (1, 1) and conv.groups == 1
            and conv.padding_mode == "zeros")


class WinogradConv2d(nn.Module):
    """``conv`` (see ``eligible``), frozen: [N, C, H, W] -> [N, K, H, W], the output channels-last.
    Inference only: its weights are the transformed filters, and it has no backward worth running."""

    def __init__(self, conv: nn.Conv2d):
        super().__init__()
        if not eligible(conv):
            raise ValueError(f"Winograd F(4x4, 3x3) computes 3x3 stride-1 padding-1 convolutions, got {conv}")
        w = conv.weight.detach()  # [K, C, 3, 3]
        u = torch.einsum("ia,kcab,jb->ijck", G, w.double(), G)  # [alpha, alpha, C, K]
        self.register_buffer("u", u.reshape(TILE_IN ** 2, *u.shape[2:]).to(w.dtype).contiguous())  # [36, C, K]
        bias = conv.bias.detach() if conv.bias is not None else w.new_zeros(w.shape[0])
        self.register_buffer("bias", bias.clone())
        self.register_buffer("b_t", B_T.to(w.dtype), persistent=False)
        self.register_buffer("a_t", A_T.to(w.dtype), persistent=False)
        self.in_channels, self.out_channels = conv.in_channels, conv.out_channels

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, F(4x4, 3x3)"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        m, a = TILE_OUT, TILE_IN
        N, C, H, W = x.shape
        T, S = -(-H // m), -(-W // m)  # output tiles down and across
        # Zero-padded NHWC copy. Each image gets (T + 1) * m rows, so that tile t of image n starts at row
        # (n * (T + 1) + t) * m: the tiles of all images are one strided view, with one unused tile per image
        # (t = T); the 2 rows at the end keep the last unused tile in bounds.
        rows, Wp = (T + 1) * m, S * m + 2
        g = N * (T + 1)
        padded = x.new_zeros(N * rows + 2, Wp, C)
        padded[:N * rows].view(N, rows, Wp, C)[:, 1:1 + H, 1:1 + W] = x.permute(0, 2, 3, 1)
        row = Wp * C
        tiles = padded.as_strided((g, a, row), (m * row, row, 1))  # [g, alpha rows, Wp * C]
        v = torch.matmul(self.b_t, tiles)  # B^T d: [g, alpha_i, Wp, C]
        # d B along the width: the width outermost, so that the column tiles are again rows of a strided view.
        v = v.view(g * a, Wp, C).transpose(0, 1).contiguous()  # [Wp, g * alpha_i, C]
        col = g * a * C
        v = torch.matmul(self.b_t, v.as_strided((S, a, col), (m * col, col, 1)))  # [S, alpha_j, N, T+1, alpha_i, C]
        P = N * T * S  # tiles
        v = v.view(S, a, N, T + 1, a, C)[:, :, :, :T].permute(4, 1, 2, 3, 0, 5).reshape(a * a, P, C)
        y = torch.bmm(v, self.u)  # the 36 products, summed over C: [alpha_i * alpha_j, P, K]
        K = y.shape[-1]
        y = torch.matmul(self.a_t, y.view(a, a * P * K)).view(m, a, P * K)  # A^T along the height
        y = torch.matmul(self.a_t, y)  # and along the width: [m_i, m_j, P * K]
        out = x.new_empty(N, T * m, S * m, K)
        torch.add(y.view(m, m, N, T, S, K).permute(2, 3, 0, 4, 1, 5), self.bias, out=out.view(N, T, m, S, m, K))
        return out[:, :H, :W].permute(0, 3, 1, 2)  # [N, K, H, W], channels-last


def use_winograd(module: nn.Module, min_channels: int = MIN_CHANNELS) -> int:
    """Replace, in place, every eligible convolution inside ``module`` with at least ``min_channels`` input
    channels by its ``WinogradConv2d``; returns how many were replaced."""
    swapped = 0
    for parent in list(module.modules()):
        for name, child in parent.named_children():
            if eligible(child) and child.in_channels >= min_channels:
                setattr(parent, name, WinogradConv2d(child))
                swapped += 1
    return swapped

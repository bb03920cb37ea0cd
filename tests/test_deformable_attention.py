"""Deformable attention against a direct loop-based bilinear reference, forward and backward."""

from __future__ import annotations

import math

import torch

from echop.model.deformable_attention import ms_deform_attn


def reference(value, shapes, loc, weights):
    """Loop over every query/head/level/point; bilinear interpolation with zero padding, pixel centres at +0.5."""
    B, S, M, D = value.shape
    _, Q, _, L, P, _ = loc.shape
    starts = [0]
    for h, w in shapes:
        starts.append(starts[-1] + h * w)
    out = value.new_zeros(B, Q, M, D)
    for b in range(B):
        for q in range(Q):
            for m in range(M):
                acc = value.new_zeros(D)
                for lvl, (h, w) in enumerate(shapes):
                    for p in range(P):
                        x = loc[b, q, m, lvl, p, 0] * w - 0.5
                        y = loc[b, q, m, lvl, p, 1] * h - 0.5
                        x0, y0 = math.floor(x.item()), math.floor(y.item())
                        for yy, xx in ((y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1)):
                            if 0 <= yy < h and 0 <= xx < w:
                                wb = (1 - (x - xx).abs()) * (1 - (y - yy).abs())
                                acc = acc + weights[b, q, m, lvl, p] * wb * value[b, starts[lvl] + yy * w + xx, m]
                out[b, q, m] = acc
    return out.reshape(B, Q, M * D)


def test_matches_loop_reference_forward_and_backward():
    g = torch.Generator().manual_seed(0)
    shapes = [(4, 5), (2, 3)]
    B, Q, M, D, P = 2, 3, 2, 4, 3
    S = sum(h * w for h, w in shapes)
    value = torch.randn(B, S, M, D, generator=g, dtype=torch.float64, requires_grad=True)
    # Include locations outside the map (zero padding) and exactly on cell borders.
    loc = (torch.rand(B, Q, M, len(shapes), P, 2, generator=g, dtype=torch.float64) * 1.4 - 0.2)
    loc[0, 0, 0, 0, 0] = torch.tensor([0.2, 0.25], dtype=torch.float64)
    loc.requires_grad_(True)
    weights = torch.softmax(torch.randn(B, Q, M, len(shapes) * P, generator=g, dtype=torch.float64), -1)
    weights = weights.view(B, Q, M, len(shapes), P).detach().requires_grad_(True)
    out = ms_deform_attn(value, shapes, loc, weights)
    ref = reference(value, shapes, loc, weights)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
    grad = torch.randn(out.shape, generator=g, dtype=torch.float64)
    g1 = torch.autograd.grad(out, (value, loc, weights), grad)
    g2 = torch.autograd.grad(ref, (value, loc, weights), grad)
    for a, b in zip(g1, g2):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_point_at_a_pixel_centre_returns_that_value():
    value = torch.arange(12.0).view(1, 12, 1, 1)  # one 3x4 map, 1 head, 1 channel
    loc = torch.tensor([(1 + 0.5) / 4, (2 + 0.5) / 3]).view(1, 1, 1, 1, 1, 2)  # pixel (row 2, col 1)
    out = ms_deform_attn(value, [(3, 4)], loc, torch.ones(1, 1, 1, 1, 1))
    assert out.item() == 9.0

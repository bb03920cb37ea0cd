"""Deformable attention: both formulations against a direct loop-based bilinear reference (float64), the
gather path against the grid_sample reference in float32 at the paper's TSA and SCA structure, forward and
backward, and the choice between them."""

from __future__ import annotations

import math

import pytest
import torch

import echop.model.deformable_attention as da
from echop.model.deformable_attention import ms_deform_attn, ms_deform_attn_gather, ms_deform_attn_reference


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


@pytest.mark.parametrize("impl", ["reference", "gather"])
def test_matches_loop_reference_forward_and_backward(impl):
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
    out = ms_deform_attn(value, shapes, loc, weights, impl)
    ref = reference(value, shapes, loc, weights)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
    grad = torch.randn(out.shape, generator=g, dtype=torch.float64)
    g1 = torch.autograd.grad(out, (value, loc, weights), grad)
    g2 = torch.autograd.grad(ref, (value, loc, weights), grad)
    for a, b in zip(g1, g2):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("impl", ["reference", "gather"])
def test_point_at_a_pixel_centre_returns_that_value(impl):
    value = torch.arange(12.0).view(1, 12, 1, 1)  # one 3x4 map, 1 head, 1 channel
    loc = torch.tensor([(1 + 0.5) / 4, (2 + 0.5) / 3]).view(1, 1, 1, 1, 1, 2)  # pixel (row 2, col 1)
    out = ms_deform_attn(value, [(3, 4)], loc, torch.ones(1, 1, 1, 1, 1), impl)
    assert out.item() == 9.0
    corner = torch.tensor([-0.5 / 4, -0.5 / 3]).view(1, 1, 1, 1, 1, 2)  # one pixel outside: all four taps are zeros
    assert ms_deform_attn(value, [(3, 4)], corner, torch.ones(1, 1, 1, 1, 1), impl).item() == 0.0


@pytest.mark.parametrize("name, shapes, M, P, B, spread", [
    ("TSA: 2 queue frames of a 100x100 BEV as 2 levels", [(100, 100), (100, 100)], 8, 4, 1, 0.1),
    ("SCA: one 12x20 camera map, 8 points", [(12, 20)], 8, 8, 6, 1.0),
])
def test_gather_matches_the_reference_in_float32(name, shapes, M, P, B, spread):
    """Max abs error <= 1e-5 for the outputs and the value gradients. The gradients of the locations (of the
    order of the map size: a location in [0, 1] spans W pixels, up to 10^3 here) and of the weights (sums of
    D-channel dot products, up to 20) are bounded by 1e-5 of their largest entry: in float32 the reference
    itself misses its float64 result by more than that (2.6e-4 and 3.0e-5 at the SCA shapes)."""
    g = torch.Generator().manual_seed(1)
    Q, D, L = 300, 32, len(shapes)
    S = sum(h * w for h, w in shapes)
    value = torch.randn(B, S, M, D, generator=g, requires_grad=True)
    loc = (0.5 + spread * (torch.rand(B, Q, M, L, P, 2, generator=g) - 0.5) * 1.2).requires_grad_(True)  # some outside
    weights = torch.softmax(torch.randn(B, Q, M, L * P, generator=g), -1).view(B, Q, M, L, P).requires_grad_(True)
    grad = torch.randn(B, Q, M * D, generator=g)
    results = {}
    for impl, fn in (("gather", ms_deform_attn_gather), ("reference", ms_deform_attn_reference)):
        out = fn(value, shapes, loc, weights)
        results[impl] = (out, *torch.autograd.grad(out, (value, loc, weights), grad))
    (o1, v1, l1, w1), (o2, v2, l2, w2) = results["gather"], results["reference"]
    for a, b in ((o1, o2), (v1, v2)):
        assert (a - b).abs().max() <= 1e-5, name
    for a, b in ((l1, l2), (w1, w2)):
        assert (a - b).abs().max() <= 1e-5 * b.abs().max(), name
    assert o1.abs().max() > 0.1 and l2.abs().max() > 1.0  # not a vacuous comparison


@pytest.mark.parametrize("name", ["tsa", "sca"])
def test_gather_matches_the_reference_at_the_benchmarks_full_paper_shapes(name):
    """The issue's bound at full size (benchmarks.bench_model's inputs: TSA 10 000 queries on two 100x100 maps,
    SCA 6 x 2 500 queries on 12x20 maps): outputs and value gradients within 1e-5, the location and weight
    gradients within 1e-5 of their largest entry. It holds because the gather path computes each point's
    column as grid_sample does (g W / 2 + (W - 1) / 2, rounded once): rounded otherwise (loc W - 1/2), a
    column near 100 moves by 4e-6 px and TSA's outputs by up to 1.17e-5."""
    from benchmarks.bench_model import KERNEL_SHAPES, kernel_inputs

    value, shapes, loc, weights = kernel_inputs(**KERNEL_SHAPES[name])
    leaves = [t.requires_grad_(True) for t in (value, loc, weights)]
    grad = torch.randn(value.shape[0], loc.shape[1], value.shape[2] * value.shape[3], generator=torch.Generator().manual_seed(1))
    (o1, *g1), (o2, *g2) = [(out, *torch.autograd.grad(out, leaves, grad)) for out in
                            (fn(value, shapes, loc, weights) for fn in (ms_deform_attn_gather, ms_deform_attn_reference))]
    assert (o1 - o2).abs().max() <= 1e-5 and (g1[0] - g2[0]).abs().max() <= 1e-5
    for a, b in zip(g1[1:], g2[1:]):
        assert (a - b).abs().max() <= 1e-5 * b.abs().max()
    assert o2.abs().max() > 1.0 and g2[1].abs().max() > 100.0  # not a vacuous comparison


def test_bf16_locations_read_the_taps_of_their_float32_values():
    """bf16 locations (autocast) still get exact rows: the rows' and weights' arithmetic is float32 at least (in
    bf16 the integers past 256, such as the rows of this 2 760-row table, would round to other rows)."""
    g = torch.Generator().manual_seed(3)
    value = torch.randn(1, 12 * 20, 8, 4, generator=g)
    loc = torch.rand(1, 50, 8, 1, 4, 2, generator=g).to(torch.bfloat16)
    weights = torch.softmax(torch.randn(1, 50, 8, 4, generator=g), -1).view(1, 50, 8, 1, 4)
    out = ms_deform_attn_gather(value, [(12, 20)], loc, weights)
    torch.testing.assert_close(out, ms_deform_attn_gather(value, [(12, 20)], loc.float(), weights), atol=1e-6, rtol=0)


def test_auto_picks_gather_and_the_reference_while_tracing(monkeypatch):
    calls = []
    monkeypatch.setattr(da, "ms_deform_attn_gather", lambda *a: calls.append("gather") or ms_deform_attn_gather(*a))
    monkeypatch.setattr(da, "ms_deform_attn_reference", lambda *a: calls.append("reference") or ms_deform_attn_reference(*a))
    value, loc, w = torch.randn(1, 12, 1, 2), torch.rand(1, 3, 1, 1, 2, 2), torch.full((1, 3, 1, 1, 2), 0.5)
    da.ms_deform_attn(value, [(3, 4)], loc, w)
    torch.jit.trace(lambda v, l, a: da.ms_deform_attn(v, [(3, 4)], l, a), (value, loc, w), check_trace=False)
    assert calls == ["gather", "reference"]
    with pytest.raises(ValueError, match="unknown deformable-attention implementation 'cuda'"):
        da.ms_deform_attn(value, [(3, 4)], loc, w, "cuda")


def test_a_nan_location_gives_nan_where_it_is_read_and_nothing_else():
    """Training stops on a non-finite loss: a NaN location must come out as NaN, not as an index error."""
    value = torch.randn(1, 12, 1, 2)
    loc = torch.rand(1, 2, 1, 1, 2, 2)
    loc[0, 0, 0, 0, 1, 0] = float("nan")
    out = ms_deform_attn_gather(value, [(3, 4)], loc, torch.full((1, 2, 1, 1, 2), 0.5))
    assert out[0, 0].isnan().all() and out[0, 1].isfinite().all()
    torch.testing.assert_close(out[0, 1], ms_deform_attn_reference(value, [(3, 4)], loc, torch.full((1, 2, 1, 1, 2), 0.5))[0, 1])


def test_a_table_past_float32s_exact_integers_takes_int64_rows():
    """2^24 + value rows: the gather path works its rows out in float64 and int64 (in float32 every odd row
    past 2^24 would round to its neighbour); points on the far corner read what the reference reads."""
    h = w = 4097  # (h + 3) * (w + 3) padded rows > 2^24
    value = torch.randn(1, h * w, 1, 1)
    g = torch.Generator().manual_seed(0)
    loc = 1 - torch.rand(1, 64, 1, 1, 1, 2, generator=g) * 2 / w  # within the last two cells
    weights = torch.ones(1, 64, 1, 1, 1)
    out = ms_deform_attn_gather(value, [(h, w)], loc, weights)
    exact = ms_deform_attn_reference(value.double(), [(h, w)], loc.double(), weights.double())  # float32's grid
    torch.testing.assert_close(out.double(), exact, atol=1e-5, rtol=1e-5)  # coordinates are 2e-4 of a cell off here


def test_the_tap_dot_products_agree_across_formulations_and_dtypes():
    """The CPU's sampled matrix product (repeated rows included), embedding_bag's own weight gradient (the path
    off the CPU) and the float32 result of bfloat16 inputs are the same dot products."""
    g = torch.Generator().manual_seed(0)
    table, grad_out = torch.randn(50, 8, generator=g), torch.randn(30, 8, generator=g)
    rows = torch.randint(0, 50, (30, 16), generator=g, dtype=torch.int32)
    rows[:, 1] = rows[:, 0]  # a repeated row in every bag
    dots = da.tap_dots(grad_out, table, rows)
    exact = (grad_out[:, None] * table[rows.long()]).sum(-1)
    torch.testing.assert_close(dots, exact)
    torch.testing.assert_close(da.tap_dots(grad_out, table, rows, sddmm=False), exact)
    half = da.tap_dots(grad_out.bfloat16(), table.bfloat16(), rows)
    torch.testing.assert_close(half, (grad_out.bfloat16().float()[:, None] * table.bfloat16().float()[rows.long()]).sum(-1))

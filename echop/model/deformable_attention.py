"""Multi-scale deformable attention (Deformable DETR / BEVFormer) in pure PyTorch.

For every query, head, level and sampling point, bilinearly sample the value map at a normalised location
(zero outside the map, ``align_corners=False``), then sum the samples with the softmax-normalised attention
weights: what mmcv's CUDA kernel computes. Nothing needs compiling; gradients flow to the values, the
locations and the weights. Two formulations of the same sum:

* ``ms_deform_attn_reference``: ``grid_sample`` per level, then the weighted sum (mmcv's PyTorch fallback,
  ``multi_scale_deformable_attn_pytorch``). It materialises every sample [B*M, D, Q, L*P] before weighting.
* ``ms_deform_attn_gather``: the value maps are padded with zeros, so that the four bilinear taps of every
  point are rows of the value table (read channels-last, rows of D channels) with no bounds to check; their
  bilinear weights are multiplied by the attention weights up front, and one ``embedding_bag`` gathers and
  sums the rows of each (query, head) bag. The samples are never materialised. The backward is written out
  (:class:`TapSum`): a sampled matrix product gives every tap's dot product with grad_out, from which the
  chain rule through the bilinear weights reaches the attention weights and the locations; the value's
  gradient sums grad_out's rows per value row through the points sorted by their top-left tap.

``ms_deform_attn`` picks the gather path, except while exporting or tracing (ONNX has ``GridSample`` but no
weighted ``EmbeddingBag``), where it uses the reference.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import torch
import torch.nn.functional as F

IMPLEMENTATIONS = ("auto", "gather", "reference")


def ms_deform_attn(value: torch.Tensor, spatial_shapes: list[tuple[int, int]], sampling_locations: torch.Tensor,
                   attention_weights: torch.Tensor, impl: str = "auto") -> torch.Tensor:
    """Deformable attention core.

    :param value: [B, S, M, D] values of all levels, flattened row-major per level (S = sum H_l * W_l),
        M heads of D channels.
    :param spatial_shapes: (H_l, W_l) of each of the L levels.
    :param sampling_locations: [B, Q, M, L, P, 2] (x, y) in [0, 1] of each level's map (outside = zeros).
    :param attention_weights: [B, Q, M, L, P], already normalised over (L, P).
    :param impl: "auto" (gather, or the reference while exporting), "gather" or "reference".
    :return: [B, Q, M * D].
    """
    if sum(h * w for h, w in spatial_shapes) != value.shape[1]:
        raise ValueError(f"spatial_shapes {spatial_shapes} do not add up to the {value.shape[1]} value tokens")
    if impl not in IMPLEMENTATIONS:
        raise ValueError(f"unknown deformable-attention implementation {impl!r}; choose from {', '.join(IMPLEMENTATIONS)}")
    if impl == "reference" or (impl == "auto" and exporting()):
        return ms_deform_attn_reference(value, spatial_shapes, sampling_locations, attention_weights)
    return ms_deform_attn_gather(value, spatial_shapes, sampling_locations, attention_weights)


def exporting() -> bool:
    """True while ``torch.onnx`` / ``torch.export`` / the JIT tracer record the graph: the code then takes
    shape-static, export-friendly paths."""
    return torch.onnx.is_in_onnx_export() or torch.jit.is_tracing() or torch.compiler.is_exporting()


def ms_deform_attn_reference(value: torch.Tensor, spatial_shapes: list[tuple[int, int]],
                             sampling_locations: torch.Tensor, attention_weights: torch.Tensor) -> torch.Tensor:
    """The ``grid_sample`` formulation (shapes as :func:`ms_deform_attn`)."""
    B, S, M, D = value.shape
    _, Q, _, L, P, _ = sampling_locations.shape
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


def ms_deform_attn_gather(value: torch.Tensor, spatial_shapes: list[tuple[int, int]],
                          sampling_locations: torch.Tensor, attention_weights: torch.Tensor,
                          value_index: torch.Tensor | None = None) -> torch.Tensor:
    """The gather formulation (shapes as :func:`ms_deform_attn`). The value maps are padded with zeros
    (:func:`padded_table`), so that every point's 4 bilinear taps are rows of the table with no bounds to check
    (:func:`bilinear_taps`), and :class:`TapSum` sums the rows of each (query, head) with their weights.

    ``value_index`` [B, Q] (int64, optional): the value map (an index into value's first dimension) each query
    reads, instead of its own batch entry; spatial cross-attention passes its (query, camera) pairs this way."""
    B, Q = sampling_locations.shape[:2]
    table = padded_table(value, spatial_shapes)  # [maps * M * S_pad, D]
    # rows: int32 (embedding_bag's fast path) while they are exact in float32, where bilinear_taps works them out
    itype = torch.int32 if table.shape[0] < 2**24 else torch.int64
    index = torch.arange(B, device=value.device).view(B, 1) if value_index is None else value_index  # [B, 1 or Q]
    out = TapSum.apply(table, sampling_locations, attention_weights, index.to(itype), spatial_shapes)
    return out.view(B, Q, -1)


def padded_table(value: torch.Tensor, spatial_shapes: list[tuple[int, int]]) -> torch.Tensor:
    """value [maps, S, M, D] -> the value table [maps * M * S_pad, D], head-major (a (query, head)'s taps and the
    backward's sums stay within one head's block): each level's map with one row and column of zeros before it
    and two after ((H + 3) x (W + 3) cells, levels one after the other, S_pad cells in all); row
    (map * M + head) * S_pad + cell."""
    B, S, M, D = value.shape
    if len(set(spatial_shapes)) == 1:  # all levels alike: padded at once
        (h, w), L = spatial_shapes[0], len(spatial_shapes)
        levels = [value.view(B, L, h, w, M, D)]
    else:
        split = value.split([h * w for h, w in spatial_shapes], 1)
        levels = [v.view(B, 1, h, w, M, D) for v, (h, w) in zip(split, spatial_shapes)]
    # [B, M, L_i, H+3, W+3, D] -> [B, M, L_i * (H+3) * (W+3), D]
    padded = [F.pad(v.permute(0, 4, 1, 2, 3, 5), (0, 0, 1, 2, 1, 2)).reshape(B, M, -1, D) for v in levels]
    return (padded[0] if len(padded) == 1 else torch.cat(padded, 2)).view(-1, D)


class TapSum(torch.autograd.Function):
    """The deformable-attention sum on the padded table: the taps of every point (:func:`bilinear_taps`), then
    out[(query, head)] = sum over its taps of weight x table[row], one weighted ``embedding_bag``. Its backward
    is written out (``embedding_bag``'s own scatters one row per tap, serially, for the table, slower than
    ``grid_sample``'s, and calls a BLAS dot product per tap for the weights, 46 of the 117 ms the SCA forward
    and backward took with it):

    * the table's gradient is the same kind of sum read the other way, grad_table[r] = sum over the taps that
      read row r of weight x grad_out (:func:`table_gradient`);
    * each tap's weight gets grad_out . table[row] (:func:`tap_dots`), and the chain rule through the bilinear
      weights takes that to the attention weights and the locations (:func:`taps_backward`)."""

    @staticmethod
    def forward(ctx, table: torch.Tensor, sampling_locations: torch.Tensor, attention_weights: torch.Tensor,
                maps: torch.Tensor, spatial_shapes: list[tuple[int, int]]) -> torch.Tensor:
        """table [R, D] (:func:`padded_table`); locations and weights as :func:`ms_deform_attn`'s; maps [B, 1 or
        Q] the map each query reads. Returns [B * Q * M, D]."""
        grads = ctx.needs_input_grad[1] or ctx.needs_input_grad[2]
        taps = bilinear_taps(spatial_shapes, sampling_locations, attention_weights, maps, grads)
        rows, weights = taps.rows.flatten(0, 2), taps.weights.flatten(0, 2).to(table.dtype)  # [B * Q * M, T]
        ctx.save_for_backward(table, rows, weights, attention_weights, *taps[2:])
        ctx.spatial_shapes, ctx.loc_dtype = spatial_shapes, sampling_locations.dtype
        return F.embedding_bag(rows, table, per_sample_weights=weights, mode="sum")

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        table, rows, weights, attention_weights, *fractions = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        grad_table = grad_loc = grad_attention = None
        if ctx.needs_input_grad[0]:
            grad_table = table_gradient(grad_out, rows, weights, ctx.spatial_shapes, table.shape[0])
        if ctx.needs_input_grad[1] or ctx.needs_input_grad[2]:
            dots = tap_dots(grad_out, table, rows).view(*attention_weights.shape, 4)
            grad_loc, grad_attention = taps_backward(dots, attention_weights, *fractions)
            grad_loc, grad_attention = grad_loc.to(ctx.loc_dtype), grad_attention.to(attention_weights.dtype)
        return grad_table, grad_loc, grad_attention, None, None


def table_gradient(grad_out: torch.Tensor, rows: torch.Tensor, weights: torch.Tensor,
                   spatial_shapes: list[tuple[int, int]], R: int) -> torch.Tensor:
    """grad_table [R, D] of :class:`TapSum` (R = maps * M * S_pad rows) from grad_out [N, D]. A point's four
    taps are its top-left row and three fixed neighbours in its padded map, so the points are sorted once by
    top-left row (a CSR layout, a quarter of the taps), one ``embedding_bag`` per tap position sums grad_out's
    rows per top-left row, and each sum lands on the map shifted by its tap's offset."""
    D = grad_out.shape[1]
    pads = [(h + 3, w + 3) for h, w in spatial_shapes]
    blocks = R // sum(h * w for h, w in pads)  # maps x heads
    corners = rows.view(-1, 4)[:, 0]  # [N * T / 4] each point's top-left row
    keys = corners.to(torch.int16) if R <= 2**15 else corners  # (radix sort: int16 keys take half the passes)
    order = torch.sort(keys).indices  # the points by top-left row
    offsets = torch.zeros(R + 1, dtype=rows.dtype, device=rows.device)
    torch.cumsum(torch.bincount(corners, minlength=R), 0, dtype=rows.dtype, out=offsets[1:])
    bags = torch.div(order, rows.shape[1] // 4, rounding_mode="trunc").to(rows.dtype)  # each sorted point's (query, head)
    tap_weights = weights.view(-1, 4).index_select(0, order)  # [N * T / 4, 4] (y0x0, y0x1, y1x0, y1x1)
    sums = [F.embedding_bag(bags, grad_out, offsets, per_sample_weights=tap_weights[:, k].contiguous(), mode="sum",
                            include_last_offset=True).view(blocks, -1, D) for k in range(4)]  # [maps * M, S_pad, D]
    grad, start = sums[0], 0
    for h, w in pads:  # cell (y, x) is tap (dy, dx) of the top-left cell (y - dy, x - dx); taps never leave the map
        g, s01, s10, s11 = (s[:, start:start + h * w].view(blocks, h, w, D) for s in (grad, *sums[1:]))
        g[:, :, 1:].add_(s01[:, :, :-1])
        g[:, 1:].add_(s10[:, :-1])
        g[:, 1:, 1:].add_(s11[:, :-1, :-1])
        start += h * w
    return grad.view(-1, D)


def tap_dots(grad_out: torch.Tensor, table: torch.Tensor, rows: torch.Tensor, sddmm: bool | None = None) -> torch.Tensor:
    """[N, T] grad_out[n] . table[rows[n, t]] for every tap. With ``sddmm`` (the default on the CPU) a sampled
    matrix product on the taps' pattern (``torch.sparse.sampled_addmm``: a vectorised dot product per tap, in any
    order, repeats allowed; float32 or float64), written into a zeroed buffer (given a fresh output it copies the
    pattern twice); else ``embedding_bag``'s own weight gradient (cuSPARSE's SDDMM wants sorted, unique columns)."""
    N, T = rows.shape
    sddmm = grad_out.device.type == "cpu" if sddmm is None else sddmm
    if sddmm and table.dtype not in (torch.float32, torch.float64):
        table, grad_out = table.float(), grad_out.float()
    dots = table.new_zeros(N * T)
    if not sddmm:
        with torch.enable_grad():
            dots.requires_grad_(True)
            out = F.embedding_bag(rows, table, per_sample_weights=dots.view(N, T), mode="sum")
            return torch.autograd.grad(out, dots, grad_out)[0].view(N, T)
    crow = torch.arange(0, N * T + 1, T, dtype=rows.dtype, device=rows.device)
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore", UserWarning)
        pattern = torch.sparse_csr_tensor(crow, rows.view(-1), dots, (N, table.shape[0]), check_invariants=False)
        torch.sparse.sampled_addmm(pattern, grad_out, table.t(), beta=0.0, out=pattern)
    return pattern.values().view(N, T)


class Taps(NamedTuple):
    """The bilinear taps of every point; the last four only where gradients are wanted (else None)."""
    rows: torch.Tensor  # [B, Q, M, L * P * 4] rows of the padded table (top-left, top-right, bottom-left, bottom-right)
    weights: torch.Tensor  # [B, Q, M, L * P * 4] attention x bilinear weight
    fx: torch.Tensor | None  # [B, Q, M, L, P] fraction of the column
    fy: torch.Tensor | None  # [B, Q, M, L, P] fraction of the row
    dx: torch.Tensor | None  # [B, Q, M, L, P] d column / d location x: W, or 0 where clamped
    dy: torch.Tensor | None  # [B, Q, M, L, P] d row / d location y: H, or 0 where clamped


def bilinear_taps(spatial_shapes: list[tuple[int, int]], sampling_locations: torch.Tensor,
                  attention_weights: torch.Tensor, maps: torch.Tensor, grads: bool = False) -> Taps:
    """The 4 bilinear taps of every point in :func:`padded_table`'s table, ``maps`` [B, 1 or Q] the map each
    query reads (its dtype, int32 or int64, is the rows'); weight = attention x bilinear (``align_corners=False``).
    In the padded map (coordinates + 1) a point clamped to [0, W + 1] x [0, H + 1] has its four taps on the map,
    and a point outside the value map reads only zeros (clamping one that far out changes neither its sum nor its
    zero gradient), so no tap needs a bounds check. With ``grads``, also what :func:`taps_backward` needs."""
    B, Q, M, L, P, _ = sampling_locations.shape
    dev, itype = sampling_locations.device, maps.dtype
    wtype = torch.promote_types(sampling_locations.dtype, torch.float32)  # the weights': float32 at least
    ftype = torch.float64 if itype == torch.int64 else wtype  # the rows' arithmetic, exact (bf16 is exact to 256)
    S_pad = sum((h + 3) * (w + 3) for h, w in spatial_shapes)
    if len(set(spatial_shapes)) == 1:  # one map size (TSA's queue, SCA's cameras): Python scalars, cheaper ops
        (H, W), Wp = spatial_shapes[0], spatial_shapes[0][1] + 3
        starts = torch.arange(L, device=dev, dtype=ftype).view(L, 1) * ((H + 3) * Wp) if L > 1 else 0
        low = -1  # the clamp's lower bound: column (row) -1, the padded map's 0
    else:  # per level, broadcast over [..., L, P]
        hw = torch.tensor(spatial_shapes, device=dev, dtype=ftype)  # [L, 2] (H, W)
        H, W, Wp = hw[:, :1], hw[:, 1:], hw[:, 1:] + 3  # [L, 1]
        starts = torch.cat([hw.new_zeros(1), ((hw[:, 0] + 3) * (hw[:, 1] + 3)).cumsum(0)[:-1]]).view(L, 1)
        low = -hw.new_ones(())  # (a tensor, as the per-level upper bound is)
    fractions, one = [], torch.ones((), device=dev, dtype=ftype)
    for coord, size in ((sampling_locations[..., 0], W), (sampling_locations[..., 1], H)):
        # [B, Q, M, L, P] column (row) in the value map, computed as the reference's grid_sample computes it:
        # g = 2 loc - 1, then g size / 2 + (size - 1) / 2 as one multiply-add (the compiler fuses grid_sample's,
        # and addcmul's, on the CPU), so that the fractions, hence the samples, are the reference's (a rounding
        # more or less moves a column near 100 by 4e-6 px, and a sample by up to 1.4e-5)
        half = one * size / 2  # [] or [L, 1]
        raw = torch.addcmul(half - 0.5, torch.addcmul(-one, coord.to(ftype), 2 * one), half)
        c = raw.clamp(low, size)  # the padded map's [0, W + 1] (its columns are these + 1)
        derivative = torch.where(c == raw, size, 0.0) if grads else None  # clamp's gradient: inclusive bounds
        c0 = c.floor()
        fraction = c.sub_(c0)
        fractions.append((c0.nan_to_num_(-1.0), fraction, derivative))  # a NaN location: the padded map's row 0
    (x0, fx, dx), (y0, fy, dy) = fractions
    if ftype != wtype:
        fx, fy, dx, dy = (t if t is None else t.to(wtype) for t in (fx, fy, dx, dy))
    a1 = fy * attention_weights  # attention x the bilinear weight of the lower row
    a0 = attention_weights - a1
    w01, w11 = a0 * fx, a1 * fx
    weights = torch.stack([a0 - w01, w01, a1 - w11, w11], -1)  # [B, Q, M, L, P, 4]
    heads = torch.arange(M, device=dev, dtype=ftype).view(1, 1, M, 1, 1)
    # [B, 1 or Q, M, L, 1]: the row of each level's cell (0, 0), the padded map's (1, 1)
    first = (maps.view(B, -1, 1, 1, 1).to(ftype) * M + heads) * S_pad + (starts + Wp + 1)
    top_left = x0.add_(y0.mul_(Wp)).add_(first).to(itype)
    steps = torch.tensor([0, 1, 0, 1], device=dev, dtype=itype) + torch.tensor([0, 0, 1, 1], device=dev, dtype=itype) * (
        Wp if isinstance(Wp, int) else Wp.to(itype).view(L, 1, 1))  # [4] or [L, 1, 4]: the taps' offsets
    rows = (top_left[..., None] + steps).view(B, Q, M, L * P * 4)
    return Taps(rows, weights.view(B, Q, M, L * P * 4), *((fx, fy, dx, dy) if grads else (None,) * 4))


def taps_backward(dots: torch.Tensor, attention_weights: torch.Tensor, fx: torch.Tensor, fy: torch.Tensor,
                  dx: torch.Tensor, dy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The gradients of the locations [B, Q, M, L, P, 2] and of the attention weights [B, Q, M, L, P] from each
    tap's grad_out . value, dots [B, Q, M, L, P, 4]: with u0 (u1) the upper (lower) row's dots interpolated along
    x, a point's sample gives d/d attention = u0 + fy (u1 - u0), d/d fy = attention (u1 - u0) and
    d/d fx = attention ((g01 - g00) + fy ((g11 - g10) - (g01 - g00)))."""
    g00, g01, g10, g11 = dots.unbind(-1)
    e0, e1 = g01 - g00, g11 - g10
    u0 = torch.addcmul(g00, fx, e0)
    d = torch.addcmul(g10, fx, e1).sub_(u0)
    grad_attention = torch.addcmul(u0, fy, d)
    grad_x = torch.addcmul(e0, fy, e1.sub_(e0)).mul_(attention_weights).mul_(dx)
    grad_y = d.mul_(attention_weights).mul_(dy)
    return torch.stack([grad_x, grad_y], -1), grad_attention

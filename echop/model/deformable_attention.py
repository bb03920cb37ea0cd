"""Multi-scale deformable attention (Deformable DETR / BEVFormer) in pure PyTorch.

For every query, head, level and sampling point, bilinearly sample the value map at a normalised location
(zero outside the map, ``align_corners=False``), then sum the samples with the softmax-normalised attention
weights: what mmcv's CUDA kernel computes. Nothing needs compiling; gradients flow to the values, the
locations and the weights. Two formulations of the same sum:

* ``ms_deform_attn_reference``: ``grid_sample`` per level, then the weighted sum (mmcv's PyTorch fallback,
  ``multi_scale_deformable_attn_pytorch``). It materialises every sample [B*M, D, Q, L*P] before weighting.
* ``ms_deform_attn_gather``: the four bilinear taps of every point become rows of the value table, which is
  read channels-last ([B, S, M, D] viewed as rows of D channels, no copy), and their bilinear weights are
  multiplied by the attention weights up front; one ``embedding_bag`` then gathers and sums the rows of
  each (query, head) bag. The samples are never materialised; the backward takes one dot product per tap
  for the weights, and sums grad_out's rows per value row through the points sorted by their top-left tap
  (:class:`ValueGradient`).

``ms_deform_attn`` picks the gather path, except while exporting or tracing (ONNX has ``GridSample`` but no
weighted ``EmbeddingBag``), where it uses the reference.
"""

from __future__ import annotations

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
    """The gather formulation (shapes as :func:`ms_deform_attn`). Every point's 4 bilinear taps become (value
    row, weight) pairs (:func:`bilinear_taps`), and one weighted ``embedding_bag`` sums the rows of each
    (query, head). The gradient of the weights (one dot product per tap) is ``embedding_bag``'s own; the
    value's is :class:`ValueGradient`'s (``embedding_bag``'s sorts and scatters one row per tap, serially, and
    is slower than ``grid_sample``'s).

    ``value_index`` [B, Q] (int64, optional): the value map (an index into value's first dimension) each query
    reads, instead of its own batch entry; spatial cross-attention passes its (query, camera) pairs this way."""
    M, D = value.shape[2:]
    B, Q = sampling_locations.shape[:2]
    value_grad = torch.is_grad_enabled() and value.requires_grad
    itype = torch.int32 if value.numel() // D < 2**31 else torch.int64  # embedding_bag's fast path takes int32
    maps = torch.arange(B, device=value.device).view(B, 1) if value_index is None else value_index  # [B, 1 or Q]
    rows, weights, corner_rows = bilinear_taps(spatial_shapes, sampling_locations, attention_weights, maps.to(itype),
                                               value_grad)
    weights = weights.to(value.dtype).flatten(0, 2)  # [B*Q*M, T]
    out = F.embedding_bag(rows.flatten(0, 2), value.detach().reshape(-1, D), per_sample_weights=weights, mode="sum")
    if value_grad:
        out = ValueGradient.apply(out, value, corner_rows.flatten(0, 2), weights.detach(), spatial_shapes)
    return out.view(B, Q, M * D)


class ValueGradient(torch.autograd.Function):
    """Passes the attention's output through and gives the value its gradient: the same kind of sum as the
    forward pass read the other way, grad_value[r] = sum over the taps that read row r of tap weight x
    grad_out[(query, head)].

    It is worked out on the value map padded by one cell on each side, where a point's four taps are its
    top-left corner and three fixed neighbours: the points are sorted once by corner row (a CSR layout, a
    quarter of the taps), one ``embedding_bag`` per tap position sums grad_out's rows per corner, and each
    sum lands on the map shifted by its tap's offset. Taps outside the map carry zero weight and fall into the
    padding, which is cut off."""

    @staticmethod
    def forward(ctx, out: torch.Tensor, value: torch.Tensor, corner_rows: torch.Tensor, weights: torch.Tensor,
                spatial_shapes: list[tuple[int, int]]) -> torch.Tensor:
        """out [N, D]; value [B, S, M, D]; corner_rows [N, L*P]: each point's top-left tap as a row of the padded
        table [B, S_pad, M]; weights [N, L*P*4] (taps in the order of :func:`bilinear_taps`)."""
        ctx.save_for_backward(corner_rows, weights)
        ctx.value_shape, ctx.spatial_shapes = value.shape, spatial_shapes
        return out.view_as(out)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        corner_rows, weights = ctx.saved_tensors
        B, S, M, D = ctx.value_shape
        pads = [(h + 2, w + 2) for h, w in ctx.spatial_shapes]
        R = B * sum(h * w for h, w in pads) * M
        points, flat = corner_rows.shape[1], corner_rows.reshape(-1)
        itype = torch.int32 if flat.numel() < 2**31 else torch.int64  # embedding_bag's fast path takes int32
        order = torch.sort(flat).indices  # points by corner row
        offsets = torch.zeros(R + 1, dtype=itype, device=flat.device)
        torch.cumsum(torch.bincount(flat, minlength=R), 0, dtype=itype, out=offsets[1:])
        bags = torch.div(order, points, rounding_mode="trunc").to(itype)  # the (query, head) of each sorted point
        tap_weights = weights.view(-1, 4).index_select(0, order)  # [N*L*P, 4] (y0x0, y0x1, y1x0, y1x1)
        grad_out = grad_out.contiguous()
        sums = [F.embedding_bag(bags, grad_out, offsets, per_sample_weights=tap_weights[:, k].contiguous(), mode="sum",
                                include_last_offset=True).view(B, -1, M, D) for k in range(4)]  # per corner [B, S_pad, M, D]
        per_level = [t.split([a * b for a, b in pads], 1) for t in sums]  # [tap][level] [B, (H+2)(W+2), M, D]
        grad_value = grad_out.new_empty(B, S, M, D)
        start = 0
        for lvl, (h, w) in enumerate(ctx.spatial_shapes):  # pixel (y, x) is tap (dy, dx) of the corner (y-dy, x-dx)
            y00, y01, y10, y11 = (t[lvl].view(B, h + 2, w + 2, M, D) for t in per_level)
            level = grad_value[:, start:start + h * w].view(B, h, w, M, D)
            level.copy_(y00[:, 1:h + 1, 1:w + 1]).add_(y01[:, 1:h + 1, :w]).add_(y10[:, :h, 1:w + 1]).add_(y11[:, :h, :w])
            start += h * w
        return grad_out, grad_value, None, None, None


def bilinear_taps(spatial_shapes: list[tuple[int, int]], sampling_locations: torch.Tensor,
                  attention_weights: torch.Tensor, maps: torch.Tensor, corners: bool = False
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The value rows [B, Q, M, T] and weights [B, Q, M, T] of the T = L * P * 4 bilinear taps of every point:
    weight = attention x bilinear x inside-the-map (zero padding, ``align_corners=False``); row = the tap's
    (map, token, head) in the value table [maps * S * M, D] (the value [maps, S, M, D] viewed so), with
    ``maps`` [B, 1 or Q] the map each query reads (its dtype, int32 or int64, is the rows'). Clamping, padding
    and the rows' strides are worked out per axis on [B, Q, M, L, P] tensors; only the taps are 4x that size.
    The weights carry the gradient to the locations (through the fractions) and to the attention weights.

    With ``corners``, also each point's top-left tap [B, Q, M, L * P] (int64) as a row of the maps padded by
    one cell on each side ((H + 2) x (W + 2) per level, levels one after the other), where its other taps are
    the next column and row; else None."""
    B, Q, M, L, P, _ = sampling_locations.shape
    dev, i32 = sampling_locations.device, torch.int32
    S = sum(h * w for h, w in spatial_shapes)
    if len(set(spatial_shapes)) == 1:  # one map size (TSA's queue, SCA's cameras): Python scalars, cheaper ops
        (H, W), Hmax, Wmax = spatial_shapes[0], spatial_shapes[0][0] - 1, spatial_shapes[0][1] - 1
        starts = torch.arange(L, device=dev, dtype=i32).view(L, 1) * (H * W) if L > 1 else 0
        pad_starts = torch.arange(L, device=dev).view(L, 1) * ((H + 2) * (W + 2)) if L > 1 else 0
        Hf = Wf = None
    else:  # per level, broadcast over [..., L, P]
        hw = torch.tensor(spatial_shapes, device=dev, dtype=i32)  # [L, 2] (H, W)
        H, W = hw[:, 0].view(L, 1), hw[:, 1].view(L, 1)
        Hmax, Wmax = H - 1, W - 1
        starts = torch.cat([hw.new_zeros(1), (hw[:, 0] * hw[:, 1]).cumsum(0, dtype=i32)[:-1]]).view(L, 1)
        pads = (hw[:, 0] + 2).long() * (hw[:, 1] + 2)
        pad_starts = torch.cat([pads.new_zeros(1), pads.cumsum(0)[:-1]]).view(L, 1)
        Hf, Wf = H.to(sampling_locations.dtype), W.to(sampling_locations.dtype)
    heads = torch.arange(M, device=dev).view(1, 1, M, 1, 1)
    maps = maps.view(B, -1, 1, 1, 1)  # [B, 1 or Q, 1, 1, 1]
    x = sampling_locations[..., 0] * (W if Wf is None else Wf) - 0.5  # [B, Q, M, L, P] pixel coordinates
    y = sampling_locations[..., 1] * (H if Hf is None else Hf) - 0.5
    x0f, y0f = x.detach().floor(), y.detach().floor()
    fx, fy = x - x0f, y - y0f
    x0, y0 = x0f.to(i32), y0f.to(i32)
    x1, y1 = x0 + 1, y0 + 1
    wx0 = torch.where((x0 >= 0) & (x0 < W), 1 - fx, 0.0)
    wx1 = torch.where((x1 >= 0) & (x1 < W), fx, 0.0)
    ay0 = torch.where((y0 >= 0) & (y0 < H), (1 - fy) * attention_weights, 0.0)
    ay1 = torch.where((y1 >= 0) & (y1 < H), fy * attention_weights, 0.0)
    weights = torch.stack([ay0 * wx0, ay0 * wx1, ay1 * wx0, ay1 * wx1], -1)  # [B, Q, M, L, P, 4]
    zero = 0 if Hf is None else torch.zeros((), device=dev, dtype=i32)
    first = (maps * S + starts) * M + heads.to(maps.dtype)  # [B, 1 or Q, M, L, 1]: row of each level's token 0
    cx0, cx1 = x0.clamp(zero, Wmax) * M, x1.clamp(zero, Wmax) * M  # a column is M rows on
    ry0, ry1 = first + y0.clamp(zero, Hmax) * (W * M), first + y1.clamp(zero, Hmax) * (W * M)
    rows = torch.stack([ry0 + cx0, ry0 + cx1, ry1 + cx0, ry1 + cx1], -1)
    corner = None
    if corners:  # a corner outside [-1, H-1] x [-1, W-1] has four zero-weight taps: clamping it changes no sum
        one = -1 if Hf is None else torch.full((), -1, device=dev, dtype=i32)
        S_pad = sum((h + 2) * (w + 2) for h, w in spatial_shapes)
        pad_first = (maps.long() * S_pad + pad_starts) * M + heads  # [B, 1 or Q, M, L, 1] in the padded maps
        corner = (pad_first + (y0.clamp(one, Hmax) + 1).long() * ((W + 2) * M) + (x0.clamp(one, Wmax) + 1) * M
                  ).view(B, Q, M, L * P)
    return rows.view(B, Q, M, L * P * 4), weights.view(B, Q, M, L * P * 4), corner

"""BEVFormer encoder as SSR configures it (spec architecture.md section 4), ``lidar`` frame.

BEV grid: ``bev_h`` rows along y (forward, from y_min up), ``bev_w`` columns along x (right); token
index = i * bev_w + j. Each layer (post-norm): temporal self-attention (TSA) over [prev BEV, current
queries] -> LN -> spatial cross-attention (SCA) into the six camera feature maps -> LN -> FFN -> LN.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .deformable_attention import IMPLEMENTATIONS, exporting, ms_deform_attn, ms_deform_attn_gather


# can_bus entries that carry the ego's motion (spec 4.1): translation since the previous frame [0:3],
# acceleration [7:10], rotation rate [10:13], velocity [13:16] and the yaw change [17]; the pose [3:7] and the
# heading [16] are absolute.
EGO_MOTION = (0, 1, 2, 7, 8, 9, 10, 11, 12, 13, 14, 15, 17)


def softmax_over_points(logits: torch.Tensor) -> torch.Tensor:
    """logits [B, Q, *groups, P] -> ``logits.softmax(-1)``, the weights of each group's points, computed over the
    transposed view [B, Q, P, groups]: PyTorch's softmax over the last dimension is slow for a few (4 or 8)
    entries, over an outer one it vectorises across the groups (at TSA's shape, 10 k queries x 16 groups x 4
    points: 8 ms against 1 ms). The result is a view of that (not contiguous)."""
    shape = logits.shape
    grouped = logits.reshape(shape[0], shape[1], -1, shape[-1]).transpose(-1, -2)  # [B, Q, P, groups]
    return grouped.softmax(-2).transpose(-1, -2).view(shape)


def _init_offsets(linear: nn.Linear, heads: int, groups: int, points: int) -> None:
    """Deformable-DETR init: each head samples along its own direction, farther for later points."""
    nn.init.zeros_(linear.weight)
    theta = torch.arange(heads, dtype=torch.float32) * (2 * math.pi / heads)
    grid = torch.stack([theta.cos(), theta.sin()], -1)
    grid = grid / grid.abs().max(-1, keepdim=True)[0]  # [heads, 2]
    grid = grid.view(heads, 1, 1, 2).repeat(1, groups, points, 1)
    grid = grid * torch.arange(1, points + 1, dtype=torch.float32).view(1, 1, points, 1)
    with torch.no_grad():
        linear.bias.copy_(grid.flatten())


class DeformableProjections(nn.Module):
    """The learned parts of a deformable attention: sampling offsets and weights for ``groups`` x heads x
    points (predicted from a ``query_dim`` query), value and output projections; mmcv's initialisation."""

    def __init__(self, query_dim: int, dim: int, heads: int, groups: int, points: int, dropout: float):
        super().__init__()
        self.heads, self.points = heads, points
        self.offsets = nn.Linear(query_dim, groups * heads * points * 2)
        self.weights = nn.Linear(query_dim, groups * heads * points)
        self.value_proj = nn.Linear(dim, dim)
        self.output_proj = nn.Linear(dim, dim)
        self.dropout = nn.Dropout(dropout)
        self.attn_impl = "auto"  # deformable_attention.IMPLEMENTATIONS; a runtime choice, not a weight
        _init_offsets(self.offsets, heads, groups, points)
        nn.init.zeros_(self.weights.weight), nn.init.zeros_(self.weights.bias)
        for lin in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(lin.weight), nn.init.zeros_(lin.bias)


class TemporalSelfAttention(DeformableProjections):
    """Deformable self-attention over a 2-frame queue [prev BEV, current queries], averaged over the queue."""

    def __init__(self, dim: int, heads: int, points: int, dropout: float, shift_both: bool = True):
        super().__init__(2 * dim, dim, heads, 2, points, dropout)  # offsets per queue frame(2) x heads x points
        self.shift_both = shift_both
        for name in ("w_prev_t", "w_query_t", "w_sum_t", "pos_term"):  # set by fold_positional, for inference
            self.register_buffer(name, None, persistent=False)

    @property
    def folded(self) -> bool:
        return self.pos_term is not None

    def fold_positional(self, pos: torch.Tensor) -> None:
        """Inference, in place (weights frozen from here on, as BatchNorm folding freezes the backbone's):
        offsets and weights, both linear in q = [prev, query + pos], become
        prev W_prev^T + query W_query^T + (pos W_query^T + bias), with the bracket computed once for the
        fixed positional embedding ``pos`` [HW, C], and without a previous BEV (prev = query)
        query (W_prev + W_query)^T + the bracket: a matmul over C inputs instead of 2C, no concatenation."""
        C = pos.shape[1]
        weight = torch.cat([self.offsets.weight, self.weights.weight]).detach()  # [M*2*P*3, 2C]
        bias = torch.cat([self.offsets.bias, self.weights.bias]).detach()
        w_prev, w_query = weight[:, :C], weight[:, C:]
        self.w_prev_t, self.w_query_t = w_prev.t().contiguous(), w_query.t().contiguous()  # [C, M*2*P*3]
        self.w_sum_t = (w_prev + w_query).t().contiguous()
        self.pos_term = torch.addmm(bias, pos.detach(), w_query.t())  # [HW, M*2*P*3]

    def sampling(self, prev: torch.Tensor | None, query: torch.Tensor, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The linear layers on q = [prev, query + pos] [B, HW, 2C] (prev None: the query stands in) ->
        offsets [B, HW, 2, M, 1, P, 2] (in cells) and weights [B, HW, 2, M, 1, P], queue frame first. The
        linear layers hold BEVFormer's layout [heads, queue, points], the one _init_offsets writes, so that at
        initialisation every head looks its own way in both frames."""
        B, HW, C = query.shape
        M, P = self.heads, self.points
        if not self.folded:
            q = torch.cat([query if prev is None else prev, query + pos], -1)  # [B, HW, 2C]
            off, logits = self.offsets(q), self.weights(q)
        else:
            if prev is None:
                y = torch.matmul(query, self.w_sum_t)
            else:  # (out of place: autocast casts addmm's operands, not an in-place addmm_'s)
                y = torch.addmm(torch.matmul(prev, self.w_prev_t).view(B * HW, -1), query.reshape(B * HW, C),
                                self.w_query_t).view(B, HW, -1)
            y += self.pos_term  # [B, HW, M*2*P*3]
            off, logits = y[..., :M * 2 * P * 2], y[..., M * 2 * P * 2:]
        off = off.view(B, HW, M, 2, 1, P, 2).transpose(2, 3)
        w = softmax_over_points(logits.view(B, HW, M, 2, 1, P)).transpose(2, 3)
        return off, w

    def forward(self, query: torch.Tensor, pos: torch.Tensor, prev_bev: torch.Tensor | None, ref: torch.Tensor,
                shift: torch.Tensor, shape: tuple[int, int], first_query: torch.Tensor,
                prev_valid: torch.Tensor | None = None) -> torch.Tensor:
        """query, pos, prev_bev: [B, HW, C]; ref: [HW, 2] cell centres in [0, 1]; shift: [B, 2] (x, y) of
        the previous BEV's reference points due to ego motion; first_query [B, HW, C]: the encoder's layer-0
        query; prev_valid [B] bool or None (all valid): a sample whose entry is False runs as if it had no
        previous BEV. Returns [B, HW, C].

        Value (BEVFormer as released, spec 4.2): [prev BEV, layer-0 query] when a previous BEV exists (the
        encoder stacks them once for all layers), else [query, query] of the current layer."""
        B, HW, C = query.shape
        if prev_bev is None:
            prev, current, has_prev = query, query, query.new_zeros(B, 1)
        else:
            has_prev = query.new_ones(B, 1) if prev_valid is None else prev_valid[:, None].to(query.dtype)  # [B, 1]
            keep = has_prev[:, :, None] > 0  # [B, 1, 1]
            prev, current = torch.where(keep, prev_bev, query), torch.where(keep, first_query, query)
        M = self.heads
        off, w = self.sampling(None if prev_bev is None else prev, query, pos)
        H, W = shape
        if self.shift_both:  # BEVFormer/SSR as released: both halves, even without a previous BEV (spec 12)
            refs = (ref + shift[:, None])[:, None].expand(B, 2, HW, 2)
        else:  # only the previous BEV moved with the ego
            refs = torch.stack([ref.expand(B, HW, 2) + (shift * has_prev)[:, None], ref.expand(B, HW, 2)], 1)
        loc = refs.transpose(1, 2)[:, :, :, None, None, :] + off[:, :, :, :, 0] / query.new_tensor([W, H])  # [B, HW, 2, M, P, 2]
        loc, w = loc.transpose(2, 3), 0.5 * w[:, :, :, :, 0].transpose(2, 3)  # [B, HW, M, 2, P, 2], [B, HW, M, 2, P]
        # The two queue frames are the two "levels" of one deformable attention, each point weighted by half:
        # the sum over levels is BEVFormer's mean over the queue.
        if prev_bev is None:  # both frames are the query: one map, read by the 2P points of both frames
            value = self.value_proj(query).view(B, HW, M, C // M)  # [B, HW, M, D]
            out = ms_deform_attn(value, [shape], loc.reshape(B, HW, M, 1, 2 * self.points, 2),
                                 w.reshape(B, HW, M, 1, 2 * self.points), self.attn_impl)  # [B, HW, C]
        else:
            value = self.value_proj(torch.stack([prev, current], 1)).view(B, 2 * HW, M, C // M)  # [B, 2HW, M, D]
            out = ms_deform_attn(value, [shape, shape], loc, w, self.attn_impl)
        return query + self.dropout(self.output_proj(out))


class SpatialCrossAttention(DeformableProjections):
    """Pillar queries attend into every camera that sees them (BEVFormer's MSDeformAttn3D)."""

    def __init__(self, dim: int, heads: int, points: int, num_z: int, dropout: float, select_visible: bool = True):
        if points % num_z:
            raise ValueError(f"SCA points ({points}) must be a multiple of the pillar heights ({num_z})")
        super().__init__(dim, dim, heads, 1, points, dropout)
        self.num_z, self.select_visible = num_z, select_visible

    def forward(self, query: torch.Tensor, feats: torch.Tensor, ref_cam: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
        """query [B, HW, C]; feats [B, N, C, Hf, Wf]; ref_cam [B, N, HW, Z, 2] normalised image points;
        visible [B, N, HW]. Returns [B, HW, C]."""
        B, HW, C = query.shape
        N, Hf, Wf = feats.shape[1], feats.shape[3], feats.shape[4]
        M, P, Z = self.heads, self.points, self.num_z
        value = self.value_proj(feats.flatten(3).transpose(2, 3)).view(B * N, Hf * Wf, M, C // M)
        if self.select_visible and self.attn_impl != "reference" and not exporting() and not torch.is_grad_enabled():
            return query + self.dropout(self.output_proj(self.attend_pairs(query, value, (Hf, Wf), ref_cam, visible)))
        if self.select_visible and not exporting():  # gather only the queries each camera sees (BEVFormer's
            # rebatching; its size depends on the data, so an exported graph takes all queries, masked alike)
            counts = visible.sum(-1)  # [B, N]
            L = max(int(counts.max()), 1)
            order = torch.argsort(visible.to(torch.int8), dim=-1, descending=True, stable=True)[..., :L]  # [B, N, L]
            valid = torch.arange(L, device=query.device) < counts[..., None]  # [B, N, L]
        else:
            order = torch.arange(HW, device=query.device).expand(B, N, HW)
            valid = visible
            L = HW
        q = torch.gather(query[:, None].expand(B, N, HW, C), 2, order[..., None].expand(B, N, L, C))  # [B, N, L, C]
        r = torch.gather(ref_cam, 2, order[..., None, None].expand(B, N, L, Z, 2))  # [B, N, L, Z, 2]
        off = self.offsets(q).view(B, N, L, M, 1, P // Z, Z, 2) / query.new_tensor([Wf, Hf])
        loc = (r[:, :, :, None, None, None] + off).view(B * N, L, M, 1, P, 2)
        w = softmax_over_points(self.weights(q).view(B * N, L, M, 1, P))
        out = ms_deform_attn(value, [(Hf, Wf)], loc, w, self.attn_impl).view(B, N, L, C) * valid[..., None]
        cells = (torch.arange(B, device=query.device)[:, None, None] * HW + order).flatten()  # [B*N*L] of B*HW
        slots = out.new_zeros(B * HW, C).index_add_(0, cells, out.flatten(0, 2)).view(B, HW, C)
        seen = visible.sum(1).clamp(min=1)[..., None]  # cameras that see each cell
        return query + self.dropout(self.output_proj(slots / seen))

    def attend_pairs(self, query: torch.Tensor, value: torch.Tensor, hw: tuple[int, int], ref_cam: torch.Tensor,
                     visible: torch.Tensor) -> torch.Tensor:
        """Inference without padding: every visible (cell, camera) pair is one query of a single deformable
        attention that reads its camera's map (``value_index``), where the rebatching above pads every
        camera to the most any camera sees. value [B*N, Hf*Wf, M, D]; returns the camera average [B, HW, C]."""
        B, HW, C = query.shape
        N, M, P, Z = visible.shape[1], self.heads, self.points, self.num_z
        b, n, cell = visible.nonzero(as_tuple=True)  # [K] pairs
        q = query[b, cell]  # [K, C]
        # [K, M, 1, P/Z, Z, 2] in feature-map cells, in the reference points' dtype (bf16 under autocast would
        # place the points to 1/256 of the map, where the rebatched path's division promotes them to float32)
        off = self.offsets(q).to(ref_cam.dtype).view(-1, M, 1, P // Z, Z, 2)
        # normalised, around each pillar's points (in place, no gradients here: the layout stays contiguous)
        loc = off.div_(off.new_tensor([hw[1], hw[0]])).add_(ref_cam[b, n, cell][:, None, None, None]).view(1, -1, M, 1, P, 2)
        w = softmax_over_points(self.weights(q).view(1, -1, M, 1, P))
        out = ms_deform_attn_gather(value, [hw], loc, w, value_index=(b * N + n)[None])[0]  # [K, C]
        slots = out.new_zeros(B * HW, C).index_add_(0, b * HW + cell, out).view(B, HW, C)
        return slots / visible.sum(1).clamp(min=1)[..., None]


class EncoderLayer(nn.Module):
    def __init__(self, dim: int, heads: int, ffn: int, tsa_points: int, sca_points: int, num_z: int, dropout: float,
                 select_visible: bool, shift_both: bool):
        super().__init__()
        self.tsa = TemporalSelfAttention(dim, heads, tsa_points, dropout, shift_both)
        self.sca = SpatialCrossAttention(dim, heads, sca_points, num_z, dropout, select_visible)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ffn, dim), nn.Dropout(dropout))
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(3))

    def forward(self, query, pos, prev_bev, ref_2d, shift, shape, feats, ref_cam, visible, first_query, prev_valid):
        query = self.norms[0](self.tsa(query, pos, prev_bev, ref_2d, shift, shape, first_query, prev_valid))
        query = self.norms[1](self.sca(query, feats, ref_cam, visible))
        return self.norms[2](query + self.ffn(query))


class BEVEncoder(nn.Module):
    """Six camera feature maps (+ previous BEV, can_bus) -> dense BEV [B, bev_h * bev_w, C]."""

    def __init__(self, dim: int, bev_h: int, bev_w: int, pc_range: tuple, layers: int, heads: int, ffn: int,
                 tsa_points: int, sca_points: int, num_z: int, num_cams: int, dropout: float = 0.1,
                 select_visible: bool = True, shift_both: bool = True, can_bus_norm: bool = False):
        """``can_bus_norm``: standardise the 18 can_bus entries by the training set's mean and standard
        deviation (buffers ``can_bus_mean``/``can_bus_std``, set by :meth:`set_can_bus_stats`) before
        ``can_bus_mlp``. As released (False) the raw values go in (docs/why_the_planner_did_not_learn.md
        measures both)."""
        super().__init__()
        self.dim, self.bev_h, self.bev_w, self.pc_range, self.num_z = dim, bev_h, bev_w, pc_range, num_z
        self.bev_embedding = nn.Parameter(torch.randn(bev_h * bev_w, dim))
        self.row_embed = nn.Parameter(torch.rand(bev_h, dim // 2))
        self.col_embed = nn.Parameter(torch.rand(bev_w, dim // 2))
        self.cams_embeds = nn.Parameter(torch.randn(num_cams, dim))
        self.level_embed = nn.Parameter(torch.randn(dim))
        self.can_bus_mlp = nn.Sequential(nn.Linear(18, dim // 2), nn.ReLU(), nn.Linear(dim // 2, dim), nn.ReLU(), nn.LayerNorm(dim))
        self.can_bus_norm = can_bus_norm
        if can_bus_norm:
            self.register_buffer("can_bus_mean", torch.zeros(18))
            self.register_buffer("can_bus_std", torch.ones(18))
        self.layers = nn.ModuleList(EncoderLayer(dim, heads, ffn, tsa_points, sca_points, num_z, dropout, select_visible,
                                                 shift_both) for _ in range(layers))
        i, j = torch.meshgrid(torch.arange(bev_h), torch.arange(bev_w), indexing="ij")
        self.register_buffer("ref_2d", torch.stack([(j.flatten() + 0.5) / bev_w, (i.flatten() + 0.5) / bev_h], -1), persistent=False)

    def prepare_for_inference(self) -> None:
        """Inference only, in place: every TSA's sampling layers take their share of the positional embedding
        once (:meth:`TemporalSelfAttention.fold_positional`); outputs equal to float rounding."""
        with torch.no_grad():
            pos = self.positional()
            for layer in self.layers:
                layer.tsa.fold_positional(pos)

    def set_attention_impl(self, impl: str) -> None:
        """The deformable-attention formulation of every TSA and SCA ("auto", "gather" or "reference"); the
        outputs agree to rounding (tests/test_deformable_attention.py)."""
        if impl not in IMPLEMENTATIONS:
            raise ValueError(f"unknown deformable-attention implementation {impl!r}; choose from {', '.join(IMPLEMENTATIONS)}")
        for m in self.modules():
            if isinstance(m, DeformableProjections):
                m.attn_impl = impl

    def set_can_bus_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Per-entry mean and standard deviation [18] of the training set's can_bus (``can_bus_norm``)."""
        if not self.can_bus_norm:
            raise ValueError("set_can_bus_stats needs an encoder built with can_bus_norm=True (model.can_bus_norm)")
        self.can_bus_mean.copy_(mean), self.can_bus_std.copy_(std)

    def can_bus_embedding(self, can_bus: torch.Tensor, hide_motion: torch.Tensor | None = None) -> torch.Tensor:
        """[B, 18] -> [B, C], added to every BEV query. ``hide_motion`` [B] bool (None: none): those samples' ego
        motion entries (``EGO_MOTION``) enter as zeros (after standardising, with ``can_bus_norm``: the training
        mean), as if unknown."""
        if self.can_bus_norm:
            can_bus = (can_bus - self.can_bus_mean) / self.can_bus_std
        if hide_motion is not None:
            motion = torch.zeros(18, dtype=torch.bool, device=can_bus.device)
            motion[list(EGO_MOTION)] = True
            can_bus = can_bus.masked_fill(hide_motion[:, None] & motion, 0.0)
        return self.can_bus_mlp(can_bus)

    def positional(self) -> torch.Tensor:
        """[HW, C]: concat(col_embed[j], row_embed[i]) for cell (i, j)."""
        return torch.cat([self.col_embed[None].expand(self.bev_h, -1, -1), self.row_embed[:, None].expand(-1, self.bev_w, -1)],
                         -1).flatten(0, 1)

    def cell_centres(self) -> torch.Tensor:
        """[HW, 2] (x, y) of every cell's centre, ``lidar`` frame (m)."""
        x0, y0, _, x1, y1, _ = self.pc_range
        return self.ref_2d * self.ref_2d.new_tensor([x1 - x0, y1 - y0]) + self.ref_2d.new_tensor([x0, y0])

    def pillars_in_cameras(self, lidar2img: torch.Tensor, image_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Project the pillar points of every cell: normalised image points [B, N, HW, Z, 2] and visibility [B, N, HW].
        Outside autocast, in lidar2img's dtype, as BEVFormer's ``point_sampling`` (``force_fp32``): under bf16
        autocast the projection would be a bf16 product, its pixel coordinates near 1 000 good to 4 px."""
        with torch.autocast(lidar2img.device.type, enabled=False):
            _, _, z0, _, _, z1 = self.pc_range
            zs = z0 + (torch.arange(self.num_z, device=lidar2img.device) + 0.5) / self.num_z * (z1 - z0)
            xy = self.cell_centres()  # [HW, 2] lidar
            pts = torch.cat([xy[:, None].expand(-1, self.num_z, 2), zs[None, :, None].expand(xy.shape[0], -1, 1),
                             torch.ones(xy.shape[0], self.num_z, 1, device=xy.device)], -1)  # [HW, Z, 4]
            cam = torch.einsum("bnij,hzj->bnhzi", lidar2img, pts)  # [B, N, HW, Z, 4]
            depth = cam[..., 2:3]
            uv = cam[..., :2] / depth.clamp(min=1e-5)
            uv = uv / uv.new_tensor([image_hw[1], image_hw[0]])
            ok = (depth[..., 0] > 1e-5) & (uv > 0).all(-1) & (uv < 1).all(-1)
            return uv, ok.any(-1)

    def forward(self, feats: torch.Tensor, lidar2img: torch.Tensor, can_bus: torch.Tensor, image_hw: tuple[int, int],
                prev_bev: torch.Tensor | None = None, prev_valid: torch.Tensor | None = None,
                hide_motion: torch.Tensor | None = None) -> torch.Tensor:
        """feats [B, N, C, Hf, Wf]; lidar2img [B, N, 4, 4]; can_bus [B, 18] (with temporal deltas);
        image_hw: padded input size; prev_bev [B, HW, C] or None; prev_valid [B] bool or None (all valid):
        samples marked False are encoded without the previous BEV (BEVFormer drops it at a scene start);
        hide_motion [B] bool or None: samples whose ego motion the can_bus embedding does not see
        (``can_bus_embedding``; the previous BEV is still aligned with it). Returns the BEV [B, HW, C]."""
        B = feats.shape[0]
        if prev_bev is not None and prev_valid is not None and not exporting():
            if not bool(prev_valid.any()):
                prev_bev, prev_valid = None, None
            elif bool(prev_valid.all()):
                prev_valid = None
        feats = feats + (self.cams_embeds[None, :, :, None, None] + self.level_embed[None, None, :, None, None])
        query = self.bev_embedding[None].expand(B, -1, -1) + self.can_bus_embedding(can_bus, hide_motion)[:, None]
        pos = self.positional()[None].expand(B, -1, -1)
        ref_cam, visible = self.pillars_in_cameras(lidar2img, image_hw)
        shift = self.ego_shift(can_bus)
        first_query = query  # [B, HW, C]: TSA's "current" value at every layer when a previous BEV exists
        for layer in self.layers:
            query = layer(query, pos, prev_bev, self.ref_2d, shift, (self.bev_h, self.bev_w), feats, ref_cam, visible,
                          first_query, prev_valid)
        return query

    def ego_shift(self, can_bus: torch.Tensor) -> torch.Tensor:
        """[B, 2] shift (x, y), in normalised BEV units, of the previous BEV's reference points (spec 4.2)."""
        x0, y0, _, x1, y1, _ = self.pc_range
        dx, dy = can_bus[:, 0], can_bus[:, 1]
        d = (dx * dx + dy * dy).sqrt()  # (not torch.hypot: ONNX has no such op)
        theta = torch.deg2rad(torch.rad2deg(can_bus[:, 16]) - torch.rad2deg(torch.atan2(dy, dx)))
        grid_y, grid_x = (y1 - y0) / self.bev_h, (x1 - x0) / self.bev_w
        return torch.stack([d * torch.sin(theta) / grid_x / self.bev_w, d * torch.cos(theta) / grid_y / self.bev_h], -1)

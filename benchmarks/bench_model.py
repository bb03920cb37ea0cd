"""Model speed on the CPU (2 threads, batch 1); prints JSON, asserts nothing.

    python -m benchmarks.bench_model [--presets tiny paper] [--iters 3]

1. Eval forward latency per stage (backbone, BEV encoder, head) for each preset.
2. Training step time (forward + backward + AdamW step) with cfc on and off, and their ratio.
3. Deformable-attention forward + backward at the paper's SCA shapes, with and without the
   visible-query selection.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace

import torch

from echop.model.bev_encoder import SpatialCrossAttention
from echop.model.echop import PRESETS, EchoP

from tests.test_model import make_batch


def timed(fn, iters: int) -> float:
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    return (time.perf_counter() - t0) / iters


def stage_latency(model: EchoP, iters: int) -> dict:
    model.eval()
    batch = make_batch(model.cfg, B=1, Q=1)
    img, l2i, can = batch["img"][:, -1], batch["lidar2img"][:, -1], batch["can_bus"][:, -1]
    cmd = batch["ego_fut_cmd"].argmax(-1)
    with torch.no_grad():
        feats = model.backbone(img)
        bev = model.encoder(feats, l2i, can, img.shape[-2:], None)
        t_backbone = timed(lambda: model.backbone(img), iters)
        t_encoder = timed(lambda: model.encoder(feats, l2i, can, img.shape[-2:], None), iters)
        t_head = timed(lambda: model.plan(bev, cmd, model.waypoints), iters)
        t_total = timed(lambda: model(batch), iters)
    return {"backbone_s": round(t_backbone, 4), "bev_encoder_s": round(t_encoder, 4), "head_s": round(t_head, 4),
            "forward_s": round(t_total, 4)}


def train_steps(preset: str, iters: int) -> dict:
    """Median training-step time with cfc on and off: the two models share their initial weights and their
    steps are interleaved, so that drifts of the machine affect both alike."""
    models, opts = {}, {}
    for cfc in (True, False):
        torch.manual_seed(0)
        models[cfc] = EchoP(replace(PRESETS[preset](), cfc=cfc)).train()
        opts[cfc] = torch.optim.AdamW([p for p in models[cfc].parameters() if p.requires_grad], lr=1e-4)
    batch = make_batch(models[True].cfg, B=1, Q=3)
    times = {True: [], False: []}
    for k in range(iters + 1):
        for cfc in (True, False):
            t0 = time.perf_counter()
            loss = models[cfc](batch)["losses"]["total"]
            opts[cfc].zero_grad()
            loss.backward()
            opts[cfc].step()
            if k:  # the first round warms up
                times[cfc].append(time.perf_counter() - t0)
    on, off = statistics.median(times[True]), statistics.median(times[False])
    return {"cfc_on_s": round(on, 3), "cfc_off_s": round(off, 3), "ratio": round(on / off, 3)}


def sca_timing(select_visible: bool, iters: int) -> float:
    """Paper SCA shapes: 10000 queries, 6 cameras, 12x20 features, 256 channels, 8 heads, 8 points."""
    torch.manual_seed(0)
    sca = SpatialCrossAttention(256, 8, 8, 4, 0.0, select_visible)
    B, N, HW = 1, 6, 10000
    query = torch.randn(B, HW, 256, requires_grad=True)
    feats = torch.randn(B, N, 256, 12, 20, requires_grad=True)
    ref = torch.rand(B, N, HW, 4, 2)
    # Each cell is seen by one or two cameras, as with the nuScenes rig (about 1/4 of the cells per camera).
    cam_of_cell = torch.arange(HW) % N
    visible = torch.zeros(B, N, HW, dtype=torch.bool)
    visible[0, cam_of_cell, torch.arange(HW)] = True
    half = torch.arange(0, HW, 2)
    visible[0, (cam_of_cell[half] + 1) % N, half] = True

    def step():
        out = sca(query, feats, ref, visible)
        out.sum().backward()

    return timed(step, iters)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["tiny", "paper"])
    ap.add_argument("--iters", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(2)
    out = {"threads": torch.get_num_threads(), "batch": 1, "eval_forward": {}, "train_step": {}}
    for preset in args.presets:
        torch.manual_seed(0)
        out["eval_forward"][preset] = stage_latency(EchoP(PRESETS[preset]()), args.iters)
        print(json.dumps({preset: out["eval_forward"][preset]}), flush=True)
        out["train_step"][preset] = train_steps(preset, args.iters)
        print(json.dumps({preset: out["train_step"][preset]}), flush=True)
    sel, full = sca_timing(True, args.iters), sca_timing(False, args.iters)
    out["sca_fwd_bwd_paper_shapes"] = {"visible_selection_s": round(sel, 3), "all_queries_s": round(full, 3)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

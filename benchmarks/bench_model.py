"""Model speed on the CPU (2 threads, batch 1); prints JSON, asserts nothing. Every ratio compares two
variants measured in this run, interleaved so that drifts of the machine affect both alike: a ratio is the
median over rounds of the two variants' times in the same round.

    python -m benchmarks.bench_model [--presets tiny paper] [--iters 3] [--skip-train-paper] [--out FILE]
    python -m benchmarks.bench_model --presets      # the kernels only

The whole result, with the host and the command, is also written to ``--out`` (runs/bench/model.json), from
which ``python -m benchmarks.perf_page`` writes docs/performance.md's tables.

1. Deformable attention alone at the paper's TSA and SCA shapes: the grid_sample reference against the gather
   path, forward and forward + backward (medians of at least 10 interleaved rounds: a round takes under a
   second), their max abs differences, and how far each is from the float64 result. Then the backbone's
   3x3 stride-1 convolutions at the presets' shapes: oneDNN's direct kernel against Winograd F(4x4, 3x3).
2. Eval forward per stage (backbone, BEV encoder without and with a previous BEV, head) for each preset:
   "reference" (grid_sample attention, BatchNorm as trained), "direct" (gather attention, BatchNorm folded,
   channels-last, TSA's positional share computed once), "fast" (direct, plus the wide 3x3 stride-1
   convolutions as Winograd F(4x4, 3x3): what ``load_model`` gives on the CPU) and "compiled" (direct, then
   the backbone and encoder through torch.compile with frozen weights; its compile time is in warm_up_s),
   all under inference_mode, with the machine's sgemm rate timed in the same rounds (``SgemmProbe``);
   ``one_forward``: each variant's seconds, minor page faults and system CPU seconds in one more forward.
   The tiny preset takes at least 20 rounds: its forward lasts milliseconds, so a few rounds are noise.
3. Training step (forward + backward + AdamW) with cfc on and off, each with both attention paths; training
   samples/s at the tiny preset.
4. ``malloc``: the fast eval forward and the (gather, cfc on) training step in two worker processes, one that
   keeps freed memory (``echop.runtime.keep_freed_memory``, as the CLI and the rest of this benchmark do) and
   one with glibc's defaults, called in turn.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import resource
import statistics
import time
from dataclasses import replace

import numpy as np
import torch
import torch.nn.functional as F

from echop.data.infos import CAMERAS
from echop.model.deformable_attention import ms_deform_attn_gather, ms_deform_attn_reference
from echop.model.echop import PRESETS, EchoP
from echop.model.winograd import WinogradConv2d
from echop.runtime import keep_freed_memory

from benchmarks.results import save
from tests.test_model import make_batch


class Rounds(dict):
    """Median seconds per call of each function (the dict's values), with the rounds behind them."""

    def __init__(self, rounds: dict[str, list[float]]):
        super().__init__({k: statistics.median(v) for k, v in rounds.items()})
        self.rounds = rounds

    def ratio(self, slow, fast) -> float:
        """The median over rounds of ``slow``'s seconds over ``fast``'s in the same round: a drift of the
        machine between rounds cancels, where a ratio of medians would mix rounds of different speed."""
        return statistics.median(a / b for a, b in zip(self.rounds[slow], self.rounds[fast]))


def interleaved(fns: dict, iters: int) -> Rounds:
    """Each function timed once per round, round after round (the first round warms up)."""
    times = {k: [] for k in fns}
    for r in range(iters + 1):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            if r:
                times[k].append(time.perf_counter() - t0)
    return Rounds(times)


# ---------------------------------------------------------------------------------------------- kernels
def kernel_inputs(shapes: list[tuple[int, int]], B: int, Q: int, M: int, P: int, spread: float, around_queries: bool) -> tuple:
    """Random values, weights and locations: ``around_queries``, each of the Q = H x W queries samples within
    ``spread`` (in map units) of its own cell centre, as TSA's points lie around their BEV cell; else the
    points lie within ``spread`` of the map centre (1.0: anywhere on it)."""
    g = torch.Generator().manual_seed(0)
    D, L = 256 // M, len(shapes)
    S = sum(h * w for h, w in shapes)
    value = torch.randn(B, S, M, D, generator=g)
    centre = torch.full((Q, 2), 0.5)
    if around_queries:
        (h, w), = set(shapes)
        i, j = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        centre = torch.stack([(j.flatten() + 0.5) / w, (i.flatten() + 0.5) / h], -1)  # [Q, 2]
    loc = centre[None, :, None, None, None] + spread * (torch.rand(B, Q, M, L, P, 2, generator=g) - 0.5)
    weights = torch.softmax(torch.randn(B, Q, M, L * P, generator=g), -1).view(B, Q, M, L, P)
    return value, shapes, loc, weights


KERNEL_SHAPES = {
    # TSA: 10000 BEV queries; the queue's two 100x100 BEVs are two levels; points within a few cells of their own.
    "tsa": dict(shapes=[(100, 100), (100, 100)], B=1, Q=10000, M=8, P=4, spread=0.1, around_queries=True),
    # SCA: 6 cameras x the queries each sees (about 2500: a cell is seen by 1-2 of them), one 12x20 map (C5 of
    # 640x384), 8 points (4 pillar heights x 2) anywhere on it.
    "sca": dict(shapes=[(12, 20)], B=6, Q=2500, M=8, P=8, spread=1.0, around_queries=False),
}


def kernel_timing(name: str, iters: int) -> dict:
    value, shapes, loc, weights = kernel_inputs(**KERNEL_SHAPES[name])
    impls = {"reference": ms_deform_attn_reference, "gather": ms_deform_attn_gather}
    with torch.no_grad():
        fwd = interleaved({k: (lambda f=f: f(value, shapes, loc, weights)) for k, f in impls.items()}, iters)
    leaves = [t.clone().requires_grad_(True) for t in (value, loc, weights)]
    grad = torch.randn(value.shape[0], loc.shape[1], value.shape[2] * value.shape[3], generator=torch.Generator().manual_seed(1))

    def fwd_bwd(f):
        out = f(leaves[0], shapes, leaves[1], leaves[2])
        return (out, *torch.autograd.grad(out, leaves, grad))

    both = interleaved({k: (lambda f=f: fwd_bwd(f)) for k, f in impls.items()}, iters)
    a, b = fwd_bwd(impls["gather"]), fwd_bwd(impls["reference"])
    names = ("out", "grad_value", "grad_loc", "grad_weights")
    diffs = {k: float((x - y).detach().abs().max()) for k, x, y in zip(names, a, b)}
    scale = {k: float(y.detach().abs().max()) for k, y in zip(names, b)}
    leaves64 = [t.detach().double().requires_grad_(True) for t in leaves]  # the same inputs, the float64 sum
    out64 = ms_deform_attn_reference(leaves64[0], shapes, leaves64[1], leaves64[2])
    exact = (out64, *torch.autograd.grad(out64, leaves64, grad.double()))
    off = {impl: {k: float((x.detach().double() - y).abs().max()) for k, x, y in zip(names, r, [t.detach() for t in exact])}
           for impl, r in (("gather", a), ("reference", b))}
    return {"shapes": KERNEL_SHAPES[name],
            "forward_s": {k: round(v, 4) for k, v in fwd.items()}, "forward_speedup": round(fwd.ratio("reference", "gather"), 2),
            "fwd_bwd_s": {k: round(v, 4) for k, v in both.items()}, "fwd_bwd_speedup": round(both.ratio("reference", "gather"), 2),
            "max_abs_diff": diffs, "max_abs_of_reference": scale, "max_abs_diff_from_float64": off}


# ResNet's 3x3 stride-1 convolutions at the presets' map sizes (6 cameras): (channels, H, W).
CONV_SHAPES = {"paper": [(64, 96, 160), (128, 48, 80), (256, 24, 40), (512, 12, 20)],
               "tiny": [(128, 8, 16), (256, 4, 8), (512, 2, 4)]}


def conv_timing(iters: int) -> list[dict]:
    """oneDNN's direct convolution (channels-last, the fast backbone's layout) against Winograd F(4x4, 3x3)
    alone at each shape of ``CONV_SHAPES``, whether or not ``use_winograd`` would swap it (64 channels: not),
    and Winograd's distance from the float64 convolution."""
    out = []
    g = torch.Generator().manual_seed(0)
    for preset, shapes in CONV_SHAPES.items():
        for C, H, W in shapes:
            conv = torch.nn.Conv2d(C, C, 3, padding=1)
            x = torch.randn(6, C, H, W, generator=g).contiguous(memory_format=torch.channels_last)
            with torch.no_grad():
                wino, direct = WinogradConv2d(conv), conv.to(memory_format=torch.channels_last)
                t = interleaved({"direct": lambda: direct(x), "winograd": lambda: wino(x)}, iters)
                exact = F.conv2d(x.double(), conv.weight.double(), conv.bias.double(), padding=1)
                err = {k: float((f(x).double() - exact).abs().max()) for k, f in (("direct", direct), ("winograd", wino))}
            out.append({"preset": preset, "channels": C, "map": [H, W], **{f"{k}_s": round(v, 5) for k, v in t.items()},
                        "winograd_speedup": round(t.ratio("direct", "winograd"), 2),
                        "max_abs_diff_from_float64": err, "max_abs_of_output": float(exact.abs().max())})
    return out


# ---------------------------------------------------------------------------------------------- model
def nuscenes_batch(cfg, B: int = 1, Q: int = 1) -> dict:
    """``make_batch`` with the nuScenes camera rig (the synthetic world's copy of its calibration) at the
    model's image size, so that spatial cross-attention sees as many (query, camera) pairs as on real data."""
    from echop.data.dataset import lidar2img
    from echop.synth.frames import LIDAR_CHANNEL, make_rig

    W, H = cfg.image_size
    rig = make_rig(W, H)
    lidar_inv = np.linalg.inv(rig[LIDAR_CHANNEL].sensor_to_ego())
    l2i = []
    for cam in CAMERAS:
        s2l = lidar_inv @ rig[cam].sensor_to_ego()
        l2i.append(lidar2img({"sensor2lidar_rotation": s2l[:3, :3], "sensor2lidar_translation": s2l[:3, 3],
                              "cam_intrinsic": rig[cam].intrinsic}, (1.0, 1.0)))
    batch = make_batch(cfg, B=B, Q=Q)
    batch["lidar2img"] = torch.tensor(np.stack(l2i), dtype=torch.float32).expand(B, Q, -1, -1, -1).clone()
    batch["future_lidar2img"] = batch["lidar2img"][:, -1].clone()
    return batch


VARIANTS = ("reference", "direct", "fast", "compiled")


def timed(fn) -> dict:
    """Seconds, minor page faults and system CPU seconds of one call of ``fn``."""
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    fn()
    seconds, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
    return {"s": seconds, "minor_faults": r1.ru_minflt - r0.ru_minflt, "system_s": round(r1.ru_stime - r0.ru_stime, 3)}


def variant(preset: str, name: str) -> EchoP:
    """The preset's model (seed 0): "reference" as echop ran it before (grid_sample attention, BatchNorm as
    trained), "fast" as ``load_model`` prepares it for inference on the CPU, "direct" the same with every
    convolution direct (no Winograd), "compiled" ``torch.compile``d (``prepare_for_inference(compile=True)``,
    direct convolutions)."""
    torch.manual_seed(0)
    model = EchoP(PRESETS[preset]()).eval()
    if name == "reference":
        model.encoder.set_attention_impl("reference")
    else:
        model.prepare_for_inference(compile=name == "compiled", winograd=name == "fast")
    return model


class SgemmProbe:
    """The machine's speed while a stage is timed: one 2048 x 2048 x 2048 float32 matrix product (8.6 GMAC),
    timed in every round beside the variants. This machine's rate drifts between about 45 and 90 GMAC/s
    within minutes (a shared host), so a stage's seconds are comparable across runs only with it."""

    N = 2048

    def __init__(self):
        self.a = torch.randn(self.N, self.N, generator=torch.Generator().manual_seed(0))

    def __call__(self):
        torch.mm(self.a, self.a)

    def gmac_s(self, seconds: float) -> float:
        return round(self.N**3 / seconds / 1e9, 1)


def stage_latency(preset: str, iters: int, variants: tuple[str, ...] = VARIANTS) -> dict:
    models = {k: variant(preset, k) for k in variants}
    probe = SgemmProbe()
    batch = nuscenes_batch(models["reference"].cfg, B=1, Q=1)
    img, l2i, can = batch["img"][:, -1], batch["lidar2img"][:, -1], batch["can_bus"][:, -1]
    cmd = batch["ego_fut_cmd"].argmax(-1)
    out = {}
    t0 = time.perf_counter()
    with torch.inference_mode():
        feats = models["reference"].backbone(img)
        bev = models["reference"].encoder(feats, l2i, can, img.shape[-2:], None)
        plans = {k: m(batch)["traj"] for k, m in models.items()}  # also the first (compiling) call of each graph
        for m in models.values():
            m.encoder(feats, l2i, can, img.shape[-2:], bev)
    out["warm_up_s"] = round(time.perf_counter() - t0, 1)
    stages = {
        "backbone_s": lambda m: m.backbone(img),
        "bev_encoder_s": lambda m: m.encoder(feats, l2i, can, img.shape[-2:], None),
        "bev_encoder_with_prev_bev_s": lambda m: m.encoder(feats, l2i, can, img.shape[-2:], bev),
        "head_s": lambda m: m.plan(bev, cmd, m.waypoints),
        "forward_s": lambda m: m(batch),
    }
    def run(stage, k):
        with torch.inference_mode():
            stages[stage](models[k])

    for stage in stages:
        t = interleaved({k: (lambda k=k: run(stage, k)) for k in models} | {"probe": probe}, iters)
        out[stage] = {k: round(t[k], 4) for k in models} | {
            f"speedup_{k}": round(t.ratio("reference", k), 2) for k in models if k != "reference"}
        out[stage]["machine_sgemm_gmac_s"] = probe.gmac_s(t["probe"])
        if {"direct", "fast"} <= models.keys():  # what Winograd adds
            out[stage]["fast_over_direct"] = round(t.ratio("direct", "fast"), 3)
    out["one_forward"] = {k: timed(lambda k=k: run("forward_s", k)) for k in models}
    # one frame, no history
    out["max_abs_traj_diff_m"] = {k: float((plans["reference"] - p).abs().max()) for k, p in plans.items() if k != "reference"}
    return out


def training_step(preset: str, cfc: bool = True, impl: str = "gather"):
    """One training step (forward + backward + AdamW) of a fresh model (seed 0, so models built alike share
    their initial weights) on a 3-frame batch, as a function to call."""
    torch.manual_seed(0)
    model = EchoP(replace(PRESETS[preset](), cfc=cfc)).train()
    model.encoder.set_attention_impl(impl)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    batch = nuscenes_batch(model.cfg, B=1, Q=3)

    def step():
        loss = model(batch)["losses"]["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return step


def train_steps(preset: str, iters: int) -> dict:
    """Median training-step time with cfc on and off and both attention paths, steps interleaved."""
    steps = {(cfc, impl): training_step(preset, cfc, impl) for cfc in (True, False) for impl in ("reference", "gather")}
    t = interleaved(steps, iters)
    name = lambda cfc, impl: f"cfc_{'on' if cfc else 'off'}_{impl}_s"
    return {name(*k): round(v, 3) for k, v in t.items()} | {
        "cfc_on_over_off": round(t.ratio((True, "gather"), (False, "gather")), 3),
        "samples_per_s_cfc_on": {impl: round(1 / t[True, impl], 2) for impl in ("reference", "gather")},
        "gather_speedup_cfc_on": round(t.ratio((True, "reference"), (True, "gather")), 2)}


# ---------------------------------------------------------------------------------------------- malloc
def malloc_worker(conn, keep: bool, preset: str, task: str) -> None:
    """A process with freed memory kept or with glibc's defaults (a setting glibc cannot undo in one
    process), holding the fast eval model or a (gather, cfc on) training model; each message runs one call
    and answers ``timed``'s dict."""
    if keep:
        keep_freed_memory()
    torch.set_num_threads(2)
    if task == "eval_forward":
        model = variant(preset, "fast")
        batch = nuscenes_batch(model.cfg, B=1, Q=1)

        def call():
            with torch.inference_mode():
                model(batch)
    else:
        call = training_step(preset)
    while conn.recv():
        conn.send(timed(call))


def malloc_comparison(preset: str, task: str, iters: int) -> dict:
    """Median seconds, page faults and system seconds per call with freed memory kept and with glibc's
    defaults, in two worker processes called in turn (the first round warms up)."""
    ctx = multiprocessing.get_context("spawn")
    workers = {}
    for name, keep in (("kept", True), ("glibc_default", False)):
        parent, child = ctx.Pipe()
        workers[name] = (ctx.Process(target=malloc_worker, args=(child, keep, preset, task), daemon=True), parent)
        workers[name][0].start()
    runs = {name: [] for name in workers}
    for r in range(iters + 1):
        for name, (_, conn) in workers.items():
            conn.send(True)
            result = conn.recv()
            if r:
                runs[name].append(result)
    for proc, conn in workers.values():
        conn.send(False)
        proc.join()
    out = {name: {k: round(statistics.median(x[k] for x in v), 4) for k in v[0]} for name, v in runs.items()}
    return out | {"kept_speedup": round(out["glibc_default"]["s"] / out["kept"]["s"], 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="*", default=["tiny", "paper"], help="none: the kernels only")
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--skip-train-paper", action="store_true", help="the paper training steps take minutes")
    ap.add_argument("--out", help="JSON file for the whole result (default runs/bench/model.json)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    keep_freed_memory()
    out = {"threads": torch.get_num_threads(), "batch": 1, "kernels": {}, "eval_forward": {}, "train_step": {}, "malloc": {}}
    for name in KERNEL_SHAPES:
        out["kernels"][name] = kernel_timing(name, max(args.iters, 10))
        print(json.dumps({name: out["kernels"][name]}), flush=True)
    out["kernels"]["winograd"] = conv_timing(max(args.iters, 10))
    print(json.dumps({"winograd": out["kernels"]["winograd"]}), flush=True)
    for preset in args.presets:
        out["eval_forward"][preset] = stage_latency(preset, args.iters if preset == "paper" else max(args.iters, 20))
        print(json.dumps({preset: out["eval_forward"][preset]}), flush=True)
        if preset == "paper" and args.skip_train_paper:
            continue
        out["train_step"][preset] = train_steps(preset, args.iters if preset == "paper" else max(args.iters, 12))
        print(json.dumps({preset: out["train_step"][preset]}), flush=True)
    for preset in args.presets:
        tasks = ("eval_forward",) if preset == "paper" and args.skip_train_paper else ("eval_forward", "train_step")
        out["malloc"][preset] = {task: malloc_comparison(preset, task, args.iters if preset == "paper" else 12)
                                 for task in tasks}
    print(json.dumps({"malloc": out["malloc"]}), flush=True)
    print(json.dumps(out, indent=1))
    save(out, "model", args.out)


if __name__ == "__main__":
    main()

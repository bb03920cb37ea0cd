"""GPU benchmark: paper-preset latency (batch 1, fp32 and bf16) as ms/iter like the paper's table, the training
step with cfc on and off, and peak memory; prints one JSON. Finishes in a few minutes including warm-up.

    python -m benchmarks.bench_gpu [--preset paper] [--iters 20] [--train-iters 5]

On a machine without CUDA it skips the CUDA measurements (saying so in the JSON) and runs the same code on the
CPU at the tiny preset for one iteration, so that the test suite covers it.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import torch

from echop.model.echop import PRESETS, EchoP

from .bench_model import nuscenes_batch


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_mb(device: torch.device) -> float | None:
    return round(torch.cuda.max_memory_allocated(device) / 2**20, 1) if device.type == "cuda" else None


def _reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def _timed_ms(fn, device: torch.device, warmup: int, iters: int) -> float:
    for _ in range(warmup):
        fn()
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    _sync(device)
    return round((time.perf_counter() - t0) / iters * 1000, 2)


def inference_latency(preset: str, device: torch.device, dtype: torch.dtype, impl: str, warmup: int, iters: int) -> dict:
    """Eval forward of one frame (no history), as the paper's latency table: ms/iter and peak memory."""
    torch.manual_seed(0)
    model = EchoP(PRESETS[preset]()).to(device).prepare_for_inference()
    model.encoder.set_attention_impl(impl)
    batch = {k: v.to(device) for k, v in nuscenes_batch(model.cfg, B=1, Q=1).items()}
    _reset_peak(device)

    def step():
        with torch.inference_mode(), torch.autocast(device.type, dtype=dtype, enabled=dtype != torch.float32):
            return model(batch)["traj"]

    ms = _timed_ms(step, device, warmup, iters)
    return {"ms_per_iter": ms, "fps": round(1000 / ms, 2), "peak_memory_mb": _peak_mb(device)}


def train_step(preset: str, device: torch.device, cfc: bool, dtype: torch.dtype, warmup: int, iters: int) -> dict:
    """Forward + backward + AdamW on a 3-frame queue and the future frame, batch 1."""
    torch.manual_seed(0)
    model = EchoP(replace(PRESETS[preset](), cfc=cfc)).to(device).train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    batch = {k: v.to(device) for k, v in nuscenes_batch(model.cfg, B=1, Q=3).items()}
    _reset_peak(device)

    def step():
        with torch.autocast(device.type, dtype=dtype, enabled=dtype != torch.float32):
            loss = model(batch)["losses"]["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    ms = _timed_ms(step, device, warmup, iters)
    return {"ms_per_iter": ms, "peak_memory_mb": _peak_mb(device)}


def run(preset: str, device: torch.device, iters: int, train_iters: int, warmup: int) -> dict:
    dtypes = {"fp32": torch.float32, "bf16": torch.bfloat16}
    out = {"preset": preset, "device": str(device), "batch": 1, "inference": {}, "train_step": {}}
    for name, dtype in dtypes.items():
        for impl in ("gather", "reference"):
            out["inference"][f"{name}_{impl}"] = inference_latency(preset, device, dtype, impl, warmup, iters)
    for name, dtype in dtypes.items():
        for cfc in (False, True):
            out["train_step"][f"{name}_cfc_{'on' if cfc else 'off'}"] = train_step(preset, device, cfc, dtype, warmup,
                                                                                  train_iters)
        on, off = out["train_step"][f"{name}_cfc_on"], out["train_step"][f"{name}_cfc_off"]
        out["train_step"][f"{name}_cfc_on_over_off"] = round(on["ms_per_iter"] / off["ms_per_iter"], 3)
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--iters", type=int, default=20, help="timed inference iterations (after warm-up)")
    ap.add_argument("--train-iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=3)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    result = {"torch": torch.__version__, "cuda": torch.cuda.is_available()}
    if torch.cuda.is_available():
        device = torch.device("cuda")
        torch.backends.cuda.matmul.allow_tf32 = False  # fp32 means fp32
        torch.backends.cudnn.allow_tf32 = False
        result["gpu"] = torch.cuda.get_device_name(device)
        result |= run(args.preset, device, args.iters, args.train_iters, args.warmup)
    else:
        result["skipped"] = "no CUDA device: the CUDA measurements did not run; cpu_smoke ran the same code on the CPU"
        torch.set_num_threads(2)
        result["cpu_smoke"] = run("tiny", torch.device("cpu"), 1, 1, 1)
    result["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()

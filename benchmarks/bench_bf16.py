"""bf16 inference on the CPU: ``echop eval`` of trained checkpoints in float32 and under CPU bf16 autocast,
one after the other in one process; prints JSON, asserts nothing.

    python -m benchmarks.bench_bf16 [--run runs/demo] [--out runs/bench/bf16.json]

For each of the run's SSR and EchoP checkpoints (``<run>/{ssr,echop}/checkpoints/best.pt`` on the run's val
infos): L2 avg (UniAD, VAD) and CR avg (UniAD) in each precision, L_curbev, how far the plans moved (mean and
max over waypoints of the distance between the two plans) and the wall time of each eval (the camera-reliance
passes included). ``benchmarks.perf_page`` writes docs/performance.md's bf16 table from the JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.results import save
from echop.evaluate import evaluate
from echop.runtime import keep_freed_memory

MODELS = {"EchoP": "echop", "SSR": "ssr"}


def compare(checkpoint: Path, work: Path) -> dict:
    out = {}
    for amp in ("none", "bf16"):
        t0 = time.perf_counter()
        m = evaluate(str(checkpoint), None, str(work / amp), amp=amp, log=lambda *_: None)
        out[amp] = {"eval_s": round(time.perf_counter() - t0, 1), "l2_avg_uniad": m["model"]["uniad"]["L2"]["avg"],
                    "l2_avg_vad": m["model"]["vad"]["L2"]["avg"], "cr_avg_uniad": m["model"]["uniad"]["CR"]["avg"],
                    "L_curbev": m["L_curbev"], "num_samples": m["model"]["num_samples"]}
    plans = {amp: np.load(work / amp / "predictions.npz")["pred_traj"] for amp in ("none", "bf16")}
    moved = np.linalg.norm(plans["bf16"] - plans["none"], axis=-1)  # [N, 6] m
    return out | {"plans_moved_mean_m": float(moved.mean()), "plans_moved_max_m": float(moved.max()),
                  "slowdown": round(out["bf16"]["eval_s"] / out["none"]["eval_s"], 2)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default="runs/demo", help="a finished `echop demo` run")
    ap.add_argument("--out", help="JSON file for the result (default runs/bench/bf16.json)")
    args = ap.parse_args(argv)
    ckpts = {name: Path(args.run) / sub / "checkpoints" / "best.pt" for name, sub in MODELS.items()}
    missing = [str(p) for p in ckpts.values() if not p.is_file()]
    if missing:
        print(f"bench_bf16: {', '.join(missing)} missing; run `make demo` first (or pass --run)", file=sys.stderr)
        return 2
    torch.set_num_threads(2)
    keep_freed_memory()
    result = {"run": args.run, "models": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name, ckpt in ckpts.items():
            result["models"][name] = compare(ckpt, Path(tmp) / name)
            print(json.dumps({name: result["models"][name]}), flush=True)
    save(result, "bf16", args.out, argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())

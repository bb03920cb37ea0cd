"""Training and evaluation throughput of the tiny preset on the CPU, and DDP with 2 gloo processes vs 1;
prints JSON, asserts nothing.

    python -m benchmarks.bench_train [--out runs/bench/train.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from echop.config import load
from echop.data.infos import load_infos
from echop.data.prepare import prepare
from echop.evaluate import evaluate
from echop.runtime import keep_freed_memory
from echop.synth.generate import SynthConfig, generate
from echop.train import train

from benchmarks.results import save

STEPS = 20


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="JSON file for the result (default runs/bench/train.json)")
    args = ap.parse_args()
    keep_freed_memory()  # as the CLI, which the DDP run goes through
    out = {"preset": "tiny", "batch_per_process": 1}  # the host: benchmarks.results
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "synth"
        generate(SynthConfig(out=str(root), scenes=5, seed=0, keyframes=20, width=160, height=90))
        paths = prepare(str(root), "v1.0-synth", str(Path(tmp) / "infos_{split}.pkl"), log=lambda *_: None)
        base = [f"train_infos={paths['train']}", f"val_infos={paths['val']}"]
        cfg = load("tiny", None, [*base, f"run_dir={tmp}/single", f"max_steps={STEPS}"])
        t0 = time.perf_counter()
        run = train(cfg, log=lambda *_: None)
        single = time.perf_counter() - t0
        out["train_1proc"] = {"steps": STEPS, "seconds": round(single, 2), "samples_per_s": round(STEPS / single, 2)}
        t0 = time.perf_counter()
        evaluate(run["last_checkpoint"], str(paths["val"]), f"{tmp}/eval", log=lambda *_: None)
        n_val = len(load_infos(paths["val"])[0])
        ev = time.perf_counter() - t0
        out["eval"] = {"samples": n_val, "seconds": round(ev, 2), "samples_per_s": round(n_val / ev, 2)}
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29544", "-m", "echop.cli",
               "train", "--preset", "tiny", *base, f"run_dir={tmp}/ddp", f"max_steps={STEPS // 2}"]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
        ddp = time.perf_counter() - t0
        out["train_ddp_2proc_gloo"] = {"steps": STEPS // 2, "samples": STEPS, "seconds_incl_startup": round(ddp, 2),
                                       "samples_per_s": round(STEPS / ddp, 2)}
    print(json.dumps(out, indent=1))
    save(out, "train", args.out)


if __name__ == "__main__":
    main()

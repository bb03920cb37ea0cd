"""Loader throughput (samples/s) of ``PlanningDataset`` through a torch DataLoader; prints JSON.

    python -m benchmarks.bench_loader [--out runs/bench/loader.json]

Each sample is a full training item: 3 queue frames + the future frame = 24 JPEG decodes and resizes,
photometric distortion and GridMask on the current frame. Measured with 0 and 2 workers, at the tiny
(160x90) and paper (640x360, padded to 640x384) sizes, from 640x360 synthetic JPEGs and from 1600x900
ones (the size of real nuScenes images).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from echop.data.dataset import DataConfig, PlanningDataset, collate
from echop.data.infos import load_infos
from echop.data.prepare import prepare
from echop.synth.generate import SynthConfig, generate

from benchmarks.results import save

SIZES = {"tiny": (160, 90), "paper": (640, 360)}


def throughput(infos, size, workers: int, n: int = 32) -> float:
    ds = PlanningDataset(infos, DataConfig(image_size=size), train=True)
    loader = torch.utils.data.DataLoader(ds, batch_size=1, shuffle=True, num_workers=workers, collate_fn=collate,
                                         generator=torch.Generator().manual_seed(0), persistent_workers=False)
    it = iter(loader)
    for _ in range(4):  # warm-up (worker start-up)
        next(it)
    t0 = time.perf_counter()
    for _ in range(n):
        next(it)
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sources", nargs="+", default=["640x360", "1600x900"], help="JPEG sizes to generate")
    ap.add_argument("--out", help="JSON file for the result (default runs/bench/loader.json)")
    args = ap.parse_args()
    args.sources = [tuple(int(v) for v in s.split("x")) for s in args.sources]
    torch.set_num_threads(2)
    out = {"torch_threads": torch.get_num_threads(), "results": []}  # the host: benchmarks.results
    with tempfile.TemporaryDirectory() as tmp:
        for src in args.sources:
            root = Path(tmp) / f"synth{src[0]}"
            generate(SynthConfig(out=str(root), scenes=3, seed=0, keyframes=24, width=src[0], height=src[1]))
            paths = prepare(str(root), "v1.0-synth", str(Path(tmp) / f"infos{src[0]}.pkl"), ("train",), log=lambda *_: None)
            infos, _ = load_infos(paths["train"])
            for name, size in SIZES.items():
                for workers in (0, 2):
                    sps = throughput(infos, size, workers)
                    out["results"].append({"source": f"{src[0]}x{src[1]}", "preset": name, "size": f"{size[0]}x{size[1]}",
                                           "workers": workers, "samples_per_s": round(sps, 2)})
                    print(json.dumps(out["results"][-1]), flush=True)
    print(json.dumps(out, indent=1))
    save(out, "loader", args.out)


if __name__ == "__main__":
    main()

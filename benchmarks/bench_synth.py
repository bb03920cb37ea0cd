"""Benchmark of the synthetic world; prints numbers, asserts nothing.

    python -m benchmarks.bench_synth [--out runs/bench/synth.json]   # all three measurements
    python -m benchmarks.bench_synth --summary DIR   # describe an existing dataset

1. Generation speed on this machine: 24 scenes x 40 keyframes, 6 cameras at 640x360, 2 workers.
2. Expert quality over 50 scenes (first attempt of each, no re-simulation): collision rate, off-road
   rate, route completion.
3. Size on disk per keyframe, and the VAD command distribution of the generated keyframes.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from benchmarks.results import save


def dir_size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def command_distribution(root: Path, version: str) -> dict[str, float]:
    """Share of keyframes per VAD command, recomputed through the devkit from the written ego poses."""
    from nuscenes.nuscenes import NuScenes

    from echop.data.infos import lidar_to_global, ego_future
    from echop.labels import COMMANDS

    nusc = NuScenes(version, str(root), verbose=False)
    counts = Counter()
    for sample in nusc.sample:
        _, mask, cmd = ego_future(nusc, sample, np.linalg.inv(lidar_to_global(nusc, sample)))
        if mask.sum() == 0:
            continue
        counts[COMMANDS[int(cmd.argmax())]] += 1
    total = sum(counts.values())
    return {c: round(counts[c] / total, 4) for c in COMMANDS} | {"keyframes": total}


def summary(root: Path) -> dict:
    meta = json.loads((root / "echop_synth.json").read_text())
    scenes = meta["scenes"]
    n_kf = len(scenes) * meta["config"]["keyframes"]
    return {
        "dataroot": str(root), "version": meta["version"], "scenes": len(scenes), "keyframes": n_kf,
        "families": dict(Counter(s["family"] for s in scenes)),
        "split": {k: len(v) for k, v in meta["split"].items()},
        "annotations": sum(s["annotations"] for s in scenes),
        "route_completion": round(float(np.mean([s["route_completion"] for s in scenes])), 3),
        "rejected_expert_attempts": sum(s["rejected_attempts"] for s in scenes),
        "commands": command_distribution(root, meta["version"]),
        "mb_per_keyframe": round(dir_size(root) / n_kf / 1e6, 3),
    }


def expert_quality(n_scenes: int = 50) -> dict:
    from echop.synth.scenarios import FAMILIES, build_world
    from echop.synth.simulate import simulate

    per_family = {f: [] for f in FAMILIES}
    for i in range(n_scenes):
        family = FAMILIES[i % len(FAMILIES)]
        seed = 10_000 + i
        log = simulate(build_world(family, seed), seed, 22.2)
        per_family[family].append((log.ego_crashed, log.offroad_steps, log.num_steps, log.route_completion))

    def agg(rows):
        r = np.array(rows, dtype=float)
        return {"scenes": len(r), "collision_rate": round(r[:, 0].mean(), 3),
                "offroad_scene_rate": round((r[:, 1] > 0).mean(), 3),
                "offroad_step_rate": round(r[:, 1].sum() / r[:, 2].sum(), 4),
                "route_completion": round(r[:, 3].mean(), 3)}

    out = {f: agg(rows) for f, rows in per_family.items()}
    out["all"] = agg([row for rows in per_family.values() for row in rows])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--summary", type=Path, help="only describe this existing dataset")
    ap.add_argument("--scenes", type=int, default=24)
    ap.add_argument("--keyframes", type=int, default=40)
    ap.add_argument("--expert-scenes", type=int, default=50)
    ap.add_argument("--out", help="JSON file for the result (default runs/bench/synth.json)")
    args = ap.parse_args()
    if args.summary:
        print(json.dumps(summary(args.summary), indent=1))
        return
    from echop.synth.generate import SynthConfig, generate

    results = {}  # the host: benchmarks.results
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "synth"
        t0 = time.time()
        generate(SynthConfig(out=str(root), scenes=args.scenes, seed=0, keyframes=args.keyframes, workers=2))
        seconds = time.time() - t0
        results["generation"] = {"scenes": args.scenes, "keyframes": args.scenes * args.keyframes,
                                 "images": args.scenes * args.keyframes * 6, "image_size": "640x360",
                                 "workers": 2, "seconds": round(seconds, 1),
                                 "keyframes_per_s": round(args.scenes * args.keyframes / seconds, 1)}
        results["dataset"] = summary(root)
    t0 = time.time()
    results["expert"] = expert_quality(args.expert_scenes)
    results["expert"]["seconds"] = round(time.time() - t0, 1)
    print(json.dumps(results, indent=1))
    save(results, "synth", args.out)


if __name__ == "__main__":
    main()

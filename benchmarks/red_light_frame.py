"""Two frames of an ``echop drive`` run's GIFs at a red light: the expert waiting at it, constant velocity running it.

    python -m benchmarks.red_light_frame --drive runs/drive_v3 --route intersection-lights-00 \
        --out docs/figures/red_light.png

The run must have recorded the route's GIF for both (``echop drive --gif <route>``). A GIF holds one frame per
0.5 s, frame k at t = 0.5 (k + 1) s; the light's state at that time comes from the route's own junction controls.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image

from echop.closed_loop.routes import load_route_set
from echop.closed_loop.sim import Episode
from echop.synth.signals import STOPPED

FRAME_S = 0.5


def _frames(path: Path) -> list[np.ndarray]:
    gif = Image.open(path)
    out = []
    for k in range(gif.n_frames):
        gif.seek(k)
        out.append(np.asarray(gif.convert("RGB")))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--drive", required=True, help="an echop drive --out folder")
    p.add_argument("--route", default="intersection-lights-00")
    p.add_argument("--routes", default="v3", help="the route set the run drove")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    route = next(r for r in load_route_set(args.routes)[1] if r.route_id == args.route)
    ep = Episode(route, (64, 32))
    controls = ep.world.controls
    mine = next(s for s in controls.signals if s.lane in ep.world.route)
    drive = Path(args.drive)
    rec = {}
    for name in ("expert", "constant_velocity"):
        for line in (drive / name / "records.jsonl").read_text().splitlines():
            r = json.loads(line)
            if r["route_id"] == args.route:
                rec[name] = r
    # the expert: the first frame at which it stands at the red light (its log is 10 Hz, one entry per tick)
    expert_log = json.loads((drive / "expert" / "metric_info" / f"{args.route}.json").read_text())
    picks = {}
    frames = {name: _frames(drive / name / f"{args.route}.gif") for name in rec}
    for k in range(len(frames["expert"])):
        t = FRAME_S * (k + 1)
        tick = int(round(t * 10))
        loc = np.asarray(expert_log[str(tick)]["location"][:2]) if str(tick) in expert_log else None
        prev = np.asarray(expert_log[str(tick - 1)]["location"][:2]) if str(tick - 1) in expert_log else None
        if loc is not None and prev is not None and controls.state(mine, t)[0] == "red" \
                and np.linalg.norm(loc - prev) / 0.1 < STOPPED:
            picks["expert"] = k
            break
    runs = rec["constant_velocity"]["infractions"]["red_light"]
    if not runs:
        raise SystemExit(f"constant velocity ran no red light on {args.route}")
    t_run = float(runs[0].split("t=")[1].split(" s")[0])
    picks["constant_velocity"] = min(int(round(t_run / FRAME_S)) - 1, len(frames["constant_velocity"]) - 1)
    if "expert" not in picks:
        raise SystemExit(f"the expert never stood at a red light on {args.route}")
    for name, k in picks.items():
        print(f"{name}: frame {k} (t = {FRAME_S * (k + 1):.1f} s), light {controls.state(mine, FRAME_S * (k + 1))[0]}")
    Image.fromarray(np.concatenate([frames[n][k] for n, k in picks.items()], axis=0)).save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

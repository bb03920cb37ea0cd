"""Does a planner drive back to its lane's centre? The open-loop and closed-loop scores cannot say: the expert's
data never leaves the centre line, and neither do the benchmark's starts.

    python -m benchmarks.recovery_test [--checkpoint NAME=PATH ...] [--routes v2] [--offset 1.0] [--seconds 8]

Each highway route of the set (straight multi-lane roads, so the only thing to correct is the offset) is driven
twice per planner from its usual start moved ``--offset`` metres to the left and to the right, heading unchanged
(``Episode(lateral_offset=...)``). Nothing in the ego status says where the lane is: only the cameras show it. Every
tick records the ego centre's signed distance from the centre of its nearest lane (> 0: left of it; highway-env's
lane geometry). The script prints, per planner and per starting side, the mean signed distance at 0, 2, 4, 6 and
8 s over the routes: the privileged expert drives back from both sides, constant velocity (blind) holds the
offset, and a planner with a bias drifts the same way from both. Writes ``<out>/recovery.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from echop.closed_loop.drive import DriveConfig, make_policy, planner_specs
from echop.closed_loop.routes import load_route_set
from echop.closed_loop.sim import SIM_HZ, Episode

MARKS = (0, 2, 4, 6, 8)  # [s]


def nearest_lane(ep: Episode):
    """The highway-env lane nearest to the ego (position and heading)."""
    return ep.road.network.get_lane(ep.road.network.get_closest_lane_index(ep.ego.position, ep.ego.heading))


def lane_distance(ep: Episode) -> float:
    """[m] from the ego centre to the centre line of its nearest lane, signed (> 0: left of it)."""
    return -float(nearest_lane(ep).local_coordinates(ep.ego.position)[1])  # highway-env's lateral axis points right


def drive_offset(policy, route, offset: float, seconds: float, render_size) -> list[float]:
    ep = Episode(route, render_size, lateral_offset=offset)
    policy.reset(ep)
    out = [lane_distance(ep)]
    for _ in range(int(seconds * SIM_HZ)):
        ep.step(policy.act(ep))
        out.append(lane_distance(ep))
        if ep.done:
            break
    return out


def summary(runs: dict[str, list[float]], seconds: float) -> dict[str, dict[int, float]]:
    """Mean signed distance [m] at each of ``MARKS`` up to ``seconds``, per starting side (run names end in
    +/-offset; a route that ended earlier counts with its last distance)."""
    out = {}
    for side, sign in (("left start", "+"), ("right start", "-")):
        ds = [d for name, d in runs.items() if name.split()[-1].startswith(sign)]
        out[side] = {t: float(np.mean([d[min(t * SIM_HZ, len(d) - 1)] for d in ds])) for t in MARKS if t <= seconds}
    return out


def main() -> None:
    import torch

    torch.set_num_threads(1)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH")
    ap.add_argument("--routes", default="v2")
    ap.add_argument("--offset", type=float, default=1.0, help="[m] to each side")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--max-routes", type=int, default=6, help="highway routes to drive (0: all)")
    ap.add_argument("--pid-frame", default="lidar", help="echop drive's --pid-frame")
    ap.add_argument("--out", default="runs/bench")
    args = ap.parse_args()
    cfg = DriveConfig(checkpoints=dict(c.split("=", 1) for c in args.checkpoint), pid_frame=args.pid_frame)
    routes = [r for r in load_route_set(args.routes)[1] if r.family == "highway"]
    routes = routes[: args.max_routes] if args.max_routes else routes
    results = {}
    with threadpool_limits(1):
        for spec in planner_specs(cfg):  # the expert, constant velocity, then the checkpoints
            policy = make_policy(spec, cfg)
            runs = {f"{r.route_id} {side:+.1f}": drive_offset(policy, r, side, args.seconds, cfg.render_size)
                    for r in routes for side in (args.offset, -args.offset)}
            results[spec["planner"]] = {"mean_distance": summary(runs, args.seconds), "runs": runs}
            print(f"{spec['planner']:>20}: " + " | ".join(
                f"{side} " + " ".join(f"{t} s {v:+.2f}" for t, v in at.items())
                for side, at in results[spec["planner"]]["mean_distance"].items()), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "recovery.json").write_text(json.dumps({"routes": [r.route_id for r in routes], "offset": args.offset,
                                                   "planners": results}, indent=1))


if __name__ == "__main__":
    main()

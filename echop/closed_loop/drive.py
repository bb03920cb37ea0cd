"""``echop drive``: the closed-loop benchmark on the synthetic world.

For every planner (the privileged expert, constant velocity + PID, and each checkpoint given) and every route
of the route set, drive the route (``sim.Episode`` + ``agents``), score it with Bench2Drive's definitions
(``metrics``) and append the record to ``<out>/<planner>/records.jsonl`` as soon as the route ends, with its
``metric_info.json``. A killed run continues route by route: finished records are kept and skipped, as long
as the settings (route set digest, checkpoint, planning rate, command mapping, image size) are the same.
Outputs: ``<out>/results.json`` (every planner's aggregate, per family and per ability) and
``<out>/results.md`` (the paper's closed-loop table layout), plus GIFs of the chosen routes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from ..errors import InputError
from ..labels import COMMANDS
from .agents import KEYFRAME_TICKS, ConstantVelocityPolicy, ExpertPolicy, ModelPolicy, WaypointPolicy
from .metrics import ABILITIES, aggregate, outside_share
from .route import COMMAND_MAPPINGS
from .routes import VERSION, digest, load_route_set
from .sim import Episode, RouteBuildError
from .video import frame, save_gif


@dataclass
class DriveConfig:
    routes: str = VERSION
    out: str = "runs/drive"
    checkpoints: dict[str, str] = field(default_factory=dict)  # planner name -> checkpoint or .safetensors
    references: tuple[str, ...] = ("expert", "constant velocity")
    plan_every: int = KEYFRAME_TICKS  # ticks between plans (5 = 2 Hz); 1 = every tick
    command: str = "horizon"
    render_size: tuple[int, int] = (640, 360)
    gif: tuple[str, ...] = ()  # route ids to record
    weights: str = "ema"
    max_routes: int = 0  # 0: all
    workers: int = 2  # processes driving routes in parallel (one torch thread each)
    restart_stale: bool = False  # results of other settings in --out: drive again (True) or refuse (False)
    # the PID's frame: the LiDAR's axes, as Bench2Drive's agents take them ("lidar"), or the vehicle's heading
    # ("vehicle"); the nuScenes LIDAR_TOP calibration is yawed 0.12 deg off the heading (closed_loop.md)
    pid_frame: str = "lidar"


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name.lower()).strip("_")


def file_sha(path: str) -> str:
    """The first 16 hex digits of the file's SHA-256."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


REFERENCES = ("expert", "constant velocity")
PID_FRAMES = ("lidar", "vehicle")


def planner_specs(cfg: DriveConfig) -> list[dict]:
    """What identifies each planner's results: the references, then every checkpoint (with its hash). The
    checkpoints are loaded here once, so that a bad one fails before anything is driven."""
    from ..checkpoint import load_model

    specs = []
    for ref in cfg.references:
        if ref not in REFERENCES:
            raise InputError(f"unknown reference policy {ref!r}; choose from {', '.join(REFERENCES)}")
        specs.append({"planner": ref})
    for name, path in cfg.checkpoints.items():
        if name in REFERENCES:
            raise InputError(f"--checkpoint {name}=...: {name!r} is a reference policy's name; choose another")
        if not Path(path).is_file():
            raise InputError(f"checkpoint {path} (planner {name!r}) does not exist")
        load_model(path, cfg.weights)
        specs.append({"planner": name, "checkpoint": str(path), "checkpoint_sha256": file_sha(path), "weights": cfg.weights})
    return specs


def make_policy(spec: dict, cfg: DriveConfig):
    if spec["planner"] == "expert":
        return ExpertPolicy()
    if spec["planner"] == "constant velocity":
        return ConstantVelocityPolicy(cfg.plan_every, cfg.command, cfg.pid_frame)
    from ..checkpoint import load_model

    model, mcfg = load_model(spec["checkpoint"], spec["weights"])
    return ModelPolicy(model, mcfg, spec["planner"], cfg.plan_every, cfg.command, cfg.pid_frame)


_WORKER: dict = {}


def _init_worker(spec: dict, cfg: DriveConfig) -> None:
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    threadpool_limits(1)  # numpy's BLAS too: its threads, oversubscribed, made each 4x4 inverse cost ms
    _WORKER["policy"], _WORKER["cfg"] = make_policy(spec, cfg), cfg


def _work(route) -> tuple:
    return run_route(_WORKER["policy"], route, _WORKER["cfg"], video=route.route_id in _WORKER["cfg"].gif)


def _results(spec: dict, cfg: DriveConfig, todo: list):
    """(route, run_route's result) as routes finish: in this process, or over ``cfg.workers`` processes
    (each route's result does not depend on which process drove it)."""
    if cfg.workers <= 1 or len(todo) <= 1:
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # as in a worker: the float sums, hence the numbers, do not depend on --workers
        try:
            policy = make_policy(spec, cfg)
            for route in todo:
                with threadpool_limits(1):
                    res = run_route(policy, route, cfg, video=route.route_id in cfg.gif)
                yield route, res
        finally:
            torch.set_num_threads(threads)
        return
    import multiprocessing as mp

    by_id = {r.route_id: r for r in todo}
    with mp.get_context("spawn").Pool(min(cfg.workers, len(todo)), _init_worker, (spec, cfg)) as pool:
        for res in pool.imap_unordered(_work, todo):
            yield by_id[res[0]["route_id"]], res


def validate(cfg: DriveConfig):
    if cfg.command not in COMMAND_MAPPINGS:
        raise InputError(f"--command must be one of {', '.join(COMMAND_MAPPINGS)} (got {cfg.command!r})")
    if cfg.plan_every < 1:
        raise InputError(f"--plan-every must be at least 1 tick (got {cfg.plan_every})")
    if min(cfg.render_size) < 16:
        raise InputError(f"--render-size must be at least 16x16 (got {cfg.render_size})")
    if cfg.pid_frame not in PID_FRAMES:
        raise InputError(f"--pid-frame must be one of {', '.join(PID_FRAMES)} (got {cfg.pid_frame!r})")
    if cfg.workers < 1:
        raise InputError(f"--workers counts processes, at least 1 (got {cfg.workers})")
    name, full = load_route_set(cfg.routes)
    if cfg.max_routes < 0:
        raise InputError(f"--max-routes counts routes (0: all); got {cfg.max_routes}")
    routes = full[: cfg.max_routes] if cfg.max_routes else full
    unknown = set(cfg.gif) - {r.route_id for r in routes}
    if unknown:
        raise InputError(f"--gif names route(s) not in the set: {', '.join(sorted(unknown))}")
    return name, digest(full), routes


def run_route(policy, route, cfg: DriveConfig, video: bool = False) -> tuple[dict, list[np.ndarray], dict]:
    """Drive one route; a failure while driving is recorded as this route's failure."""
    t0 = time.time()
    try:
        ep = Episode(route, cfg.render_size)
    except RouteBuildError as e:
        raise InputError(str(e)) from None
    frames, error = [], None
    try:
        policy.reset(ep)
        while not ep.done:
            action = policy.act(ep)
            ep.step(action)
            if video and ep.tick % KEYFRAME_TICKS == 0:
                plan = getattr(policy, "last_plan_lidar", None)
                cmd = COMMANDS[policy.command(ep)] if isinstance(policy, WaypointPolicy) else None
                frames.append(frame(ep, plan, f"{policy.name} | {route.route_id}", cmd))
    except Exception as e:  # noqa: BLE001 - recorded as the route's failure; the run goes on
        error = f"{type(e).__name__}: {e}"
        ep.status = "Failed - Simulation crashed"
    rec = ep.record()
    if error:
        rec["error"] = error
    rec["wall_s"] = time.time() - t0
    return rec, frames, {str(k): v for k, v in ep.metric_info.items()}


def _read_records(path: Path) -> dict[str, dict]:
    out = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                try:
                    r = json.loads(line)
                except ValueError:
                    continue  # a line cut by a kill: that route is driven again
                out[r["route_id"]] = r
    return out


def drive(cfg: DriveConfig, log=print) -> dict:
    from tqdm import tqdm

    set_name, set_digest, routes = validate(cfg)
    specs = planner_specs(cfg)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"route_set": set_name, "route_set_digest": set_digest, "plan_every": cfg.plan_every,
                "command": cfg.command, "render_size": list(cfg.render_size)}
    if cfg.pid_frame != "lidar":  # absent for the default, so that results driven before the option stay valid
        settings["pid_frame"] = cfg.pid_frame
    results = {"settings": {**settings, "routes": len(routes)}, "planners": {}}
    for ident in specs:
        name = ident["planner"]
        pdir = out / _slug(name)
        (pdir / "metric_info").mkdir(parents=True, exist_ok=True)
        meta = {**settings, **{k: v for k, v in ident.items() if k != "checkpoint"}}
        meta_path = pdir / "meta.json"
        if meta_path.exists() and json.loads(meta_path.read_text()) != meta:
            if not cfg.restart_stale:
                raise InputError(f"{pdir} holds results of other settings ({meta_path}); use another --out or delete it")
            log(f"[drive] {name}: {pdir} holds results of other settings (another checkpoint?): driving again")
            shutil.rmtree(pdir)
            (pdir / "metric_info").mkdir(parents=True)
        meta_path.write_text(json.dumps(meta, indent=1))
        rec_path = pdir / "records.jsonl"
        done = _read_records(rec_path)
        todo = [r for r in routes if r.route_id not in done]
        if done and todo:
            log(f"[drive] {name}: {len(done)} routes already driven, {len(todo)} to go")
        bar = tqdm(total=len(todo), desc=f"drive {name}", unit="route", dynamic_ncols=True)
        for route, (rec, frames, metric_info) in _results(ident, cfg, todo):
            bar.update(1)
            (pdir / "metric_info" / f"{route.route_id}.json").write_text(json.dumps(metric_info))
            with open(rec_path, "a") as f:
                f.write(json.dumps(rec) + "\n")
                f.flush()
                os.fsync(f.fileno())
            done[route.route_id] = rec
            if frames:
                save_gif(frames, pdir / f"{route.route_id}.gif")
            bar.set_postfix_str(f"{route.route_id} DS={rec['scores']['score_composed']:.0f} {rec['status']}")
        bar.close()
        records = [done[r.route_id] for r in routes]
        results["planners"][name] = {"ident": meta, **aggregate(records),
                                     "per_route": {r["route_id"]: {"family": r["family"], "outside_share": outside_share([r]),
                                                                   "driving_score": r["scores"]["score_composed"],
                                                                   "status": r["status"]} for r in records}}
    (out / "results.json").write_text(json.dumps(results, indent=1))
    table = markdown(results)
    (out / "results.md").write_text(table)
    log(table)
    return results


def _f(v, digits=2):
    return "–" if v is None else f"{v:.{digits}f}"


def _pct(share) -> str:
    return "–" if share is None else f"{100 * share:.1f}"


def markdown(results: dict) -> str:
    """The paper's closed-loop table (DS, SR, Efficiency, Comfort), the multi-ability table, per family, and the
    share of the distance driven outside the lanes per family and per route."""
    s = results["settings"]
    lines = [f"Closed loop on the synthetic world: route set `{s['route_set']}` ({s['routes']} routes, digest "
             f"{s['route_set_digest']}), planning every {s['plan_every']} ticks at 10 Hz, command `{s['command']}`.", "",
             "| Method | DS ↑ | SR (%) ↑ | Efficiency ↑ | Comfort ↑ | Comfort, rad/s ↑ | RC (%) | IP | collisions/km |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, m in results["planners"].items():
        per_km = m["infractions_per_km"]
        col = None if per_km.get("collisions_vehicle") is None else per_km["collisions_vehicle"] + per_km["collisions_layout"]
        lines.append(f"| {name} | {_f(m['driving_score'])} | {_f(m['success_rate'])} | {_f(m['efficiency'])} | "
                     f"{_f(m['comfort'])} | {_f(m['comfort_physical'])} | {_f(m['route_completion'], 1)} | "
                     f"{_f(m['infraction_penalty'], 3)} | {_f(col)} |")
    lines += ["", "Success rate (%) per ability (routes):", "", "| Method | " + " | ".join(a.replace("_", " ") for a in ABILITIES)
              + " | Mean |", "|---|" + "---|" * (len(ABILITIES) + 1)]
    for name, m in results["planners"].items():
        ab = m.get("abilities", {})
        cells = [f"{ab[a]['success_rate']:.1f} ({ab[a]['routes']})" if a in ab else "n/a" for a in ABILITIES]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {_f(m.get('abilities_mean'), 1)} |")
    families = sorted({f for m in results["planners"].values() for f in m.get("per_family", {})})
    if families:
        lines += ["", "Driving score / success rate per family:", "", "| Method | " + " | ".join(families) + " |",
                  "|---|" + "---|" * len(families)]
        for name, m in results["planners"].items():
            pf = m.get("per_family", {})
            lines.append(f"| {name} | " + " | ".join(f"{_f(pf[f]['driving_score'], 1)} / {_f(pf[f]['success_rate'], 0)}"
                                                    if f in pf else "–" for f in families) + " |")
    lines += ["", "Share of the driven distance outside the lanes (%; the ego's centre off the route's lanes and junction "
              "connectors), over all routes and per family:", "",
              "| Method | all | " + " | ".join(families) + " |", "|---|---|" + "---|" * len(families)]
    for name, m in results["planners"].items():
        pf = m.get("per_family", {})
        lines.append(f"| {name} | {_pct(m.get('outside_share'))} | "
                     + " | ".join(_pct(pf[f].get("outside_share")) if f in pf else "–" for f in families) + " |")
    route_ids = list(next(iter(results["planners"].values())).get("per_route", {})) if results["planners"] else []
    if route_ids:
        names = list(results["planners"])
        lines += ["", "Per route: the share of the driven distance outside the lanes (%) / DS:", "",
                  "| Route | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for rid in route_ids:
            cells = []
            for name in names:
                r = results["planners"][name].get("per_route", {}).get(rid)
                cells.append("–" if r is None else f"{_pct(r['outside_share'])} / {r['driving_score']:.0f}")
            lines.append(f"| {rid} | " + " | ".join(cells) + " |")
    controls = list(dict.fromkeys(c for m in results["planners"].values() for c in m.get("per_control", {})))
    if controls:
        lines += ["", "Junction controls: routes, DS / SR, and the red lights run and stop signs passed without a stop "
                  "(Bench2Drive's red_light and stop_infraction, counted once per light or sign):", "",
                  "| Method | " + " | ".join(controls) + " | red lights run | stop signs run |",
                  "|---|" + "---|" * (len(controls) + 2)]
        for name, m in results["planners"].items():
            pc = m.get("per_control", {})
            cells = [f"{_f(pc[c]['driving_score'], 1)} / {_f(pc[c]['success_rate'], 0)} ({pc[c]['routes']})" if c in pc
                     else "–" for c in controls]
            lines.append(f"| {name} | " + " | ".join(cells) + f" | {sum(v['red_light'] for v in pc.values())} | "
                         f"{sum(v['stop_infraction'] for v in pc.values())} |")
    else:
        lines += ["", "Traffic_Signs has no routes in this set: none of its junctions has lights or signs (`v3` has them)."]
    lines += ["", "Numbers are not comparable with Bench2Drive's (flat-shaded renders, highway-env traffic)."]
    return "\n".join(lines) + "\n"


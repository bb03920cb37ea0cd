"""``echop dagger``: closed-loop data aggregation (DAgger, Ross et al. 2011) on the synthetic world.

The expert's data never leaves the lane centre, so a learner's small errors take it to states that no training
sample shows. DAgger drives the learner, records the states it reaches, and labels each with what the privileged
expert would do from there. Here, for every training scene of an ``echop synth`` dataset:

1. the scene's world is built again (the same family, seed and traffic) and the learner (an echop checkpoint)
   drives it through the PID, exactly as ``echop drive`` drives a route (``agents.ModelPolicy``);
2. each 0.5 s, with probability ``beta`` the expert drives instead (the DAgger mixture), and it also takes over
   whenever the ego is more than ``takeover_m`` off the route's centre line, until it is back within
   ``TAKEOVER_BACK_M`` (a safety driver, so that the states stay on the road);
3. at every keyframe the whole world (traffic included) is copied, and the expert drives the copy on for 3 s
   from the state the learner reached (``expert_branch``): the label of that keyframe;
4. the drive is written as a nuScenes scene by ``echop synth``'s own writer (the cameras rendered at the
   dataset's size, the LiDAR, the annotations, the CAN bus), and each keyframe's expert future goes to
   ``echop_synth.json`` (``expert_futures``), where ``echop prepare`` takes it as the label in place of the
   logged drive (``infos.SceneLabels``).

The result is a dataset of its own (all scenes in ``train``), which is trained together with the original one
(``train_infos=a.pkl,b.pkl``). Frames: ``world`` is highway-env's, positions in the record are ``global``.
"""

from __future__ import annotations

import copy
import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..synth.generate import SynthConfig, place, scene_duration, write_dataset
from ..synth.signals import regulate
from ..synth.simulate import SIM_HZ, AgentRecorder, SceneLog, clamp_speeds, observe_yaw_rates, off_road, remove_wrecks
from ..synth.writer import KEYFRAME_DT, WARMUP, SceneJob, SceneRecords, write_scene
from .agents import KEYFRAME_TICKS, ExpertPolicy
from .drive import PID_FRAMES
from .routes import Route
from .sim import TICK, Episode

TAKEOVER_BACK_M = 0.3  # [m] the safety driver hands back once the ego is this close to the route's centre line
HORIZON_TICKS = 6 * KEYFRAME_TICKS  # the label's 3 s
BRANCH_RADIUS_M = 60.0  # [m] the traffic copied into a label's branch: what can reach the ego within 3 s


class DaggerError(InputError):
    """A bad argument to ``echop dagger``; the message says what to change."""


@dataclass(frozen=True)
class DaggerConfig:
    checkpoint: str  # the learner
    data: str  # an echop synth dataroot: its training scenes are driven again
    out: str  # the new dataroot
    beta: float = 0.0  # probability that the expert drives each 0.5 s (DAgger's mixture; 0: the learner drives)
    takeover_m: float = 1.5  # [m] off the route's centre line beyond which the expert takes over
    pid_frame: str = "vehicle"
    weights: str = "ema"
    seed: int = 0
    # the scenes are named scene-<first_scene> on: datasets trained together need names (hence tokens) of their own
    first_scene: int = 9000
    max_scenes: int = 0  # only the first N training scenes (0: all)
    workers: int = 2
    overwrite: bool = False


@dataclass
class DaggerJob(SceneJob):
    """A scene of the base dataset to drive again: its simulation seed, its name there and the run's settings."""

    sim_seed: int = 0
    of: str = ""  # the base scene's name
    dagger: DaggerConfig | None = None


def base_scenes(data: str) -> tuple[dict, list[dict]]:
    """The base dataset's generator record and its training scenes that are not recovery twins."""
    path = Path(data) / "echop_synth.json"
    if not path.is_file():
        raise DaggerError(f"--data {data}: no echop_synth.json; DAgger drives the scenes of a dataset made by echop synth")
    try:
        record = json.loads(path.read_text())
        train = set(record["split"]["train"])
        scenes = [s for s in record["scenes"] if s["name"] in train and not s.get("twin_of") and "dagger_of" not in s]
        missing = [k for k in ("width", "height", "keyframes") if k not in record["config"]]  # what the drives copy
        if missing or "version" not in record:
            raise KeyError(", ".join(missing) or "version")
    except (ValueError, KeyError, TypeError) as e:
        raise DaggerError(f"{path}: not the generator's record of this dataset ({type(e).__name__}: {e})") from None
    if not scenes:
        raise DaggerError(f"{path}: the dataset has no training scenes to drive")
    return record, scenes


def scenes_to_drive(cfg: DaggerConfig) -> tuple[dict, list[dict]]:
    """The base dataset's record and the training scenes this run drives (``max_scenes`` of them)."""
    record, scenes = base_scenes(cfg.data)
    return record, scenes[: cfg.max_scenes or None]


def validate(cfg: DaggerConfig) -> None:
    if not 0.0 <= cfg.beta <= 1.0:
        raise DaggerError(f"--beta must be between 0 and 1 (got {cfg.beta})")
    if not cfg.takeover_m > TAKEOVER_BACK_M:
        raise DaggerError(f"--takeover-m must be above {TAKEOVER_BACK_M} m (got {cfg.takeover_m})")
    if cfg.pid_frame not in PID_FRAMES:
        raise DaggerError(f"--pid-frame must be one of {', '.join(PID_FRAMES)} (got {cfg.pid_frame!r})")
    if not 1000 <= cfg.first_scene <= 9999:
        raise DaggerError(f"--first-scene must be between 1000 and 9999 (got {cfg.first_scene})")
    if cfg.max_scenes < 0:
        raise DaggerError(f"--max-scenes must be 0 (all) or more (got {cfg.max_scenes})")
    if cfg.workers < 1:
        raise DaggerError(f"--workers must be at least 1 (got {cfg.workers})")
    if not Path(cfg.checkpoint).is_file():
        raise DaggerError(f"checkpoint {cfg.checkpoint} does not exist")
    from ..checkpoint import load_model

    load_model(cfg.checkpoint, cfg.weights)  # a bad checkpoint fails before anything is driven


def dagger(cfg: DaggerConfig, progress=None) -> dict:
    """Drive the learner on the base dataset's training scenes and write the labelled drives as a dataset."""
    validate(cfg)
    record, scenes = scenes_to_drive(cfg)
    if cfg.first_scene + len(scenes) > 10000:
        raise DaggerError(f"--first-scene {cfg.first_scene}: {len(scenes)} scenes would pass scene-9999; choose a lower one")
    base = record["config"]
    synth = SynthConfig(out=cfg.out, scenes=len(scenes), seed=cfg.seed, keyframes=int(base["keyframes"]),
                        width=int(base["width"]), height=int(base["height"]), version=record["version"],
                        traffic=float(base.get("traffic", 1.0)), workers=cfg.workers, overwrite=cfg.overwrite)

    run = replace(cfg, checkpoint=str(Path(cfg.checkpoint).resolve()))  # for the worker processes

    def jobs(root: str) -> list[DaggerJob]:
        return [DaggerJob(i, f"scene-{cfg.first_scene + i:04d}", s["family"], int(s["seed"]) // 1000, root, synth.width,
                          synth.height, synth.keyframes, synth.traffic, control=s.get("signals", {}).get("control", "priority"),
                          sim_seed=int(s["seed"]), of=s["name"], dagger=run)
                for i, s in enumerate(scenes)]

    return write_dataset(synth, jobs, run_scene, lambda i: False, progress, record={"dagger": settings(cfg)})


def settings(cfg: DaggerConfig) -> dict:
    """What ``echop_synth.json`` records of the run (``stages.ensure_dagger`` compares it): the settings that change
    the data, the base dataset's path and the learner checkpoint's hash."""
    from .drive import file_sha

    own = {k: v for k, v in asdict(cfg).items() if k not in ("out", "workers", "overwrite")}
    return own | {"data": str(Path(cfg.data).resolve()), "checkpoint": str(Path(cfg.checkpoint).resolve()),
                  "checkpoint_sha256": file_sha(cfg.checkpoint)}


_POLICY: dict = {}


def _learner(cfg: DaggerConfig):
    """The learner's policy, loaded once per process."""
    key = (cfg.checkpoint, cfg.weights, cfg.pid_frame)
    if key not in _POLICY:
        from ..checkpoint import load_model
        from .agents import ModelPolicy

        model, mcfg = load_model(cfg.checkpoint, cfg.weights)
        _POLICY.clear()
        _POLICY[key] = ModelPolicy(model, mcfg, "learner", pid_frame=cfg.pid_frame)
    return _POLICY[key]


def run_scene(job: DaggerJob) -> SceneRecords:
    """Drive and write one scene, on one torch, BLAS and OpenCV thread (as ``echop drive``'s workers: the
    plans, hence the data, do not depend on ``--workers``); the caller's thread settings are restored."""
    import cv2
    import torch
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(1)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(1):
            log, counts = drive_scene(job, _learner(job.dagger))
    finally:
        torch.set_num_threads(threads)
    records = write_scene(place(job, log.variant), log)
    records.stats.update(dagger_of=job.of, dagger=counts)
    return records


def drive_scene(job: DaggerJob, learner) -> tuple[SceneLog, dict]:
    """The learner's drive of the job's world (``SceneLog``, with the expert's future at every keyframe) and
    how many ticks each driver had."""
    route = Route(job.of, job.family, job.sim_seed, job.traffic, max_length=1e6, blocked_s=1e9, deviation_m=1e9,
                  control=job.control)
    ep = Episode(route, render_size=(job.width, job.height))
    learner.reset(ep)
    expert = ExpertPolicy()
    expert.reset(ep)
    cfg = job.dagger
    rng = np.random.default_rng([cfg.seed, job.index, 13])
    n_steps = int(round(scene_duration(job.num_keyframes) * SIM_HZ)) + 1
    key_ticks = {int(round((WARMUP + k * KEYFRAME_DT) * SIM_HZ)): k for k in range(job.num_keyframes)}
    recorder, futures, actions = AgentRecorder(), {}, []
    counts = {"learner_ticks": 0, "expert_ticks": 0, "takeovers": 0}
    mixed, safety, offroad = False, False, 0
    for tick in range(n_steps):
        recorder.record(ep.road, ep.ego, tick)
        if tick in key_ticks:
            futures[key_ticks[tick]] = expert_branch(ep, expert)
        if tick == n_steps - 1:
            break
        expert_action = expert.act(ep)  # every tick, so that the expert's own state follows the drive
        learner_action = learner.act(ep)
        if tick % KEYFRAME_TICKS == 0:
            mixed = bool(rng.random() < cfg.beta)
        off = abs(ep.route_offset())
        if not safety and off > cfg.takeover_m:
            safety, counts["takeovers"] = True, counts["takeovers"] + 1
        elif safety and off < TAKEOVER_BACK_M:
            safety = False
        expert_drives = mixed or safety
        action = expert_action if expert_drives else learner_action
        counts["expert_ticks" if expert_drives else "learner_ticks"] += 1
        actions.append(action)
        ep.step(action)
        offroad += off_road(ep.ego, ep.drivable, ep.drivable_area)
    counts["collisions"] = len(ep.collisions.events)
    actions.append(actions[-1])
    lg = ep.log
    log = SceneLog(ep.world.family, ep.world.variant, job.sim_seed, TICK, np.array(lg["pos"]), np.unwrap(lg["heading"]),
                   np.array(lg["speed"]), np.array([a["acceleration"] for a in actions]),
                   np.array([a["steering"] for a in actions]), recorder.agents, ep.rc.index, ep.world.goal_distance,
                   False, offroad, ep.geometry, expert_futures=futures, controls=ep.world.controls)
    return log, counts


def expert_branch(ep: Episode, expert: ExpertPolicy) -> np.ndarray:
    """[6, 3] where the expert would drive from now: a copy of the world (its traffic included) stepped for
    3 s with the expert in control, as ``Episode.step`` steps it; box centre (world) and heading each 0.5 s.
    The road network, the geometry and the paths are shared, not copied (nothing changes them); of the traffic,
    the vehicles within ``BRANCH_RADIUS_M`` are copied, and no new ones spawn."""
    shared = [ep.road.network, ep.geometry, ep.path, expert.expert.path, getattr(expert.expert, "old_path", None)]
    everyone = ep.road.vehicles
    ep.road.vehicles = [v for v in everyone if np.linalg.norm(v.position - ep.ego.position) < BRANCH_RADIUS_M]
    try:
        road, exp = copy.deepcopy((ep.road, expert.expert), {id(x): x for x in shared if x is not None})
    finally:
        ep.road.vehicles = everyone
    ego, wrecks, out = exp.ego, {}, []
    for i in range(HORIZON_TICKS):
        t = ep.t + i * TICK
        action = exp.act(t)
        remove_wrecks(road, wrecks, t)
        observe_yaw_rates(road, TICK)
        road.act()
        regulate(road, t, ego)
        ego.act({"acceleration": float(action["acceleration"]), "steering": float(action["steering"])})
        road.step(TICK)
        clamp_speeds(road)
        ego.crashed = False
        if (i + 1) % KEYFRAME_TICKS == 0:
            out.append((*ego.position, ego.heading))
    return np.array(out)


def summary_line(summary: dict) -> str:
    stats = [s["dagger"] for s in summary["scenes"]]
    total = {k: sum(s[k] for s in stats) for k in stats[0]}
    share = total["learner_ticks"] / max(1, total["learner_ticks"] + total["expert_ticks"])
    return (f"{len(stats)} scenes driven again: the learner drove {100 * share:.0f} % of the ticks, "
            f"{total['takeovers']} takeovers, {total['collisions']} collisions")


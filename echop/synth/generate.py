"""``echop synth``: generate a whole nuScenes-format dataset from the synthetic world.

Output (``<out>`` is the dataroot): ``<version>/*.json`` (13 tables), ``samples/CAM_*/*.jpg``,
``samples/LIDAR_TOP/*.pcd.bin``, ``maps/<hash>.png`` + ``maps/expansion/<location>.json``,
``can_bus/scene-NNNN_*.json`` and ``echop_synth.json`` (generator settings, per-scene statistics and the
train/val split). Everything is written into a temporary sibling directory and moved into place only
when complete, so a failed or interrupted run never leaves a half dataset, and an existing ``<out>``
is replaced only with ``--overwrite``.

Determinism: each scene's randomness comes from ``(seed, scene index)`` alone, tokens are hashes of
names, and scenes are assembled in index order, so the same arguments give byte-identical tables and
images whatever the number of worker processes.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import re
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import InputError
from .mapexport import layout, map_records, write_maps
from .scenarios import FAMILIES, LOCATIONS, build_world
from .simulate import disturbance_schedule, simulate
from .writer import CHANNELS, KEYFRAME_DT, WARMUP, SceneJob, SceneRecords, static_tables, write_scene

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log", "scene",
          "sample", "sample_data", "sample_annotation", "map")
CAN_BUS_BLACKLIST = set(range(161, 169)) | set(range(170, 177)) | set(range(309, 315))
SYNTH_FORMAT = 2  # bump when what a dataset holds changes (2: steeranglefeedback > 0 for left turns)
MAX_ATTEMPTS = 8  # re-simulations allowed per scene when the expert crashes
SCENE_TAIL = 1.2  # [s] simulated after the last keyframe (camera offsets, CAN bus)


class SynthError(InputError):
    """A bad argument to ``echop synth``; the message says what to change."""


@dataclass(frozen=True)
class SynthConfig:
    out: str
    scenes: int
    seed: int = 0
    keyframes: int = 40  # 20 s at 2 Hz
    width: int = 640
    height: int = 360
    families: tuple[str, ...] = FAMILIES
    version: str = "v1.0-synth"
    val_every: int = 5  # every val_every-th scene goes to val
    traffic: float = 1.0  # traffic density multiplier (vehicle counts and spawn rates of every family)
    # recovery data: each training scene gets a twin (the same world and seed) whose expert is disturbed about
    # every recovery_every seconds [s]; the twins are extra training scenes (0: none)
    recovery_every: float = 0.0
    # the share of intersection scenes with traffic lights or stop signs (half each, ``signals``); 0 keeps
    # every intersection under highway-env's priority rules, as datasets made before the signals were
    signals: float = 0.0
    workers: int = 2
    overwrite: bool = False


def total_scenes(cfg: SynthConfig) -> int:
    """The scenes ``cfg`` writes: its ``scenes`` and, with recovery data, a twin of each training scene."""
    return len(scene_jobs(cfg, ""))


def scene_names(n: int) -> list[str]:
    """``scene-0001`` ... skipping the numbers the CAN-bus API refuses."""
    names, i = [], 1
    while len(names) < n:
        if i not in CAN_BUS_BLACKLIST:
            names.append(f"scene-{i:04d}")
        i += 1
    return names


def validate(cfg: SynthConfig) -> Path:
    """Check every argument before anything is written; return the resolved output path."""
    if cfg.scenes < 1:
        raise SynthError(f"--scenes must be at least 1 (got {cfg.scenes})")
    if cfg.keyframes < 2:
        raise SynthError(f"--keyframes must be at least 2 (got {cfg.keyframes})")
    if not 0.1 <= cfg.traffic <= 5:
        raise SynthError(f"--traffic must be between 0.1 and 5 (got {cfg.traffic})")
    if cfg.recovery_every != 0 and not 3 <= cfg.recovery_every <= 60:
        raise SynthError(f"--recovery-every must be 0 (no disturbances) or between 3 and 60 s (got {cfg.recovery_every})")
    if not 0 <= cfg.signals <= 1:
        raise SynthError(f"--signals must be a share between 0 and 1 (got {cfg.signals})")
    if cfg.width < 16 or cfg.height < 16:
        raise SynthError(f"--image-size must be at least 16x16 (got {cfg.width}x{cfg.height})")
    unknown = [f for f in cfg.families if f not in FAMILIES]
    if unknown or not cfg.families:
        raise SynthError(f"unknown scenario family {', '.join(unknown) or '(none given)'}; "
                         f"choose from {', '.join(FAMILIES)}")
    if not re.fullmatch(r"v1\.0-[A-Za-z0-9_-]+", cfg.version):
        raise SynthError(f"--version must look like 'v1.0-<name>' (got {cfg.version!r})")
    out = Path(cfg.out).resolve()
    if out.exists() and not out.is_dir():
        raise SynthError(f"--out {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not cfg.overwrite:
        raise SynthError(f"--out {out} is not empty; pass --overwrite to replace it, or choose another directory")
    parent = out.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise SynthError(f"--out {out}: {parent} is a file, not a directory")
    try:  # the real test (as root, os.access says yes to everything)
        fd, probe = tempfile.mkstemp(prefix=".echop-probe-", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise SynthError(f"--out {out}: cannot write in {parent} ({e.strerror}); choose a writable location") from None
    return out


def family_plan(cfg: SynthConfig) -> list[str]:
    """The family of every scene: a seeded shuffle of a balanced cycle over the requested families."""
    rng = np.random.default_rng([cfg.seed, 1])
    reps = -(-cfg.scenes // len(cfg.families))
    plan = [f for _ in range(reps) for f in rng.permutation(list(cfg.families))]
    return plan[: cfg.scenes]


def scene_duration(num_keyframes: int) -> float:
    """[s] simulated for a scene of ``num_keyframes``: the warm-up, the keyframes and the tail."""
    return WARMUP + (num_keyframes - 1) * KEYFRAME_DT + SCENE_TAIL


def place(job: SceneJob, variant: str) -> SceneJob:
    """The job with the map tile and location of its world's variant (``mapexport.layout``)."""
    placed, _ = layout()
    job.tile, job.location = placed[variant].tile, placed[variant].location
    return job


def _run_scene(job: SceneJob) -> SceneRecords:
    import cv2

    cv2.setNumThreads(1)
    duration = scene_duration(job.num_keyframes)
    rejected = []
    for attempt in range(MAX_ATTEMPTS):
        sub_seed = job.seed * 1000 + attempt
        world = build_world(job.family, sub_seed, job.traffic, job.control)
        disturbances = disturbance_schedule(np.random.default_rng([sub_seed, 11]), duration, job.recovery_every)
        log = simulate(world, sub_seed, duration, tuple(disturbances))
        if not log.ego_crashed:
            break
        rejected.append(sub_seed)
    else:
        raise RuntimeError(f"{job.name}: the expert crashed in {MAX_ATTEMPTS} attempts ({job.family}); try another --seed")
    records = write_scene(place(job, log.variant), log)
    records.stats["rejected_attempts"] = len(rejected)
    return records


def generate(cfg: SynthConfig, progress=None) -> dict:
    """Write the dataset described by ``cfg``; returns the summary stored in ``echop_synth.json``."""
    return write_dataset(cfg, lambda root: scene_jobs(cfg, root), _run_scene, lambda i: _is_val(i, cfg), progress)


def write_dataset(cfg: SynthConfig, make_jobs, run_scene, is_val, progress=None, record: dict | None = None) -> dict:
    """Write a dataset of the scenes ``make_jobs(root)`` lists, each simulated and written by ``run_scene(job)``
    (a module-level function, for the worker processes); scene ``i < cfg.scenes`` is a val scene where
    ``is_val(i)``. ``record`` is added to ``echop_synth.json``. Returns the summary stored there."""
    out = validate(cfg)
    t_start = time.time()
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        for sub in [cfg.version, "maps", "can_bus", *(f"samples/{ch}" for ch in CHANNELS)]:
            (tmp / sub).mkdir(parents=True, exist_ok=True)
        write_maps(tmp)
        jobs = make_jobs(str(tmp))
        tables = {k: list(v) for k, v in static_tables().items()}
        for k in TABLES:
            tables.setdefault(k, [])
        stats = []
        if cfg.workers > 1 and len(jobs) > 1:
            # spawn, not fork: the caller may already run torch's OpenMP threads (echop demo, the tests),
            # whose locks a forked child can inherit held, and then hang.
            with mp.get_context("spawn").Pool(min(cfg.workers, len(jobs))) as pool:
                results = pool.imap(run_scene, jobs)
                for rec in results:
                    _merge(tables, rec, stats, progress)
        else:
            for job in jobs:
                _merge(tables, run_scene(job), stats, progress)
        logs_by_loc: dict[str, list[str]] = {}
        for log in tables["log"]:
            logs_by_loc.setdefault(log["location"], []).append(log["token"])
        tables["map"] = map_records(logs_by_loc)
        for name in TABLES:
            with open(tmp / cfg.version / f"{name}.json", "w") as f:
                json.dump(tables[name], f, indent=0, separators=(",", ":"))
        val = [s["name"] for i, s in enumerate(stats[: cfg.scenes]) if is_val(i)]
        summary = {"generator": "echop.synth", "format": SYNTH_FORMAT, "echop_version": __version__, "config": asdict(cfg) | {"out": None},
                   "version": cfg.version, "locations": dict(LOCATIONS),
                   "split": {"train": [s["name"] for s in stats if s["name"] not in val], "val": val},
                   "scenes": stats, **(record or {})}
        with open(tmp / "echop_synth.json", "w") as f:
            json.dump(summary, f, indent=1)
        _replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary["seconds"] = round(time.time() - t_start, 2)
    return summary


def scene_jobs(cfg: SynthConfig, root: str) -> list[SceneJob]:
    """The ``cfg.scenes`` scenes, then with recovery data a disturbed twin of each training scene: the same
    family and seed, so the same world until the first disturbance (``SceneJob.twin_of``)."""
    families = family_plan(cfg)
    train = [i for i in range(cfg.scenes) if not _is_val(i, cfg)] if cfg.recovery_every > 0 else []
    names = scene_names(cfg.scenes + len(train))
    seeds = [int(np.random.default_rng([cfg.seed, 2, i]).integers(1 << 30)) for i in range(cfg.scenes)]
    controls = control_plan(cfg, families)
    jobs = [SceneJob(i, names[i], families[i], seeds[i], root, cfg.width, cfg.height, cfg.keyframes, cfg.traffic,
                     control=controls[i]) for i in range(cfg.scenes)]
    return jobs + [SceneJob(cfg.scenes + j, names[cfg.scenes + j], families[i], seeds[i], root, cfg.width, cfg.height,
                            cfg.keyframes, cfg.traffic, recovery_every=cfg.recovery_every, twin_of=names[i],
                            control=controls[i])
                   for j, i in enumerate(train)]


def control_plan(cfg: SynthConfig, families: list[str]) -> list[str]:
    """Each scene's junction control: of the intersection scenes, a seeded share ``cfg.signals`` gets lights
    or stop signs (alternately, in a seeded order); the rest, and every other family, keep the priority rules.
    Its own random stream: the family plan and the scene seeds do not depend on it."""
    junctions = [i for i, f in enumerate(families) if f == "intersection"]
    rng = np.random.default_rng([cfg.seed, 3])
    chosen = sorted(rng.permutation(junctions)[: round(cfg.signals * len(junctions))].tolist()) if junctions else []
    out = ["priority"] * len(families)
    for k, i in enumerate(chosen):
        out[i] = ("lights", "stop")[k % 2]
    return out


def _is_val(i: int, cfg: SynthConfig) -> bool:
    if cfg.scenes == 1:
        return False
    return i % cfg.val_every == cfg.val_every - 1 or (cfg.scenes < cfg.val_every and i == cfg.scenes - 1)


def _merge(tables: dict, rec: SceneRecords, stats: list, progress) -> None:
    for k, rows in rec.tables.items():
        tables[k].extend(rows)
    stats.append(rec.stats)
    if progress is not None:
        progress(rec.stats)


def _replace(tmp: Path, out: Path) -> None:
    """Move the finished dataset into place; an old one is removed only after the move succeeded."""
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old)

"""Turn one simulated scene into nuScenes records, sensor files and CAN-bus messages.

Timing (spec nuscenes_format.md section 2.3): keyframes at 2 Hz; the LIDAR_TOP keyframe defines the
sample timestamp, each camera fires a few ms later with its own ``ego_pose``; annotations are at the
sample time, in the ``global`` frame. No sweeps are written (keyframes only); every per-channel
``sample_data`` chain is still doubly linked. CAN bus: ``pose`` at 50 Hz and ``steeranglefeedback`` at
100 Hz from 1 s before the first to 1 s after the last sample, plus ``route`` and ``meta``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..data.infos import pose_message, steer_feedback, yaw_rotation
from . import lidar, signals
from .frames import CAMERA_CHANNELS, CAMERA_TIME_OFFSETS, LIDAR_CHANNEL, Tile, ego_pose_from_center, make_rig, \
    pose_matrix
from .render import BoxState, CameraRenderer, make_style
from .simulate import SceneLog

KEYFRAME_DT = 0.5  # [s]
WARMUP = 1.5  # [s] simulated before the first keyframe
ANNOTATION_RANGE = 60.0  # [m] NPCs closer than this to the ego are annotated
BASE_TIME_US = 1533110400_000000  # 2018-08-01 08:00 UTC
VISIBILITY_BINS = ((0.4, "1"), (0.6, "2"), (0.8, "3"), (1.01, "4"))  # upper bound -> visibility token
CATEGORIES = (  # nuScenes-lidarseg order: position == index (spec nuscenes_format.md section 1.5)
    "noise", "animal", "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility", "human.pedestrian.police_officer", "human.pedestrian.stroller",
    "human.pedestrian.wheelchair", "movable_object.barrier", "movable_object.debris",
    "movable_object.pushable_pullable", "movable_object.trafficcone", "static_object.bicycle_rack", "vehicle.bicycle",
    "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.car", "vehicle.construction", "vehicle.emergency.ambulance",
    "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer", "vehicle.truck", "flat.driveable_surface",
    "flat.other", "flat.sidewalk", "flat.terrain", "static.manmade", "static.other", "static.vegetation", "vehicle.ego")
ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving")
VISIBILITY = (("1", "v0-40", "visibility of whole object is between 0 and 40%"),
              ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
              ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
              ("4", "v80-100", "visibility of whole object is between 80 and 100%"))
CHANNELS = (*CAMERA_CHANNELS, LIDAR_CHANNEL)


def token(*parts) -> str:
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def static_tables() -> dict[str, list[dict]]:
    """category, attribute, visibility and sensor tables (identical in every synthetic dataset)."""
    return {
        "category": [{"token": token("category", n), "name": n, "description": n, "index": i}
                     for i, n in enumerate(CATEGORIES)],
        "attribute": [{"token": token("attribute", n), "name": n, "description": n} for n in ATTRIBUTES],
        "visibility": [{"token": t, "level": lvl, "description": d} for t, lvl, d in VISIBILITY],
        "sensor": [{"token": token("sensor", ch), "channel": ch, "modality": "lidar" if ch == LIDAR_CHANNEL else "camera"}
                   for ch in CHANNELS],
    }


@dataclass
class SceneJob:
    index: int
    name: str
    family: str
    seed: int
    root: str  # dataroot being written
    width: int
    height: int
    num_keyframes: int
    traffic: float = 1.0
    recovery_every: float = 0.0  # [s] between recovery-data disturbances (0: none; simulate.Disturbance)
    twin_of: str = ""  # recovery data: the undisturbed scene of the same world and seed
    control: str = "priority"  # an intersection's lights or stop signs (``signals.CONTROLS``)
    location: str = ""
    tile: Tile | None = None


@dataclass
class SceneRecords:
    """Table rows of one scene, plus what the generator reports about it."""

    tables: dict[str, list[dict]] = field(default_factory=dict)
    stats: dict = field(default_factory=dict)


def write_scene(job: SceneJob, log: SceneLog) -> SceneRecords:
    """Render, scan and write the sensor files of one scene; return its table records."""
    rng = np.random.default_rng([job.seed, 7])
    tile = job.tile
    rig = make_rig(job.width, job.height, rng, jitter_deg=0.4, jitter_m=0.01)
    renderer = CameraRenderer(log.geometry, tile.to_global, rig, make_style(rng), log.controls)
    directions = lidar.ray_directions()
    root = Path(job.root)
    t0_us = BASE_TIME_US + job.index * 3_600_000_000
    stamp = np.datetime64(t0_us, "us").astype(object)
    logfile = f"n015-{stamp:%Y-%m-%d-%H-%M-%S}+0800"
    log_tok, scene_tok = token(job.name, "log"), token(job.name, "scene")
    tables = {k: [] for k in ("log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "instance",
                              "sample_annotation")}
    tables["log"].append({"token": log_tok, "logfile": logfile, "vehicle": "n015", "date_captured": f"{stamp:%Y-%m-%d}",
                          "location": job.location})
    cs_tok = {ch: token(job.name, "calibrated_sensor", ch) for ch in CHANNELS}
    for ch in CHANNELS:
        cal = rig[ch]
        tables["calibrated_sensor"].append({
            "token": cs_tok[ch], "sensor_token": token("sensor", ch), "translation": list(cal.translation),
            "rotation": list(cal.rotation),
            "camera_intrinsic": cal.intrinsic.tolist() if cal.intrinsic is not None else []})

    def us(t: float) -> int:
        return t0_us + int(round(t * 1e6))

    def ego_pose(t: float) -> tuple[np.ndarray, float, np.ndarray]:
        """Rear-axle global xy, yaw and the ego -> global matrix at sim time t."""
        c, h, _ = log.ego_at(t)
        yaw = Tile.yaw(h)
        xy = ego_pose_from_center(tile.to_global(c), yaw)
        return xy, yaw, pose_matrix(xy, yaw)

    def boxes_at(t: float, track_ids=None) -> list[tuple]:
        out = []
        for a, c, h, v in log.agents_at(t):
            if track_ids is None or a.track_id in track_ids:
                out.append((a, np.array([*tile.to_global(c), a.size[2] / 2]), Tile.yaw(h), v))
        return out

    poles = [p.box(tile.to_global) for p in signals.parts(log.controls, 0.0)]  # the LiDAR sees the signals' poles and heads
    key_times = [WARMUP + k * KEYFRAME_DT for k in range(job.num_keyframes)]
    sample_toks = [token(job.name, "sample", k) for k in range(job.num_keyframes)]
    sd_prev = {ch: "" for ch in CHANNELS}
    sd_rows = {ch: [] for ch in CHANNELS}
    runs: dict[int, list] = {}  # track id -> list of (k, annotation dict) in the current contiguous run
    instances: list[tuple[int, list]] = []
    n_annotations, visible_fracs = 0, []
    for k, tk in enumerate(key_times):
        sample_ts = us(tk)
        tables["sample"].append({"token": sample_toks[k], "timestamp": sample_ts, "scene_token": scene_tok,
                                 "prev": sample_toks[k - 1] if k else "",
                                 "next": sample_toks[k + 1] if k + 1 < job.num_keyframes else ""})
        ego_xy, _, ego2g = ego_pose(tk)
        annotated = [b for b in boxes_at(tk) if np.linalg.norm(b[1][:2] - ego_xy) < ANNOTATION_RANGE]
        ids = {b[0].track_id for b in annotated}
        # LIDAR_TOP
        lidar2g = ego2g @ rig[LIDAR_CHANNEL].sensor_to_ego()
        cloud, counts = lidar.scan(lidar2g, [(b[1], b[2], b[0].size) for b in annotated] + poles, rng, directions)
        files = {LIDAR_CHANNEL: (f"samples/{LIDAR_CHANNEL}/{logfile}__{LIDAR_CHANNEL}__{sample_ts}.pcd.bin", sample_ts, tk)}
        (root / files[LIDAR_CHANNEL][0]).write_bytes(cloud.tobytes())
        # Cameras, each at its own exposure time.
        vis_px = {i: [0.0, 0.0] for i in ids}
        for ch in CAMERA_CHANNELS:
            tc = tk + CAMERA_TIME_OFFSETS[ch]
            _, _, cam_ego2g = ego_pose(tc)
            boxes = [BoxState(c, yaw, a.size, a.paint, a.track_id + 1) for a, c, yaw, _ in boxes_at(tc)
                     if np.linalg.norm(c[:2] - ego_xy) < 120.0]
            img, visible = renderer.render(ch, cam_ego2g, boxes, tc)
            for b in boxes:
                if b.instance - 1 in vis_px and b.instance in visible:
                    vis_px[b.instance - 1][0] += visible[b.instance]
                    vis_px[b.instance - 1][1] += 1.0
            ts = us(tc)
            files[ch] = (f"samples/{ch}/{logfile}__{ch}__{ts}.jpg", ts, tc)
            (root / files[ch][0]).write_bytes(renderer.finish(img, int(job.seed * 100003 + k * 7 + CHANNELS.index(ch))))
        for ch, (fname, ts, t) in files.items():
            xy, yaw, _ = ego_pose(t)
            sd_tok = token(job.name, "sample_data", ch, k)
            ep_tok = token(job.name, "ego_pose", ch, k)
            tables["ego_pose"].append({"token": ep_tok, "timestamp": ts, "rotation": yaw_rotation(yaw),
                                       "translation": [float(xy[0]), float(xy[1]), 0.0]})
            cam = ch != LIDAR_CHANNEL
            sd_rows[ch].append({"token": sd_tok, "sample_token": sample_toks[k], "ego_pose_token": ep_tok,
                                "calibrated_sensor_token": cs_tok[ch], "timestamp": ts,
                                "fileformat": "jpg" if cam else "pcd", "is_key_frame": True,
                                "height": job.height if cam else 0, "width": job.width if cam else 0,
                                "filename": fname, "prev": sd_prev[ch], "next": ""})
            if sd_prev[ch]:
                sd_rows[ch][-2]["next"] = sd_tok
            sd_prev[ch] = sd_tok
        # Annotations and instance tracks (a new instance whenever a vehicle re-enters the range).
        for j, (a, c, yaw, v) in enumerate(annotated):
            frac = vis_px[a.track_id][0] / vis_px[a.track_id][1] if vis_px[a.track_id][1] else 0.0
            visible_fracs.append(frac)
            ann = {"token": token(job.name, "ann", a.track_id, k), "sample_token": sample_toks[k],
                   "translation": [float(c[0]), float(c[1]), float(c[2])],
                   "size": [float(a.size[1]), float(a.size[0]), float(a.size[2])],  # w, l, h
                   "rotation": yaw_rotation(yaw), "prev": "", "next": "",
                   "attribute_tokens": [token("attribute", "vehicle.moving" if v > 0.5 else "vehicle.stopped")],
                   "visibility_token": next(t for hi, t in VISIBILITY_BINS if frac < hi),
                   "num_lidar_pts": int(counts[j]), "num_radar_pts": 0}
            run = runs.get(a.track_id)
            if run is None or run[-1][0] != k - 1:
                run = runs[a.track_id] = []
                instances.append((a.track_id, run))
            run.append((k, ann))
            n_annotations += 1
    for ch in CHANNELS:
        tables["sample_data"].extend(sd_rows[ch])
    category_tok = {n: token("category", n) for n in CATEGORIES}
    for n, (track_id, run) in enumerate(instances):
        inst_tok = token(job.name, "instance", n)
        anns = [ann for _, ann in run]
        for i, ann in enumerate(anns):
            ann["instance_token"] = inst_tok
            ann["prev"] = anns[i - 1]["token"] if i else ""
            ann["next"] = anns[i + 1]["token"] if i + 1 < len(anns) else ""
        tables["sample_annotation"].extend(anns)
        tables["instance"].append({"token": inst_tok, "category_token": category_tok[log.agents[track_id].category],
                                   "nbr_annotations": len(anns), "first_annotation_token": anns[0]["token"],
                                   "last_annotation_token": anns[-1]["token"]})
    tables["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": job.num_keyframes,
                            "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1],
                            "name": job.name, "description": f"synthetic {log.family} ({log.variant}), "
                                                             f"{len(instances)} annotated vehicle tracks"})
    _write_can_bus(root, job.name, log, ego_pose, us, key_times, tile)
    lidar2ego = rig[LIDAR_CHANNEL].sensor_to_ego()
    expert_futures = {}  # sample timestamp -> [6, 2] the expert's LiDAR positions (global xy)
    for k, fut in sorted(log.expert_futures.items()):
        steps = []
        for c, h in zip(fut[:, :2], fut[:, 2]):
            yaw = Tile.yaw(h)
            steps.append((pose_matrix(ego_pose_from_center(tile.to_global(c), yaw), yaw) @ lidar2ego)[:2, 3].round(4).tolist())
        expert_futures[str(us(key_times[k]))] = steps
    stats = {"name": job.name, "family": log.family, "variant": log.variant, "seed": log.seed,
             "route_completion": round(log.route_completion, 4), "offroad_steps": log.offroad_steps,
             "annotations": n_annotations, "instances": len(instances),
             "mean_visibility": round(float(np.mean(visible_fracs)), 4) if visible_fracs else None,
             # [start, end] timestamps [us] and the offset [m] of each recovery-data disturbance (simulate.py)
             "disturbances": [[us(d.start), us(d.end), round(d.offset, 3)] for d in log.disturbances],
             "twin_of": job.twin_of or None}
    if log.controls is not None:
        stats["signals"] = signal_record(job.location, log.variant, log.controls, dict(zip(sample_toks, key_times)))
    if expert_futures:
        stats["expert_futures"] = expert_futures
    return SceneRecords(tables, stats)


def _write_can_bus(root: Path, scene_name: str, log: SceneLog, ego_pose, us, key_times: list[float], tile: Tile) -> None:
    """``pose`` (50 Hz), ``steeranglefeedback`` (100 Hz), ``route`` and ``meta`` for one scene."""
    t_start, t_end = key_times[0] - 1.0, min(key_times[-1] + 1.0, (log.num_steps - 1) * log.dt)
    pose = []
    for t in np.arange(t_start, t_end + 1e-9, 0.02):
        xy, yaw, _ = ego_pose(t)
        i = min(int(t / log.dt), log.num_steps - 2)
        _, _, v = log.ego_at(t)
        yaw_rate = -(log.ego_heading[i + 1] - log.ego_heading[i]) / log.dt  # global (counter-clockwise)
        pose.append(pose_message(xy, yaw, float(log.ego_accel[i]), float(v), float(yaw_rate), us(t)))
    steer = [{"utime": us(t), "value": steer_feedback(log.ego_steer[min(int(round(t / log.dt)), log.num_steps - 1)])}
             for t in np.arange(t_start, t_end + 1e-9, 0.01)]
    route = tile.to_global(log.ego_pos[:: max(1, int(round(5.0 / max(log.ego_speed.mean() * log.dt, 0.1))))]).round(3).tolist()
    meta = {"pose": {"message_count": len(pose), "message_freq": 50.0},
            "steeranglefeedback": {"message_count": len(steer), "message_freq": 100.0}}
    can = root / "can_bus"
    for name, msgs in (("pose", pose), ("steeranglefeedback", steer), ("route", route), ("meta", meta)):
        with open(can / f"{scene_name}_{name}.json", "w") as f:
            json.dump(msgs, f, separators=(",", ":"))


def signal_record(location: str, variant: str, controls, sample_times: dict[str, float]) -> dict:
    """A scene's junction controls for ``echop_synth.json``: the control, and per keyframe (sample token) the
    state of each stop line of the map (its ``stop_line`` token): green / yellow / red for a light, stop for
    a stop sign."""
    lines = {s.id: token(location, variant, "stop_line", s.id) for s in controls.signals}
    return {"control": controls.kind,
            "states": {tok: {lines[s.id]: controls.state(s, t)[0] for s in controls.signals} for tok, t in sample_times.items()}}

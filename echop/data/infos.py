"""Planning sample index ("infos") with VAD's key names and conventions, built through nuscenes-devkit.

Spec: ``nuscenes_format.md`` section 3. Frames: ``global`` (map), ``ego`` (x forward, y left),
``lidar`` (LIDAR_TOP of the current keyframe: x right, y forward). Planning labels are in the current
lidar frame; trajectories are per-step offsets (cumsum gives positions), 6 future steps at 2 Hz.

The output pickle is ``{"infos": [...], "metadata": {...}}``. ``metadata`` carries VAD's ``version``
plus echop's provenance (``source``, ``code_version``, ``dataroot``, ``split``) so that a cache built by
other code or from another dataroot is never silently reused.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pyquaternion import Quaternion

from .. import __version__
from ..errors import InputError
from ..labels import FUTURE_STEPS, vad_command

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
INFO_FORMAT = 2  # bump when the content of an info changes (2: the steering sign of ego_lcf_feat curvature)
PC_RANGE = (-15.0, -30.0, -2.0, 15.0, 30.0, 2.0)  # VAD/SSR: x (lateral), y (longitudinal), z [m], lidar frame
HIS_STEPS = 2
EGO_LENGTH, EGO_WIDTH = 4.084, 1.85
SINGAPORE = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown")
# Detection classes (mmdet3d/VAD NameMapping).
NAME_MAPPING = {
    "movable_object.barrier": "barrier", "vehicle.bicycle": "bicycle", "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus", "vehicle.car": "car", "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle", "human.pedestrian.adult": "pedestrian", "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian", "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone", "vehicle.trailer": "trailer", "vehicle.truck": "truck",
}


class InfoError(InputError):
    """Bad dataset input; the message names the file or field and says what to do."""


# --------------------------------------------------------------------------------------------- frames
def rigid_transform(rotation, translation) -> np.ndarray:
    """[4, 4] from a quaternion (w, x, y, z) and a translation."""
    T = np.eye(4)
    T[:3, :3] = Quaternion(rotation).rotation_matrix
    T[:3, 3] = translation
    return T


def sensor_to_lidar(cam_cs: dict, cam_pose: dict, lidar_cs: dict, lidar_pose: dict) -> np.ndarray:
    """[4, 4] camera -> current lidar, through the two ego poses (camera time, lidar time)."""
    cam_to_global = rigid_transform(cam_pose["rotation"], cam_pose["translation"]) @ rigid_transform(cam_cs["rotation"], cam_cs["translation"])
    lidar_to_global = rigid_transform(lidar_pose["rotation"], lidar_pose["translation"]) @ rigid_transform(lidar_cs["rotation"], lidar_cs["translation"])
    return np.linalg.inv(lidar_to_global) @ cam_to_global


def _lidar_pose(nusc, sample: dict) -> tuple[dict, dict]:
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    return nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]), nusc.get("ego_pose", sd["ego_pose_token"])


def lidar_to_global(nusc, sample: dict) -> np.ndarray:
    cs, pose = _lidar_pose(nusc, sample)
    return rigid_transform(pose["rotation"], pose["translation"]) @ rigid_transform(cs["rotation"], cs["translation"])


def info_lidar_to_global(info: dict) -> np.ndarray:
    """[4, 4] LiDAR -> global of a planning info (its lidar2ego and ego2global fields)."""
    return (rigid_transform(info["ego2global_rotation"], info["ego2global_translation"])
            @ rigid_transform(info["lidar2ego_rotation"], info["lidar2ego_translation"]))


def _walk(nusc, sample: dict, key: str, n: int) -> list[dict | None]:
    """The next (key='next') or previous ('prev') n samples of the scene; None past its end."""
    out, s = [], sample
    for _ in range(n):
        s = nusc.get("sample", s[key]) if s is not None and s[key] else None
        out.append(s)
    return out


# --------------------------------------------------------------------------------------------- ego labels
@dataclass(frozen=True)
class SceneLabels:
    """What a synthetic scene's generator record (``echop_synth.json``) says about its ego labels.

    * ``disturbed``: recovery-data disturbances, (start, end) timestamps [us] (``echop synth --recovery-every``);
    * ``expert``: DAgger scenes (``echop dagger``): sample timestamp [us] -> [6, 2] the LiDAR positions (global
      xy) of the privileged expert driving on from that sample's state, the label in place of the logged drive;
    * ``signals``: junctions with lights or stop signs: sample token -> {map ``stop_line`` token: state}, the
      state green / yellow / red for a light, stop for a stop sign."""

    disturbed: tuple[tuple[int, int], ...] = ()
    expert: dict[int, np.ndarray] = field(default_factory=dict)
    signals: dict[str, dict[str, str]] = field(default_factory=dict)


def ego_future(nusc, sample: dict, T_global_to_lidar: np.ndarray, labels: SceneLabels = SceneLabels()
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``gt_ego_fut_trajs`` [6, 2] (per-step offsets), ``gt_ego_fut_masks`` [6] and ``gt_ego_fut_cmd`` [3].

    A future step that a recovery-data disturbance reaches (the sample before its end, the step after its start)
    is no label: it is masked and treated as VAD treats a step past the scene's end. A DAgger sample's future is
    the expert's (``labels.expert``), not the logged one."""
    pos = [np.zeros(2)]
    mask = np.zeros(FUTURE_STEPS, np.float32)
    t0 = sample["timestamp"]
    expert = labels.expert.get(t0)
    if expert is not None:
        pos += [(T_global_to_lidar @ np.array([x, y, 0.0, 1.0]))[:2] for x, y in expert]
        mask[:] = 1.0
    else:
        for k, s in enumerate(_walk(nusc, sample, "next", FUTURE_STEPS)):
            if s is None or any(t0 < end and s["timestamp"] > start for start, end in labels.disturbed):
                pos.append(pos[-1])
                continue
            pos.append((T_global_to_lidar @ lidar_to_global(nusc, s)[:, 3])[:2])
            mask[k] = 1.0
    pos = np.array(pos)
    cmd = np.zeros(3, np.float32)
    cmd[vad_command(pos[-1])] = 1.0
    return np.diff(pos, axis=0).astype(np.float32), mask, cmd


def ego_history(nusc, sample: dict, T_global_to_lidar: np.ndarray) -> np.ndarray:
    """``gt_ego_his_trajs`` [2, 2]: offsets between lidar positions at t-2, t-1, t, extrapolated backwards
    at constant velocity where the scene has no earlier sample."""
    past = _walk(nusc, sample, "prev", HIS_STEPS)[::-1]  # t-2, t-1
    H = [None if s is None else (T_global_to_lidar @ lidar_to_global(nusc, s)[:, 3])[:2] for s in past] + [np.zeros(2)]
    nxt = _walk(nusc, sample, "next", 1)[0]
    step_fwd = (T_global_to_lidar @ lidar_to_global(nusc, nxt)[:, 3])[:2] if nxt is not None else None
    for i in range(HIS_STEPS - 1, -1, -1):
        if H[i] is None:
            d = H[i + 2] - H[i + 1] if i + 2 <= HIS_STEPS and H[i + 2] is not None and H[i + 1] is not None else None
            if d is None:
                d = step_fwd if step_fwd is not None else np.zeros(2)
            H[i] = H[i + 1] - d
    H = np.array(H)
    return np.diff(H, axis=0).astype(np.float32)


# --------------------------------------------------------------------------------------------- can bus
def can_bus_vector(can, scene_name: str, timestamp: int) -> np.ndarray:
    """18 values as the BEVFormer/VAD converter builds them (spec section 3.5), zeros without CAN data.

    Quirk kept for comparability: accel/rotation_rate/vel come from the message *after* the chosen one."""
    vec = np.zeros(18, np.float32)
    if can is None:
        return vec
    try:
        msgs = can.get_messages(scene_name, "pose")
    except Exception:
        return vec
    if not msgs:
        return vec
    chosen, nxt = msgs[0], msgs[0]
    for m in msgs:
        if m["utime"] > timestamp:
            nxt = m
            break
        chosen = nxt = m
    return can_bus_from_messages(chosen, nxt)


def yaw_rotation(yaw: float) -> list[float]:
    """The rotation quaternion [w, x, y, z] of a heading ``yaw`` about z, as the tables and CAN messages hold it."""
    return [float(v) for v in Quaternion(axis=(0.0, 0.0, 1.0), angle=float(yaw)).elements]


def pose_message(xy: np.ndarray, yaw: float, accel: float, speed: float, yaw_rate: float, utime: int) -> dict:
    """One CAN-bus ``pose`` message: rear-axle global position, yaw, longitudinal and centripetal acceleration,
    yaw rate (global, counter-clockwise) and forward speed (ego frame)."""
    return {"accel": [float(accel), float(speed * yaw_rate), 9.81], "orientation": yaw_rotation(yaw),
            "pos": [float(xy[0]), float(xy[1]), 0.0], "rotation_rate": [0.0, 0.0, float(yaw_rate)], "utime": int(utime),
            "vel": [float(speed), 0.0, 0.0]}


STEER_RATIO = 15.0  # steering-wheel angle / front-wheel angle


def steer_feedback(steer_right: float) -> float:
    """The ``steeranglefeedback`` value, the steering-wheel angle > 0 turning **left** as the devkit's CAN bus
    README defines it ("positive values indicate left turns"), of a steering input > 0 turning right: the
    synthetic world's front-wheel angle [rad], or CARLA's steer (which the Bench2Drive agent and reader take
    as that angle)."""
    return -float(steer_right) * STEER_RATIO


def can_bus_from_messages(chosen: dict, nxt: dict) -> np.ndarray:
    """The 18 can_bus values from the chosen ``pose`` message and the one after it (the same one in closed loop)."""
    vec = np.zeros(18, np.float32)
    vec[:3] = chosen["pos"]
    vec[3:7] = chosen["orientation"]
    vec[7:10] = nxt["accel"]
    vec[10:13] = nxt["rotation_rate"]
    vec[13:16] = nxt["vel"]
    return vec


def _nearest(msgs: list[dict], t: int, key: str):
    if not msgs:
        return None
    i = int(np.argmin([abs(m["utime"] - t) for m in msgs]))
    return msgs[i][key]


def ego_lcf_feat(nusc, can, sample: dict, scene_name: str, location: str, his: np.ndarray, fut: np.ndarray,
                 can_vec: np.ndarray) -> np.ndarray:
    """``gt_ego_lcf_feat`` [9] = (vx, vy, ax, ay, w, length, width, v0, kappa), VAD's definition (spec 3.4)."""
    _, pose = _lidar_pose(nusc, sample)
    prev = _walk(nusc, sample, "prev", 1)[0] or _walk(nusc, sample, "next", 1)[0]
    prev_pose = None if prev is None else _lidar_pose(nusc, prev)[1]
    v0, steer = float(np.linalg.norm(his[-1] + fut[0])), None
    if can is not None:
        try:
            poses = can.get_messages(scene_name, "pose")
            steers = can.get_messages(scene_name, "steeranglefeedback")
            v0 = float(_nearest(poses, sample["timestamp"], "vel")[0])
            steer = float(_nearest(steers, sample["timestamp"], "value"))
        except Exception:
            pass
    return lcf_vector(pose, prev_pose, can_vec, v0, steer, location)


def lcf_vector(pose: dict, prev_pose: dict | None, can_vec: np.ndarray, v0: float, steer: float | None,
               location: str) -> np.ndarray:
    """``ego_lcf_feat`` from the ego pose now and 0.5 s earlier (or later: VAD's fallback at a scene start),
    the can_bus, the CAN speed and the steering-wheel feedback (None: no CAN, curvature 0)."""
    yaw = Quaternion(pose["rotation"]).yaw_pitch_roll[0]
    v, w = 0.0, 0.0
    if prev_pose is not None:
        v = float(np.linalg.norm(np.array(pose["translation"][:2]) - prev_pose["translation"][:2]) / 0.5)
        w = float((yaw - Quaternion(prev_pose["rotation"]).yaw_pitch_roll[0]) / 0.5)
    vx, vy = v * np.cos(yaw + np.pi / 2), v * np.sin(yaw + np.pi / 2)  # quirk: global yaw (spec 3.4)
    kappa = 0.0 if steer is None else 2 * (-steer if location in SINGAPORE else steer) / 2.588
    return np.array([vx, vy, can_vec[7], can_vec[8], w, EGO_LENGTH, EGO_WIDTH, v0, kappa], np.float32)


def ego_status(xy: np.ndarray, yaw: float, prev_xy: np.ndarray | None, prev_yaw: float | None, accel: float, speed: float,
               yaw_rate: float, steer: float | None, location: str, utime: int) -> tuple[np.ndarray, np.ndarray]:
    """can_bus [18] and ego_lcf_feat [9] of one frame, built as the dataset builds them from CAN messages: the
    rear-axle global pose now and 0.5 s earlier (None: none), longitudinal acceleration, speed, global yaw rate
    and steering-wheel angle. Shared by ``echop drive``, the Bench2Drive agent and the Bench2Drive reader,
    so that every builder writes what ``echop prepare`` reads from the CAN bus of a nuScenes scene."""
    can = can_bus_from_messages(*(2 * [pose_message(xy, yaw, accel, speed, yaw_rate, utime)]))
    pose = {"translation": [float(xy[0]), float(xy[1]), 0.0], "rotation": yaw_rotation(yaw)}
    prev = None if prev_xy is None else {"translation": [float(prev_xy[0]), float(prev_xy[1]), 0.0],
                                         "rotation": yaw_rotation(prev_yaw)}
    return can, lcf_vector(pose, prev, can, speed, steer, location)


# --------------------------------------------------------------------------------------------- agents
def agent_labels(nusc, sample: dict, T_global_to_lidar: np.ndarray) -> dict[str, np.ndarray]:
    """GT boxes in the lidar frame and their futures (spec section 3.6)."""
    _, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    anns = [nusc.get("sample_annotation", t) for t in sample["anns"]]
    by_token = {b.token: b for b in boxes}
    n = len(anns)
    locs = np.array([by_token[a["token"]].center for a in anns]).reshape(-1, 3)
    dims = np.array([by_token[a["token"]].wlh for a in anns]).reshape(-1, 3)
    yaws = np.array([by_token[a["token"]].orientation.yaw_pitch_roll[0] for a in anns]).reshape(-1)
    R = T_global_to_lidar[:3, :3]
    vel = np.array([(R @ np.nan_to_num(nusc.box_velocity(a["token"])))[:2] for a in anns]).reshape(-1, 2)
    fut_trajs = np.zeros((n, FUTURE_STEPS, 2), np.float32)
    fut_masks = np.zeros((n, FUTURE_STEPS), np.float32)
    fut_yaw = np.zeros((n, FUTURE_STEPS), np.float32)
    category_index = {c["name"]: i for i, c in enumerate(nusc.category)}
    for i, a in enumerate(anns):
        prev_xy, prev_yaw, cur = locs[i, :2], yaws[i], a
        for j in range(FUTURE_STEPS):
            if not cur["next"]:
                break
            cur = nusc.get("sample_annotation", cur["next"])
            c = (T_global_to_lidar @ np.array([*cur["translation"], 1.0]))[:2]
            q = Quaternion(matrix=T_global_to_lidar[:3, :3]) * Quaternion(cur["rotation"])
            y = q.yaw_pitch_roll[0]
            fut_trajs[i, j], fut_masks[i, j], fut_yaw[i, j] = c - prev_xy, 1.0, y - prev_yaw
            prev_xy, prev_yaw = c, y
    cum = np.cumsum(fut_trajs, axis=1)
    d = cum[:, -1] - cum[:, 0] if n else np.zeros((0, 2))
    goal = np.where(np.maximum(d[:, 0], d[:, 1]) < 1.0, 9,  # quirk: signed components (spec 3.6)
                    np.floor((np.arctan2(d[:, 1], d[:, 0]) + np.pi) / (np.pi / 4))).astype(np.float32) if n else np.zeros(0, np.float32)
    names = np.array([a["category_name"] for a in anns])
    lcf = np.concatenate([locs[:, :2], yaws[:, None], vel, dims, np.array([[category_index[x]] for x in names]).reshape(-1, 1)],
                         axis=1).astype(np.float32) if n else np.zeros((0, 9), np.float32)
    num_lidar = np.array([a["num_lidar_pts"] for a in anns], dtype=np.int64)
    num_radar = np.array([a["num_radar_pts"] for a in anns], dtype=np.int64)
    return {
        # mmdet3d-0.x "SECOND" box convention: [x, y, z_center, w, l, h, -yaw - pi/2]
        "gt_boxes": np.concatenate([locs, dims, -yaws[:, None] - np.pi / 2], axis=1).astype(np.float32),
        "gt_names": names, "gt_velocity": vel.astype(np.float32), "num_lidar_pts": num_lidar,
        "num_radar_pts": num_radar, "valid_flag": (num_lidar + num_radar) > 0,
        "gt_agent_fut_trajs": fut_trajs.reshape(n, FUTURE_STEPS * 2), "gt_agent_fut_masks": fut_masks,
        "gt_agent_lcf_feat": lcf, "gt_agent_fut_yaw": fut_yaw, "gt_agent_fut_goal": goal,
    }


# --------------------------------------------------------------------------------------------- map vectors
def map_vectors(nusc_map, lidar_to_global: np.ndarray, signal_states: dict[str, str] | None = None,
                num_pts: int = 20) -> list[dict]:
    """Lane dividers, ped crossings and road boundaries inside VAD's 30 m x 60 m patch, in the lidar frame,
    each resampled to ``num_pts`` points (for visualisation; spec section 3.8), and the stop lines (class
    ``stop_line``, with the map's ``stop_line_type`` and the keyframe's ``state`` from ``signal_states``, the
    stop line token -> state of a synthetic scene; ``unknown`` where the data has none, as on nuScenes)."""
    from shapely import affinity, ops
    from shapely.geometry import LineString, MultiLineString, MultiPolygon, Polygon, box

    x0, y0, _, x1, y1, _ = PC_RANGE
    M = lidar_to_global
    g2l = np.linalg.inv(M)
    to_l = [g2l[0, 0], g2l[0, 1], g2l[1, 0], g2l[1, 1], g2l[0, 3], g2l[1, 3]]
    patch_l = box(x0, y0, x1, y1)
    patch_g = affinity.affine_transform(patch_l, [M[0, 0], M[0, 1], M[1, 0], M[1, 1], M[0, 3], M[1, 3]])
    bx = patch_g.bounds

    def lines(geom):
        if geom.is_empty:
            return []
        if isinstance(geom, (MultiLineString,)) or hasattr(geom, "geoms"):
            return [g for part in geom.geoms for g in lines(part)]
        if isinstance(geom, Polygon):
            return [LineString(geom.exterior.coords)] + [LineString(r.coords) for r in geom.interiors]
        return [geom] if isinstance(geom, LineString) else []

    out = []
    rec = nusc_map.get_records_in_patch(bx, ["road_divider", "lane_divider", "ped_crossing", "road_segment", "lane"],
                                        mode="intersect")
    for layer in ("road_divider", "lane_divider"):
        for t in rec[layer]:
            geom = nusc_map.extract_line(nusc_map.get(layer, t)["line_token"]).intersection(patch_g)
            out += [("divider", g) for g in lines(geom)]
    peds = [nusc_map.extract_polygon(nusc_map.get("ped_crossing", t)["polygon_token"]) for t in rec["ped_crossing"]]
    if peds:
        out += [("ped_crossing", g) for g in lines(ops.unary_union(peds).intersection(patch_g.buffer(0.2)))]
    areas = [nusc_map.extract_polygon(nusc_map.get(layer, t)["polygon_token"]) for layer in ("road_segment", "lane")
             for t in rec[layer]]
    if areas:
        union = ops.unary_union(areas)
        union = union if isinstance(union, MultiPolygon) else MultiPolygon([union]) if isinstance(union, Polygon) else union
        out += [("boundary", g) for g in lines(ops.unary_union([lines(p) and LineString(p.exterior.coords) for p in union.geoms]
                                                             + [LineString(r.coords) for p in union.geoms for r in p.interiors]
                                                             ).intersection(patch_g.buffer(-0.2)))]
    vectors = []
    stops = nusc_map.get_records_in_patch(bx, ["stop_line"], mode="intersect")["stop_line"]
    for t in stops:
        rec = nusc_map.get("stop_line", t)
        extra = {"token": t, "stop_line_type": rec["stop_line_type"], "state": (signal_states or {}).get(t, "unknown")}
        geom = nusc_map.extract_polygon(rec["polygon_token"]).intersection(patch_g)
        out += [("stop_line", g, extra) for g in lines(geom)]
    for cls, g, *extra in out:
        g = affinity.affine_transform(g, to_l)
        if g.length < 0.5:
            continue
        pts = np.array([g.interpolate(d).coords[0] for d in np.linspace(0, g.length, num_pts)], np.float32)
        vectors.append({"cls_name": cls, "pts": pts, **(extra[0] if extra else {})})
    return vectors


# --------------------------------------------------------------------------------------------- the index
def synth_record(dataroot: str, read):
    """``read`` applied to a synthetic dataroot's ``echop_synth.json`` (the generator's record: split, per-scene
    statistics); None for other data. A record that ``read`` cannot take is an error naming the file."""
    meta = Path(dataroot) / "echop_synth.json"
    if not meta.exists():
        return None
    try:
        return read(json.loads(meta.read_text()))
    except (ValueError, KeyError, TypeError, IndexError, AttributeError) as e:
        raise InfoError(f"{meta}: not the generator's record of this dataset ({type(e).__name__}: {e}); "
                        f"regenerate the dataset with echop synth") from None


def scene_splits(nusc, dataroot: str) -> dict[str, list[str]]:
    """Scene names per split: the generator's split for a synthetic dataroot, else the official splits."""
    names = [s["name"] for s in nusc.scene]
    split = synth_record(dataroot, lambda r: {"train": list(r["split"]["train"]), "val": list(r["split"]["val"])})
    if split is not None:
        return split
    from nuscenes.utils.splits import create_splits_scenes

    official = create_splits_scenes()
    if nusc.version.endswith("mini"):
        train = set(official["mini_train"])
    elif nusc.version.endswith("test"):
        return {"train": [], "val": [], "test": names}
    else:
        train = set(official["train"])
    # As VAD's converter: every scene not in the train split becomes val (spec section 3 / quirk 7).
    return {"train": [n for n in names if n in train], "val": [n for n in names if n not in train]}


def scene_labels(dataroot: str) -> dict[str, SceneLabels]:
    """Each synthetic scene's ``SceneLabels`` from the generator's record; {} for other data."""
    def read(r):
        return {s["name"]: SceneLabels(tuple((int(d[0]), int(d[1])) for d in s.get("disturbances", [])),
                                       {int(t): np.asarray(p, np.float64).reshape(FUTURE_STEPS, 2)
                                        for t, p in s.get("expert_futures", {}).items()},
                                       {str(k): {str(a): str(b) for a, b in v.items()}
                                        for k, v in s.get("signals", {}).get("states", {}).items()})
                for s in r["scenes"]}

    return synth_record(dataroot, read) or {}


def build_infos(nusc, scene_names: list[str], can=None, with_map: bool = True, progress=None) -> list[dict]:
    """One VAD-style info per keyframe of ``scene_names``, scene by scene, in time order."""
    from nuscenes.map_expansion.map_api import NuScenesMap

    labels = scene_labels(nusc.dataroot)
    maps: dict[str, object] = {}
    wanted = set(scene_names)
    infos = []
    for scene in nusc.scene:
        if scene["name"] not in wanted:
            continue
        location = nusc.get("log", scene["log_token"])["location"]
        if with_map and location not in maps:
            maps[location] = NuScenesMap(nusc.dataroot, location)
        sample, frame_idx = nusc.get("sample", scene["first_sample_token"]), 0
        while sample is not None:
            infos.append(_info(nusc, can, sample, scene, location, frame_idx, maps.get(location),
                               labels.get(scene["name"], SceneLabels())))
            if progress is not None:
                progress()
            sample = nusc.get("sample", sample["next"]) if sample["next"] else None
            frame_idx += 1
    return infos


def lidar_sweeps(nusc, lidar_sd: dict, lidar_cs: dict, lidar_pose: dict, max_sweeps: int = 10) -> list[dict]:
    """Up to 10 earlier LIDAR_TOP sample_data (sweeps and keyframes) along ``prev``, as VAD collects them."""
    sweeps, sd = [], lidar_sd
    while len(sweeps) < max_sweeps and sd["prev"]:
        sd = nusc.get("sample_data", sd["prev"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        s2l = sensor_to_lidar(cs, pose, lidar_cs, lidar_pose)
        sweeps.append({"data_path": os.path.join(nusc.dataroot, sd["filename"]), "type": "lidar",
                       "sample_data_token": sd["token"], "sensor2ego_translation": cs["translation"],
                       "sensor2ego_rotation": cs["rotation"], "ego2global_translation": pose["translation"],
                       "ego2global_rotation": pose["rotation"], "timestamp": sd["timestamp"],
                       "sensor2lidar_rotation": s2l[:3, :3], "sensor2lidar_translation": s2l[:3, 3]})
    return sweeps


def _info(nusc, can, sample: dict, scene: dict, location: str, frame_idx: int, nusc_map,
          labels: SceneLabels) -> dict:
    lidar_sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    lidar_cs, lidar_pose = _lidar_pose(nusc, sample)
    lidar_path = os.path.join(nusc.dataroot, lidar_sd["filename"])
    if not os.path.exists(lidar_path):
        raise InfoError(f"missing LIDAR_TOP file {lidar_path} (sample {sample['token']}); the dataroot is incomplete")
    l2g = lidar_to_global(nusc, sample)
    g2l = np.linalg.inv(l2g)
    cams = {}
    for cam in CAMERAS:
        sd = nusc.get("sample_data", sample["data"][cam])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        s2l = sensor_to_lidar(cs, pose, lidar_cs, lidar_pose)
        cams[cam] = {"data_path": os.path.join(nusc.dataroot, sd["filename"]), "type": cam, "sample_data_token": sd["token"],
                     "sensor2ego_translation": cs["translation"], "sensor2ego_rotation": cs["rotation"],
                     "ego2global_translation": pose["translation"], "ego2global_rotation": pose["rotation"],
                     "timestamp": sd["timestamp"], "sensor2lidar_rotation": s2l[:3, :3], "sensor2lidar_translation": s2l[:3, 3],
                     "cam_intrinsic": np.array(cs["camera_intrinsic"])}
    fut, fut_mask, cmd = ego_future(nusc, sample, g2l, labels)
    his = ego_history(nusc, sample, g2l)
    can_vec = can_bus_vector(can, scene["name"], sample["timestamp"])
    info = {
        "lidar_path": lidar_path, "token": sample["token"], "prev": sample["prev"], "next": sample["next"],
        "scene_token": sample["scene_token"], "scene_name": scene["name"], "timestamp": sample["timestamp"],
        "frame_idx": frame_idx, "map_location": location, "can_bus": can_vec,
        "fut_valid_flag": bool(fut_mask.all()),
        "lidar2ego_translation": lidar_cs["translation"], "lidar2ego_rotation": lidar_cs["rotation"],
        "ego2global_translation": lidar_pose["translation"], "ego2global_rotation": lidar_pose["rotation"],
        "sweeps": lidar_sweeps(nusc, lidar_sd, lidar_cs, lidar_pose), "cams": cams,
        "gt_ego_fut_trajs": fut, "gt_ego_fut_masks": fut_mask, "gt_ego_fut_cmd": cmd, "gt_ego_his_trajs": his,
        "gt_ego_lcf_feat": ego_lcf_feat(nusc, can, sample, scene["name"], location, his, fut, can_vec),
    }
    info.update(agent_labels(nusc, sample, g2l))
    if nusc_map is not None:
        info["map_vectors"] = map_vectors(nusc_map, l2g, labels.signals.get(sample["token"], {}))
    return info


# --------------------------------------------------------------------------------------------- cache
REQUIRED_KEYS = ("token", "scene_token", "timestamp", "cams", "can_bus", "gt_ego_fut_trajs", "gt_ego_fut_masks",
                 "gt_ego_fut_cmd", "lidar2ego_translation", "lidar2ego_rotation", "ego2global_translation",
                 "ego2global_rotation")


def tables_digest(dataroot: str | Path, version: str) -> str:
    """SHA-1 of the dataset's scene, sample and ego_pose tables: changes whenever the dataset is regenerated."""
    h = hashlib.sha1()
    for table in ("scene", "sample", "ego_pose"):
        h.update((Path(dataroot) / version / f"{table}.json").read_bytes())
    return h.hexdigest()


def metadata(nusc, split: str, n: int) -> dict:
    return {"version": nusc.version, "source": "echop", "info_format": INFO_FORMAT, "code_version": __version__,
            "dataroot": str(Path(nusc.dataroot).resolve()), "split": split, "num_infos": n,
            "tables_digest": tables_digest(nusc.dataroot, nusc.version)}


def save_infos(path: Path, infos: list[dict], meta: dict) -> None:
    """Atomic write: a temp file in the same folder, then rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        pickle.dump({"infos": infos, "metadata": meta}, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, path)


# The only globals an info pickle may name (echop's and VAD's hold numpy arrays, numpy scalars and builtin
# containers; protocol 2 adds _codecs.encode for bytes). Anything else would be code run by pickle.
SAFE_GLOBALS = {(m, n) for m in ("numpy.core.multiarray", "numpy._core.multiarray") for n in ("_reconstruct", "scalar")} | {
    (m, "_frombuffer") for m in ("numpy.core.numeric", "numpy._core.numeric")} | {
    ("numpy", "ndarray"), ("numpy", "dtype"), ("_codecs", "encode"), ("collections", "OrderedDict")}


class UnsafePickle(pickle.UnpicklingError):
    pass


class _InfoUnpickler(pickle.Unpickler):
    """Unpickles data only: numpy arrays, dtypes and scalars and builtin containers (``SAFE_GLOBALS``)."""

    def find_class(self, module: str, name: str):
        if (module, name) not in SAFE_GLOBALS:
            raise UnsafePickle(f"{module}.{name}")
        return super().find_class(module, name)


def read_pickle(path: Path):
    """``pickle.load`` restricted to ``SAFE_GLOBALS``: a crafted file raises ``UnsafePickle``, nothing runs."""
    with open(path, "rb") as f:
        return _InfoUnpickler(f).load()


def load_infos(path: str | Path, dataroot: str | None = None) -> tuple[list[dict], dict]:
    """Load an info pickle written by ``echop prepare`` or by VAD's converter, refusing stale or foreign ones.
    The file is untrusted: it is read by ``read_pickle``, which builds nothing but data."""
    path = Path(path)
    if not path.is_file():
        raise InfoError(f"info file {path} does not exist; build it with `echop prepare`")
    try:
        data = read_pickle(path)
    except UnsafePickle as e:
        raise InfoError(f"info file {path} refers to {e}, which an info file never holds (only numpy arrays and "
                        f"builtin containers): it was not loaded and nothing in it ran. Rebuild it with `echop prepare`, "
                        f"or use a file from a source you trust") from None
    except Exception as e:
        raise InfoError(f"info file {path} is corrupt ({type(e).__name__}: {e}); rebuild it with `echop prepare`") from None
    if not isinstance(data, dict) or not isinstance(data.get("infos"), list) or not isinstance(data.get("metadata"), dict):
        raise InfoError(f"info file {path} is from an unknown source: expected a dict with 'infos' (list) and "
                        f"'metadata' (dict), as written by `echop prepare` or VAD's converter")
    infos, meta = data["infos"], data["metadata"]
    missing = sorted({k for info in infos[:50] for k in REQUIRED_KEYS if k not in info})
    if missing:
        raise InfoError(f"info file {path} is from an unknown source: infos lack {', '.join(missing)}")
    if meta.get("source") == "echop":
        if meta.get("info_format") != INFO_FORMAT or meta.get("code_version") != __version__:
            raise InfoError(f"info file {path} was built by echop {meta.get('code_version')} (format "
                            f"{meta.get('info_format')}), this is {__version__} (format {INFO_FORMAT}); "
                            f"rebuild it with `echop prepare`")
        if dataroot is not None and Path(dataroot).resolve() != Path(meta["dataroot"]):
            raise InfoError(f"info file {path} was built from {meta['dataroot']}, not {Path(dataroot).resolve()}; "
                            f"rebuild it with `echop prepare --dataroot {dataroot}`")
    return infos, meta


def load_train_infos(paths: str) -> tuple[list[dict], dict]:
    """The infos of one info file, or of several given as ``a.pkl,b.pkl`` (a dataset and its DAgger data,
    ``echop dagger``), one file after the other, with the first file's metadata. A sample token that two files
    share is an error: images and features are cached by token."""
    infos, meta, seen = [], None, {}
    for path in [p for p in paths.split(",") if p]:
        more, m = load_infos(path)
        for info in more:
            if info["token"] in seen:
                raise InfoError(f"info files {seen[info['token']]} and {path} both hold sample {info['token']}; "
                                f"train on datasets with scenes of their own (echop dagger --first-scene)")
            seen[info["token"]] = path
        infos += more
        meta = m if meta is None else meta
    if meta is None:
        raise InfoError("train_infos is empty; give an info file built by `echop prepare`")
    return infos, meta

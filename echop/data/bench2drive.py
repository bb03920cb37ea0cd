"""Bench2Drive's training data (``docs/anno.md``) -> planning infos in echop's layout (``infos.py``), so that
EchoP trains for the CARLA agent (``echop.closed_loop.bench2drive_agent``) with the same conventions.

Layout read: ``<root>/**/<clip>/anno/NNNNN.json.gz`` (one per 10 Hz frame) beside ``<clip>/camera/rgb_*/NNNNN.jpg``.
Keyframes are every 5th frame (2 Hz, as the Zoo's ``sample_interval``). Per keyframe:

* frames: the anno's own matrices (``sensors.LIDAR_TOP.world2lidar``, ``lidar2ego``, each camera's
  ``cam2ego`` and ``intrinsic``), made right-handed as Bench2DriveZoo's ``mmcv/datasets/prepare_B2D.py``
  makes them. Every raw frame is CARLA's, left-handed: the world (y mirrored against ``global``), the ego and
  the LiDAR (x forward, y right, z up), and each camera (Unreal's axes: x forward, y right, z up). Here
  ``global`` = F world, ``ego`` = F ego (x forward, y left), ``lidar`` the nuScenes LiDAR (x right, y forward)
  and each camera the OpenCV one (x right, y down, z forward), F = diag(1, -1, 1);
* ego futures / history: the LiDAR origins of the keyframes 0.5 s apart, in the current LiDAR frame (the
  Zoo's ``lidar`` mode); the command from ``command_near`` by the agent's mapping (a) (``roadoption``), or
  VAD's final-waypoint rule (``vad``);
* can_bus / ego_lcf_feat: built from ``speed``, ``acceleration``, ``angular_velocity`` (deg/s) and ``steer``
  by the builder the agent and ``echop drive`` use live (``infos.ego_status``);
* agents: ``vehicle`` and ``walker`` boxes (``extent`` is half the size) in the LiDAR frame, with their
  futures matched by actor ``id``; valid where ``num_points`` > 0.

Clips are split deterministically: every ``val_every``-th clip (sorted by path) is val.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import math
from pathlib import Path

import numpy as np
from pyquaternion import Quaternion

from .. import __version__
from ..labels import FUTURE_STEPS, roadoption_to_index, vad_command
from .infos import CAMERAS, INFO_FORMAT, InfoError, ego_status, steer_feedback, yaw_rotation

CAMERA_FOLDERS = {"CAM_FRONT": "rgb_front", "CAM_FRONT_LEFT": "rgb_front_left", "CAM_FRONT_RIGHT": "rgb_front_right",
                  "CAM_BACK": "rgb_back", "CAM_BACK_LEFT": "rgb_back_left", "CAM_BACK_RIGHT": "rgb_back_right"}
FRAME_HZ = 10
KEY_INTERVAL = 5  # frames between keyframes (0.5 s)
CLASS_NAMES = {"vehicle": "vehicle.car", "walker": "human.pedestrian.adult"}  # -> nuScenes categories (NAME_MAPPING)
COMMAND_RULES = ("roadoption", "vad")


def _read(path: Path) -> dict:
    try:
        with gzip.open(path, "rt") as f:
            return json.load(f)
    except (OSError, EOFError, ValueError) as e:
        raise InfoError(f"Bench2Drive annotation {path} is not a readable .json.gz ({e}); re-download that clip") from None


def _m(anno: dict, *keys, path: Path) -> np.ndarray:
    d = anno
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            raise InfoError(f"Bench2Drive annotation {path} lacks {'.'.join(keys)} (see Bench2Drive docs/anno.md)")
        d = d[k]
    return np.asarray(d, np.float64)


def find_clips(root: Path) -> list[Path]:
    if not root.is_dir():
        raise InfoError(f"Bench2Drive dataroot {root} does not exist")
    clips = sorted({p.parent.parent for p in root.glob("**/anno/*.json.gz")})
    if not clips:
        raise InfoError(f"{root} holds no Bench2Drive clips (no <clip>/anno/*.json.gz below it)")
    return clips


F = np.diag([1.0, -1.0, 1.0, 1.0])  # CARLA's left-handed frames <-> their right-handed twins (y mirrored)
LH_LIDAR_TO_LIDAR = np.array([[0.0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])  # (fwd, right) -> (right, fwd)
LIDAR_TO_EGO = np.array([[0.0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])  # nuScenes LiDAR -> ego axes
OPENCV_TO_UE4 = np.array([[0.0, 0, 1, 0], [1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]])  # camera axes, prepare_B2D's


class Frame:
    """One 10 Hz annotation with its frames made right-handed: world2lidar, lidar2global, lidar2ego and
    ego2global [4, 4] (proper rotations; ``lidar`` is the nuScenes LiDAR frame, ``global`` the y-mirrored world)."""

    def __init__(self, clip: Path, index: int, path: Path):
        self.clip, self.index, self.path = clip, index, path
        a = self.anno = _read(path)
        self.world2lidar = LH_LIDAR_TO_LIDAR @ _m(a, "sensors", "LIDAR_TOP", "world2lidar", path=path) @ F  # global -> lidar
        self.lidar2global = np.linalg.inv(self.world2lidar)
        self.lidar2ego = F @ _m(a, "sensors", "LIDAR_TOP", "lidar2ego", path=path) @ F @ LIDAR_TO_EGO
        self.ego2global = self.lidar2global @ np.linalg.inv(self.lidar2ego)
        fwd = self.ego2global[:3, 0]
        self.yaw = math.atan2(fwd[1], fwd[0])

    def cam2lidar(self, cam: str) -> np.ndarray:
        """The OpenCV camera -> LiDAR [4, 4] of camera ``cam``."""
        cam2ego = F @ _m(self.anno, "sensors", cam, "cam2ego", path=self.path) @ OPENCV_TO_UE4
        return np.linalg.inv(self.lidar2ego) @ cam2ego

    def lidar_xy_in(self, other: "Frame") -> np.ndarray:
        """This frame's LiDAR origin in ``other``'s LiDAR frame [2]."""
        return (other.world2lidar @ self.lidar2global[:, 3])[:2]


def _boxes(frame: Frame) -> dict[int, tuple[np.ndarray, float, np.ndarray, str, int]]:
    """actor id -> (centre [3] lidar, yaw lidar, (l, w, h), nuScenes category, num_points)."""
    out = {}
    for b in frame.anno.get("bounding_boxes", []):
        name = CLASS_NAMES.get(b.get("class"))
        if name is None or "world2vehicle" not in b and "world2ped" not in b:
            continue
        w2v = F @ np.asarray(b.get("world2vehicle", b.get("world2ped")), np.float64) @ F  # global -> vehicle
        v2l = frame.world2lidar @ np.linalg.inv(w2v)
        centre = (frame.world2lidar @ F @ np.array([*b["center"][:3], 1.0]))[:3]
        fwd = v2l[:3, 0]
        ext = np.asarray(b["extent"], np.float64)[:3] * 2.0
        out[int(b["id"])] = (centre, math.atan2(fwd[1], fwd[0]), ext, name, int(b.get("num_points", 0)))
    return out


def _agents(cur: Frame, futures: list[Frame | None]) -> dict[str, np.ndarray]:
    now = _boxes(cur)
    fut_boxes = [None if f is None else _boxes(f) for f in futures]
    ids = sorted(now)
    n = len(ids)
    trajs, masks, yaws = np.zeros((n, FUTURE_STEPS, 2), np.float32), np.zeros((n, FUTURE_STEPS), np.float32), \
        np.zeros((n, FUTURE_STEPS), np.float32)
    T = np.linalg.inv(cur.lidar2global)
    for i, aid in enumerate(ids):
        prev_xy, prev_yaw = now[aid][0][:2], now[aid][1]
        for j, (f, fb) in enumerate(zip(futures, fut_boxes)):
            if fb is None or aid not in fb:
                break
            c_f, yaw_f = fb[aid][0], fb[aid][1]
            g = f.lidar2global @ np.array([*c_f, 1.0])  # into the current LiDAR frame
            c = (T @ g)[:2]
            R = T[:3, :3] @ f.lidar2global[:3, :3]
            y = yaw_f + math.atan2(R[1, 0], R[0, 0])
            trajs[i, j], masks[i, j], yaws[i, j] = c - prev_xy, 1.0, y - prev_yaw
            prev_xy, prev_yaw = c, y
    locs = np.array([now[a][0] for a in ids]).reshape(-1, 3)
    lwh = np.array([now[a][2] for a in ids]).reshape(-1, 3)
    yaw = np.array([now[a][1] for a in ids]).reshape(-1)
    num = np.array([now[a][4] for a in ids], np.int64)
    return {"gt_boxes": np.concatenate([locs, lwh[:, [1, 0, 2]], -yaw[:, None] - np.pi / 2], 1).astype(np.float32),
            "gt_names": np.array([now[a][3] for a in ids]), "num_lidar_pts": num, "num_radar_pts": np.zeros(n, np.int64),
            "valid_flag": num > 0, "gt_agent_fut_trajs": trajs.reshape(n, FUTURE_STEPS * 2), "gt_agent_fut_masks": masks,
            "gt_agent_fut_yaw": yaws, "gt_ids": np.array(ids, np.int64)}


def _can_and_lcf(cur: Frame, prev: Frame | None, timestamp: int) -> tuple[np.ndarray, np.ndarray]:
    """can_bus and ego_lcf_feat from the anno's motion, by the builder the agent uses live."""
    a = cur.anno
    acc = F[:3, :3] @ np.asarray(a.get("acceleration", [0.0, 0.0, 0.0]), np.float64)[:3]  # world -> global
    w = float(np.asarray(a.get("angular_velocity", [0.0, 0.0, 0.0]), np.float64)[2])
    yaw_rate = -math.radians(w)  # CARLA: deg/s, > 0 clockwise; global: rad/s, > 0 counter-clockwise
    steer = steer_feedback(float(a.get("steer") or 0.0))  # as the agent reports it
    return ego_status(cur.ego2global[:2, 3], cur.yaw, None if prev is None else prev.ego2global[:2, 3],
                      None if prev is None else prev.yaw, float(acc @ cur.ego2global[:3, 0]),
                      float(a.get("speed") or 0.0), yaw_rate, steer, "carla", timestamp)


def clip_infos(clip: Path, command_rule: str = "roadoption") -> list[dict]:
    files = sorted((clip / "anno").glob("*.json.gz"))[::KEY_INTERVAL]
    keys = [Frame(clip, int(p.name.split(".")[0]), p) for p in files]
    infos = []
    for k, cur in enumerate(keys):
        fut = [keys[k + j] if k + j < len(keys) else None for j in range(1, FUTURE_STEPS + 1)]
        pos = [np.zeros(2)]
        mask = np.zeros(FUTURE_STEPS, np.float32)
        for j, f in enumerate(fut):
            pos.append(pos[-1] if f is None else f.lidar_xy_in(cur))
            mask[j] = f is not None
        pos = np.array(pos)
        his_frames = [keys[k - j] if k - j >= 0 else None for j in (2, 1)]
        his = [None if f is None else f.lidar_xy_in(cur) for f in his_frames] + [np.zeros(2)]
        for i in (1, 0):  # before the clip: extrapolate back at the first step's (or the next's) motion
            if his[i] is None:
                step = his[i + 2] - his[i + 1] if i + 2 <= 2 and his[i + 1] is not None and his[i + 2] is not None \
                    else (pos[1] - pos[0] if mask[0] else np.zeros(2))
                his[i] = his[i + 1] - step
        cmd = np.zeros(3, np.float32)
        if command_rule == "vad":
            cmd[vad_command(pos[-1])] = 1.0
        else:
            cmd[roadoption_to_index(int(cur.anno.get("command_near", 4)))] = 1.0
        timestamp = int(round(cur.index / FRAME_HZ * 1e6))
        can, lcf = _can_and_lcf(cur, keys[k - 1] if k else None, timestamp)
        cams = {}
        for cam in CAMERAS:
            img = clip / "camera" / CAMERA_FOLDERS[cam] / f"{cur.index:05d}.jpg"
            s2l = cur.cam2lidar(cam)
            cams[cam] = {"data_path": str(img), "type": cam, "sensor2lidar_rotation": s2l[:3, :3],
                         "sensor2lidar_translation": s2l[:3, 3],
                         "cam_intrinsic": _m(cur.anno, "sensors", cam, "intrinsic", path=cur.path)}
        l2e_q = Quaternion(matrix=cur.lidar2ego[:3, :3], atol=1e-6)
        info = {"token": f"{clip.name}/{cur.index:05d}", "scene_token": str(clip), "scene_name": clip.name,
                "timestamp": timestamp, "frame_idx": k, "map_location": "carla", "can_bus": can,
                "fut_valid_flag": all(f is not None for f in fut), "cams": cams,
                "lidar2ego_translation": cur.lidar2ego[:3, 3].tolist(), "lidar2ego_rotation": list(l2e_q.elements),
                "ego2global_translation": [*map(float, cur.ego2global[:2, 3]), 0.0],
                "ego2global_rotation": yaw_rotation(cur.yaw),
                "gt_ego_fut_trajs": np.diff(pos, axis=0).astype(np.float32), "gt_ego_fut_masks": mask,
                "gt_ego_fut_cmd": cmd, "gt_ego_his_trajs": np.diff(np.array(his), axis=0).astype(np.float32),
                "gt_ego_lcf_feat": lcf, "command_near": int(cur.anno.get("command_near", 4))}
        info.update(_agents(cur, fut))
        infos.append(info)
    return infos


def digest(clips: list[Path]) -> str:
    h = hashlib.sha1()
    for c in clips:
        for p in sorted((c / "anno").glob("*.json.gz")):
            h.update(f"{p.relative_to(c.parent)}:{p.stat().st_size}".encode())
    return h.hexdigest()


def prepare_bench2drive(dataroot: str, out: str, splits: tuple[str, ...] = ("train", "val"), val_every: int = 5,
                        command_rule: str = "roadoption", log=print) -> dict[str, Path]:
    from .infos import save_infos
    from .prepare import split_path

    if command_rule not in COMMAND_RULES:
        raise InfoError(f"--b2d-command must be one of {', '.join(COMMAND_RULES)} (got {command_rule!r})")
    root = Path(dataroot)
    clips = find_clips(root)
    by_split = {"train": [c for i, c in enumerate(clips) if len(clips) == 1 or i % val_every != val_every - 1],
                "val": [c for i, c in enumerate(clips) if len(clips) > 1 and i % val_every == val_every - 1]}
    written = {}
    for split in splits:
        if split not in by_split:
            raise InfoError(f"unknown split {split!r}; Bench2Drive clips are split into train and val")
        infos = [info for c in by_split[split] for info in clip_infos(c, command_rule)]
        path = split_path(out, split, len(splits))
        meta = {"version": "bench2drive", "source": "echop", "info_format": INFO_FORMAT, "code_version": __version__,
                "dataroot": str(root.resolve()), "split": split, "num_infos": len(infos), "command_rule": command_rule,
                "tables_digest": digest(by_split[split])}
        save_infos(path, infos, meta)
        log(f"{path}: {len(infos)} samples from {len(by_split[split])} Bench2Drive clips ({split})")
        written[split] = path
    return written

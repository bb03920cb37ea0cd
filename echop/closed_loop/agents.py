"""The policies ``echop drive`` evaluates, each returning the ego's (acceleration, front-wheel angle) per tick.

* ``ExpertPolicy``: the privileged expert that drove the training data (``echop.synth.expert``); it acts
  directly, without waypoints.
* ``WaypointPolicy``: a planner of 6 waypoints (0.5 s apart, LiDAR frame) driven through Bench2Drive's PID
  (``pid``) towards the route target of ``RoutePlanner(4, 50)``, as the CARLA agent drives. The plan is made
  every ``plan_every`` ticks (5 = 2 Hz at 10 Hz physics) and held in between, re-expressed in the current
  LiDAR frame each tick.
  * ``ConstantVelocityPolicy``: continues the last 0.5 s of ego motion.
  * ``ModelPolicy``: an echop checkpoint (EchoP, SSR or the ego-status MLP). Its inputs are built by the
    dataset's own code (``PlanningDataset``: the image pipeline, lidar2img, can_bus with its deltas, the
    temporal queue) from in-memory infos of the rendered frames, so closed loop sees what training saw.

Controls -> highway-env: acceleration = throttle x ``THROTTLE_ACCEL`` - brake x ``BRAKE_DECEL`` -
``ROLLING`` x speed, front-wheel angle = steer x ``STEER_MAX`` (our constants, not CARLA's; spec 2.3).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import cv2
import numpy as np
import torch

from ..data.dataset import PlanningDataset, collate
from ..data.infos import CAMERAS, ego_status, steer_feedback, yaw_rotation
from ..labels import roadoption_to_index
from ..synth.expert import Expert
from ..synth.frames import LIDAR_CHANNEL
from ..synth.simulate import SIM_HZ
from .pid import PIDConfig, PIDController
from .route import lateral_to_index
from .sim import Episode

THROTTLE_ACCEL = 4.0  # [m/s^2] at throttle 1
BRAKE_DECEL = 7.0  # [m/s^2] at brake 1
ROLLING = 0.02  # [1/s] rolling and air resistance per m/s
STEER_MAX = 0.7  # [rad] front-wheel angle at steer 1
KEYFRAME_TICKS = SIM_HZ // 2  # 0.5 s: the dataset's keyframe spacing


def control_to_action(steer: float, throttle: float, brake: float, speed: float) -> dict[str, float]:
    return {"acceleration": throttle * THROTTLE_ACCEL - brake * BRAKE_DECEL - ROLLING * speed, "steering": steer * STEER_MAX}


class ExpertPolicy:
    name = "expert"

    def reset(self, ep: Episode) -> None:
        w = ep.world
        self.expert = Expert(ep.ego, ep.geometry, w.route, w.desired_speed, w.lane_changes)

    def act(self, ep: Episode) -> dict[str, float]:
        return self.expert.act(ep.t)


class WaypointPolicy(ABC):
    """Base of the planners: plan (LiDAR frame), hold, PID. Subclasses implement ``plan``."""

    name = "waypoints"

    def __init__(self, plan_every: int = KEYFRAME_TICKS, command: str = "horizon", pid_frame: str = "lidar"):
        self.plan_every, self.command_mapping, self.pid_frame = plan_every, command, pid_frame

    def reset(self, ep: Episode) -> None:
        self.pid = PIDController(PIDConfig(window=2 * SIM_HZ))
        # [2, 2] LiDAR (x right, y forward) -> the PID's frame: the same axes ("lidar", as Bench2Drive's agents
        # use CARLA's straight-mounted LiDAR) or turned so that +y is the vehicle's heading ("vehicle"; the
        # nuScenes LIDAR_TOP calibration is yawed 0.12 deg off it)
        self.to_pid = np.eye(2)
        if self.pid_frame == "vehicle":
            forward = ep.rig[LIDAR_CHANNEL].sensor_to_ego()[0, :3]  # the ego's x (heading) axis in the LiDAR frame
            a = math.atan2(forward[0], forward[1])  # [rad] right of the LiDAR's +y, in the ground plane
            self.to_pid = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        self.held: np.ndarray | None = None  # [6, 2] global frame
        self.last_plan_lidar: np.ndarray | None = None
        self.target_world = ep.sparse[min(1, len(ep.sparse) - 1)][0]
        self.option = ep.sparse[0][1]

    def command(self, ep: Episode) -> int:
        """The navigation command index now (0 right, 1 left, 2 straight)."""
        if self.command_mapping == "roadoption":
            return roadoption_to_index(self.option)
        if self.command_mapping == "target":
            return lateral_to_index(ep.world_to_lidar(self.target_world))
        return lateral_to_index(ep.world_to_lidar(ep.horizon_point()))

    @abstractmethod
    def plan(self, ep: Episode, command: int) -> np.ndarray:
        """Waypoints [6, 2] (cumulative, the current LiDAR frame) for the command index."""

    def act(self, ep: Episode) -> dict[str, float]:
        self.target_world, self.option = ep.route_planner.run_step(ep.ego.position)
        if self.held is None or ep.tick % self.plan_every == 0:
            wp = np.asarray(self.plan(ep, self.command(ep)), np.float64)  # [6, 2] cumulative, lidar frame
            T = ep.lidar_to_global(ep.tick)
            self.held = wp @ T[:2, :2].T + T[:2, 3]
        T = np.linalg.inv(ep.lidar_to_global(ep.tick))
        wp = self.held @ T[:2, :2].T + T[:2, 3]
        self.last_plan_lidar = wp
        steer, throttle, brake, _ = self.pid.control(wp @ self.to_pid.T, ep.ego.speed,
                                                     self.to_pid @ ep.world_to_lidar(self.target_world))
        return control_to_action(steer, throttle, brake, ep.ego.speed)


def history_offsets(ep: Episode, tick: int) -> np.ndarray:
    """``gt_ego_his_trajs`` [2, 2]: LiDAR-origin offsets t-1 s -> t-0.5 s -> t in the LiDAR frame of ``tick``."""
    T = np.linalg.inv(ep.lidar_to_global(tick))
    pts = [(T @ ep.lidar_to_global(tick - k * KEYFRAME_TICKS)[:, 3])[:2] for k in (2, 1, 0)]
    return np.diff(np.array(pts), axis=0).astype(np.float32)


class ConstantVelocityPolicy(WaypointPolicy):
    name = "constant velocity"

    def plan(self, ep: Episode, command: int) -> np.ndarray:
        v = history_offsets(ep, ep.tick)[-1].astype(np.float64)
        return v[None] * np.arange(1, 7)[:, None]


class ModelPolicy(WaypointPolicy):
    """An echop checkpoint in the loop. ``model`` and ``cfg`` come from ``checkpoint.load_model``. The
    ego-status MLP reads no image, so its frames carry one grey image instead of six renders (its plans are
    the same either way; tested)."""

    def __init__(self, model, cfg, name: str, plan_every: int = KEYFRAME_TICKS, command: str = "horizon",
                 pid_frame: str = "lidar"):
        super().__init__(plan_every, command, pid_frame)
        self.model, self.cfg, self.name = model.eval(), cfg, name
        self.reads_images = hasattr(model, "backbone")  # the ego-status MLP reads none
        if self.reads_images:  # each frame's image features serve three consecutive queues
            model.backbone.cache_trunk(size=4)

    def reset(self, ep: Episode) -> None:
        super().reset(ep)
        self.queue = FrameQueue(KEYFRAME_TICKS)
        self.blank: dict[str, bytes] | None = None
        if not self.reads_images:  # one grey frame of the cameras' size stands in for the renders it would ignore
            w, h = next(iter(ep.renderer.rig.values())).width, next(iter(ep.renderer.rig.values())).height
            jpeg = cv2.imencode(".jpg", np.full((h, w, 3), 128, np.uint8))[1].tobytes()
            self.blank = {cam: jpeg for cam in CAMERAS}

    def frame_info(self, ep: Episode, command: int) -> dict:
        """The info of the current tick (``planning_info``) from the simulator's state and the rendered cameras."""
        tick = ep.tick
        xy, yaw, _ = ep.ego_pose(tick)
        prev_xy, prev_yaw, _ = ep.ego_pose(tick - KEYFRAME_TICKS)
        _, h, v = ep.ego_state(tick)
        _, h_prev, _ = ep.ego_state(tick - 1)
        yaw_rate = -(h - h_prev) * SIM_HZ  # global, counter-clockwise
        lidar2ego = ep.rig[LIDAR_CHANNEL].sensor_to_ego()
        cams = {cam: (np.linalg.inv(lidar2ego) @ ep.rig[cam].sensor_to_ego(), ep.rig[cam].intrinsic) for cam in CAMERAS}
        return planning_info(f"{ep.route.route_id}-{tick}", ep.route.route_id, tick, xy, yaw, prev_xy, prev_yaw,
                             accel=ep.log["accel"][-1], speed=v, yaw_rate=yaw_rate,
                             steer=steer_feedback(ep.log["steer"][-1]), location=ep.location,
                             jpegs=self.blank or ep.render(), cams=cams, his=history_offsets(ep, tick), command=command)

    def plan(self, ep: Episode, command: int) -> np.ndarray:
        return plan_from_infos(self.model, self.cfg, self.queue.add(ep.tick, self.frame_info(ep, command)))


def planning_info(token: str, scene: str, frame_idx: int, xy: np.ndarray, yaw: float, prev_xy: np.ndarray,
                  prev_yaw: float, accel: float, speed: float, yaw_rate: float, steer: float | None, location: str,
                  jpegs: dict[str, bytes], cams: dict[str, tuple[np.ndarray, np.ndarray]], his: np.ndarray,
                  command: int) -> dict:
    """An info with the keys ``PlanningDataset`` reads (``infos.py``'s layout) for one live frame: the ego's
    rear-axle global pose now and 0.5 s earlier, its motion (longitudinal acceleration, speed, global yaw rate,
    steering-wheel angle), the encoded camera images and per camera (sensor -> LiDAR [4, 4], intrinsics [3, 3]
    for the images as encoded), the past offsets [2, 2] and the command index. Used by ``echop drive`` and
    by the Bench2Drive agent."""
    rot = yaw_rotation(yaw)
    can, lcf = ego_status(xy, yaw, prev_xy, prev_yaw, accel, speed, yaw_rate, steer, location, frame_idx)
    one_hot = np.zeros(3, np.float32)
    one_hot[command] = 1.0
    return {"token": token, "scene_token": scene, "frame_idx": frame_idx, "can_bus": can,
            "cams": {cam: {"data_path": f"<{token} {cam}>", "jpeg": jpegs[cam], "sensor2lidar_rotation": s2l[:3, :3],
                           "sensor2lidar_translation": s2l[:3, 3], "cam_intrinsic": K} for cam, (s2l, K) in cams.items()},
            "ego2global_translation": [float(xy[0]), float(xy[1]), 0.0], "ego2global_rotation": rot,
            "gt_ego_fut_trajs": np.zeros((6, 2), np.float32), "gt_ego_fut_masks": np.zeros(6, np.float32),
            "gt_ego_fut_cmd": one_hot, "gt_ego_his_trajs": np.asarray(his, np.float32),
            "gt_ego_lcf_feat": lcf, "fut_valid_flag": False}


class FrameQueue:
    """The live frames the dataset's temporal queue reads: ``spacing`` ticks apart, the last three spacings kept."""

    def __init__(self, spacing: int):
        self.spacing, self.frames = spacing, {}

    def add(self, index: int, info: dict) -> list[dict]:
        """Add the frame of tick ``index``; return the queue's frames up to it, oldest first."""
        self.frames[index] = info
        for old in [k for k in self.frames if k < index - 3 * self.spacing]:
            del self.frames[old]
        return [self.frames[index - k * self.spacing] for k in (3, 2, 1, 0) if index - k * self.spacing in self.frames]


def plan_from_infos(model, cfg, infos: list[dict]) -> np.ndarray:
    """The model's plan [6, 2] (cumulative, LiDAR frame) for the last of ``infos`` (frames 0.5 s apart,
    oldest first), through ``PlanningDataset``'s eval pipeline."""
    ds = PlanningDataset(infos, cfg.data, train=False, seed=cfg.seed, indices=[len(infos) - 1])
    device = next(model.parameters()).device
    batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in collate([ds[0]]).items()}
    with torch.no_grad():
        out = model(batch)
    return out["traj"][0].cumsum(0).double().cpu().numpy()

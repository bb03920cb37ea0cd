"""EchoP as a Bench2Drive agent (CARLA leaderboard 2.0 API; spec closed_loop.md sections 1.1-1.6, 1.8).

Run under Bench2Drive's evaluator with ``--agent=<echop>/echop/closed_loop/bench2drive_agent.py`` and
``--agent-config=<checkpoint>+<save_name>`` (or ``<options.json>+<checkpoint>+<save_name>``, the Zoo's
``config+ckpt+save_name``; the config is inside echop checkpoints, so the first part holds only agent
options: ``{"command": "roadoption" | "target", "planner": "model" | "constant_velocity", "speed_cap": null}``).

Per call (20 Hz, the network every call, as the Zoo agents do):

1. the six cameras (BGRA) -> BGR -> JPEG quality 20 -> the dataset's own decoding and resizing to the model's
   image size, as Bench2Drive's training images were stored;
2. GNSS -> metric position (CARLA's Mercator around the geo-reference solved on the first call), compass ->
   ``ego_theta = -compass + pi/2``, CARLA's y flipped (``global`` = (x, -y), right-handed);
3. can_bus from GNSS, IMU (acceleration, gyro with CARLA's sign flips) and the speedometer, in the layout the
   infos use ([7:10] acceleration, [10:13] rotation rate, [13:16] velocity; the Zoo agents use their own
   training layout, with speed at [7]); lidar2img from the rig of ``sensors()``;
4. the route planner (``RoutePlanner(4, 50)``) gives the command (6 -> 3 mapping, default (a)) and the PID's
   target point; the plan goes through Bench2Drive's PID and post-processing to a ``carla.VehicleControl``;
5. ``metric_info.json`` (the comfort metric's input) is written under ``$SAVE_PATH/<save_name>/``.

Nothing here imports CARLA at module level: the leaderboard's base class is used when it is importable, and
``carla`` only when a control is returned, so the module imports (and is tested) without CARLA.
"""

from __future__ import annotations

import json
import math
import os
from collections import deque
from pathlib import Path

import cv2
import numpy as np

from ..data.infos import CAMERAS, steer_feedback
from ..labels import roadoption_to_index
from .agents import FrameQueue, plan_from_infos, planning_info
from .pid import PIDConfig, PIDController
from .route import GeoReference, RoutePlanner, lateral_to_index

try:  # the leaderboard's base class when running under Bench2Drive
    from leaderboard.autoagents.autonomous_agent import AutonomousAgent, Track
except ImportError:  # tests, and importing the module anywhere else
    AutonomousAgent, Track = object, None

HZ = 20
KEYFRAME_TICKS = HZ // 2  # the temporal queue's 0.5 s spacing
JPEG_QUALITY = 20
CAMERA_W, CAMERA_H = 1600, 900
# id -> (x, y, z in CARLA's ego frame: x forward, y right, z up [m]; yaw [deg, clockwise]; FOV [deg]); spec 1.3
RIG = {
    "CAM_FRONT": (0.80, 0.00, 1.60, 0.0, 70.0),
    "CAM_FRONT_LEFT": (0.27, -0.55, 1.60, -55.0, 70.0),
    "CAM_FRONT_RIGHT": (0.27, 0.55, 1.60, 55.0, 70.0),
    "CAM_BACK": (-2.00, 0.00, 1.60, 180.0, 110.0),
    "CAM_BACK_LEFT": (-0.32, -0.55, 1.60, -110.0, 70.0),
    "CAM_BACK_RIGHT": (-0.32, 0.55, 1.60, 110.0, 70.0),
}
LIDAR_IN_EGO = (-0.39, 0.0, 1.84)  # nuScenes-style LiDAR axes (x right, y forward, z up)


def get_entry_point() -> str:
    return "EchoPAgent"


def intrinsic(fov_deg: float, width: int = CAMERA_W, height: int = CAMERA_H) -> np.ndarray:
    f = width / 2.0 / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def lidar_to_ego() -> np.ndarray:
    """[4, 4] LiDAR (x right, y forward, z up) -> ego (nuScenes-style: x forward, y left, z up)."""
    T = np.eye(4)
    T[:3, :3] = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = (LIDAR_IN_EGO[0], -LIDAR_IN_EGO[1], LIDAR_IN_EGO[2])
    return T


def camera_to_ego(x: float, y: float, z: float, yaw_deg: float) -> np.ndarray:
    """[4, 4] camera (OpenCV: x right, y down, z forward) -> ego (x forward, y left, z up) for a CARLA mount
    (y right, yaw clockwise)."""
    psi = -math.radians(yaw_deg)
    Rz = np.array([[math.cos(psi), -math.sin(psi), 0.0], [math.sin(psi), math.cos(psi), 0.0], [0.0, 0.0, 1.0]])
    cv_to_ego = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T = np.eye(4)
    T[:3, :3] = Rz @ cv_to_ego
    T[:3, 3] = (x, -y, z)
    return T


def camera_calibrations() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per camera: sensor -> LiDAR [4, 4] and the 1600 x 900 intrinsics [3, 3]."""
    l2e_inv = np.linalg.inv(lidar_to_ego())
    return {cam: (l2e_inv @ camera_to_ego(*RIG[cam][:4]), intrinsic(RIG[cam][4])) for cam in CAMERAS}


def jpeg_round_trip(bgra: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """A camera frame (H x W x 4 BGRA uint8) as the JPEG bytes Bench2Drive stored its training images in."""
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(bgra[:, :, :3]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding of a camera frame failed")
    return buf.tobytes()


def parse_agent_config(text: str) -> tuple[dict, str, str]:
    """``[options.json+]checkpoint[+save_name]`` -> (options, checkpoint, save_name)."""
    parts = text.split("+")
    options: dict = {}
    if len(parts) == 3 or (len(parts) == 2 and parts[0].endswith(".json")):
        options = json.loads(Path(parts[0]).read_text())
        parts = parts[1:]
    ckpt = parts[0]
    save_name = parts[1] if len(parts) > 1 else Path(ckpt).stem
    unknown = set(options) - {"command", "planner", "speed_cap", "weights"}
    if unknown:
        raise ValueError(f"agent options: unknown key(s) {', '.join(sorted(unknown))}")
    return options, ckpt, save_name


class EchoPAgent(AutonomousAgent):
    """The leaderboard agent. Under Bench2Drive the evaluator calls ``set_global_plan``, ``setup``,
    ``sensors``, then ``run_step`` every tick and ``destroy``."""

    def setup(self, path_to_conf_file: str) -> None:
        from ..checkpoint import load_model

        if Track is not None:
            self.track = Track.SENSORS
        self.options, ckpt, self.save_name = parse_agent_config(path_to_conf_file)
        self.command_mapping = self.options.get("command", "roadoption")
        if self.command_mapping not in ("roadoption", "target"):
            raise ValueError(f"agent option command must be roadoption or target (got {self.command_mapping!r})")
        self.planner = self.options.get("planner", "model")
        import torch

        self.model, self.cfg = load_model(ckpt, self.options.get("weights", "ema"),
                                          device="cuda" if torch.cuda.is_available() else "cpu")
        self.pid = PIDController(PIDConfig(speed_cap=self.options.get("speed_cap")))
        self.calibrations = camera_calibrations()
        self.step, self.initialized, self.geo, self.route_planner = -1, False, None, None
        self.poses: deque = deque(maxlen=3 * KEYFRAME_TICKS + 1)  # (lidar2global, xy, yaw) per tick
        self.queue = FrameQueue(KEYFRAME_TICKS)
        self.metric_info: dict[int, dict] = {}
        self.last_steer = 0.0
        save = os.environ.get("SAVE_PATH")
        self.save_path = Path(save) / self.save_name if save else None
        if self.save_path is not None:
            self.save_path.mkdir(parents=True, exist_ok=True)

    def sensors(self) -> list[dict]:
        out = [{"type": "sensor.camera.rgb", "x": x, "y": y, "z": z, "roll": 0.0, "pitch": 0.0, "yaw": yaw,
                "width": CAMERA_W, "height": CAMERA_H, "fov": fov, "id": cam} for cam, (x, y, z, yaw, fov) in RIG.items()]
        out += [{"type": "sensor.other.imu", "x": -1.4, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0,
                 "sensor_tick": 0.05, "id": "IMU"},
                {"type": "sensor.other.gnss", "x": -1.4, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0,
                 "sensor_tick": 0.01, "id": "GPS"},
                {"type": "sensor.speedometer", "reading_frequency": HZ, "id": "SPEED"}]
        return out

    def set_global_plan(self, global_plan_gps, global_plan_world_coord) -> None:
        """Without the leaderboard (tests) keep the plans as given; under it, its own downsampling runs."""
        if AutonomousAgent is not object:
            return super().set_global_plan(global_plan_gps, global_plan_world_coord)
        self._global_plan, self._global_plan_world_coord = global_plan_gps, global_plan_world_coord

    # ------------------------------------------------------------------------------------------ sensing
    def _init(self) -> None:
        """The Zoo's ``_init``: solve the geo-reference from the first route point's GPS and world position,
        build the route planner on the GPS route."""
        transform, _ = self._global_plan_world_coord[0]
        first = self._global_plan[0][0]
        self.geo = GeoReference.solve([first["lat"], first["lon"]], (transform.location.x, transform.location.y))
        route = [(self.geo.to_location([p["lat"], p["lon"]]), int(getattr(opt, "value", opt))) for p, opt in self._global_plan]
        self.route_planner = RoutePlanner(route, 4.0, 50.0)
        self.initialized = True

    def _lidar_to_global(self, xy: np.ndarray, yaw: float) -> np.ndarray:
        ego2g = np.eye(4)
        ego2g[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        ego2g[:2, 3] = xy
        return ego2g @ lidar_to_ego()

    def _pose_back(self, ticks: int):
        """The (lidar2global, xy, yaw) ``ticks`` ago; before the first call, extrapolated back at the current
        speed along the first heading."""
        if len(self.poses) > ticks:
            return self.poses[-1 - ticks]
        T0, xy0, yaw0 = self.poses[0]
        back = (ticks - (len(self.poses) - 1)) / HZ * self._speed
        xy = xy0 - back * np.array([math.cos(yaw0), math.sin(yaw0)])
        return self._lidar_to_global(xy, yaw0), xy, yaw0

    def run_step(self, input_data: dict, timestamp: float):
        import carla

        self.step += 1
        gps = np.asarray(input_data["GPS"][1], np.float64)
        if not self.initialized:
            self._init()
        imu = np.asarray(input_data["IMU"][1], np.float64)
        compass = float(imu[-1])
        accel, gyro = imu[:3].copy(), imu[3:6].copy()
        if math.isnan(compass):  # CARLA's compass can be NaN for a few frames
            compass, accel, gyro = 0.0, np.zeros(3), np.zeros(3)
        self._speed = speed = float(input_data["SPEED"][1]["speed"] or 0.0)
        loc = self.geo.to_location(gps)  # CARLA world x, y (y right of x)
        xy = np.array([loc[0], -loc[1]])  # right-handed global frame
        yaw = -compass + math.pi / 2  # ego_theta
        self.poses.append((self._lidar_to_global(xy, yaw), xy, yaw))
        near_node, near_command = self.route_planner.run_step(loc)
        l2g = self.poses[-1][0]
        target = (np.linalg.inv(l2g) @ np.array([near_node[0], -near_node[1], 0.0, 1.0]))[:2]
        command = roadoption_to_index(near_command) if self.command_mapping == "roadoption" else lateral_to_index(target)
        his = self._history()
        if self.planner == "constant_velocity":
            plan = his[-1].astype(np.float64)[None] * np.arange(1, 7)[:, None]
        else:
            _, prev_xy, prev_yaw = self._pose_back(KEYFRAME_TICKS)
            jpegs = {cam: jpeg_round_trip(np.asarray(input_data[cam][1])) for cam in CAMERAS}
            info = planning_info(f"b2d-{self.step}", "bench2drive-route", self.step, xy, yaw, prev_xy, prev_yaw,
                                 accel=float(accel[0]), speed=speed, yaw_rate=float(-gyro[2]),
                                 steer=steer_feedback(self.last_steer), location="carla", jpegs=jpegs, cams=self.calibrations, his=his, command=command)
            plan = plan_from_infos(self.model, self.cfg, self.queue.add(self.step, info))
        steer, throttle, brake, meta = self.pid.control(plan, speed, target)
        self.last_steer = steer
        self.last = {"plan": plan, "target": target, "command": command, "pid": meta}
        control = carla.VehicleControl()
        control.steer, control.throttle, control.brake = float(np.clip(steer, -1, 1)), float(np.clip(throttle, 0, 0.75)), \
            float(np.clip(brake, 0, 1))
        self._log_metric_info()
        return control

    def _history(self) -> np.ndarray:
        """``gt_ego_his_trajs`` [2, 2] in the current LiDAR frame."""
        T = np.linalg.inv(self.poses[-1][0])
        pts = [(T @ self._pose_back(k * KEYFRAME_TICKS)[0][:, 3])[:2] for k in (2, 1, 0)]
        return np.diff(np.array(pts), axis=0).astype(np.float32)

    def _log_metric_info(self) -> None:
        """The base class's ``get_metric_info()`` per step, dumped as ``metric_info.json`` (comfort metric)."""
        if self.save_path is None or not hasattr(self, "get_metric_info"):
            return
        self.metric_info[self.step] = self.get_metric_info()
        if self.step % 10 == 0:
            self._dump()

    def _dump(self) -> None:
        if self.save_path is not None and self.metric_info:
            (self.save_path / "metric_info.json").write_text(json.dumps(self.metric_info, indent=1))

    def destroy(self) -> None:
        self._dump()
        del self.model
        try:
            import torch

            if torch.cuda.is_available():
                torch.cuda.empty_cache()
        except ImportError:
            pass

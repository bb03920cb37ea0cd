"""Waypoints -> (steer, throttle, brake): Bench2Drive's PID controller (``team_code/pid_controller.py`` of
Bench2DriveZoo, spec closed_loop.md section 1.6), shared by the CARLA agent and ``echop drive``.

Waypoints are cumulative positions in the current LiDAR frame (x right, y forward), 0.5 s apart; the route
target point is in the same frame. Steering is CARLA's: > 0 turns right.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


class PID:
    """The Zoo's PID: "integral" is the mean of the last ``n`` errors, "derivative" the last difference
    (not divided by dt)."""

    def __init__(self, k_p: float, k_i: float, k_d: float, n: int):
        self.k_p, self.k_i, self.k_d = k_p, k_i, k_d
        self.window: deque = deque([0.0] * n, maxlen=n)

    def step(self, error: float) -> float:
        self.window.append(float(error))
        integral = float(np.mean(self.window)) if len(self.window) >= 2 else 0.0
        derivative = self.window[-1] - self.window[-2] if len(self.window) >= 2 else 0.0
        return self.k_p * error + self.k_i * integral + self.k_d * derivative


@dataclass(frozen=True)
class PIDConfig:
    """Bench2Drive's constants. ``window`` is 40 samples = 2 s at CARLA's 20 Hz; ``echop drive`` calls the
    controller at 10 Hz and passes 20 (the same 2 s)."""

    turn: tuple[float, float, float] = (0.75, 0.75, 0.3)
    speed: tuple[float, float, float] = (5.0, 0.5, 1.0)
    window: int = 40
    max_throttle: float = 0.75
    brake_speed: float = 0.4  # [m/s] plans slower than this brake
    brake_ratio: float = 1.1  # brake when speed / target speed exceeds this
    clip_delta: float = 0.25  # [m/s]
    aim_dist: float = 4.0  # [m]
    angle_thresh: float = 0.3
    dist_thresh: float = 10.0  # [m]
    speed_cap: float | None = None  # UniAD's agent: no throttle above 5 m/s; Bench2Drive's VAD and EchoP: none


def heading_error(p: np.ndarray) -> float:
    """Normalised angle of a point (x right, y forward): 0 straight ahead, +1 at 90 deg to the right."""
    return float(np.degrees(np.pi / 2 - np.arctan2(p[1], p[0])) / 90.0)


class PIDController:
    """One instance per route: its PID windows carry state from call to call."""

    def __init__(self, cfg: PIDConfig = PIDConfig()):
        self.cfg = cfg
        self.turn = PID(*cfg.turn, n=cfg.window)
        self.speed = PID(*cfg.speed, n=cfg.window)

    def control(self, waypoints: np.ndarray, speed: float, target: np.ndarray) -> tuple[float, float, float, dict]:
        """``waypoints`` [T, 2] cumulative, ``speed`` [m/s], ``target`` [2] -> steer [-1, 1], throttle
        [0, max_throttle], brake (0 or 1) after the agents' post-processing, and the controller's internals."""
        cfg = self.cfg
        wp = np.asarray(waypoints, np.float64)
        target = np.asarray(target, np.float64)
        pairs = len(wp) - 1
        desired_speed, best, aim = 0.0, 1e5, wp[0]
        for i in range(pairs):
            desired_speed += float(np.linalg.norm(wp[i + 1] - wp[i])) * 2.0 / pairs
            norm = float(np.linalg.norm((wp[i + 1] + wp[i]) / 2.0))
            if abs(cfg.aim_dist - best) > abs(cfg.aim_dist - norm):
                aim, best = wp[i], norm
        angle = heading_error(aim)
        angle_last = heading_error(wp[-1] - wp[-2])
        angle_target = heading_error(target)
        use_target = abs(angle_target) < abs(angle) or (abs(angle_target - angle_last) > cfg.angle_thresh
                                                         and target[1] < cfg.dist_thresh)
        steer = float(np.clip(self.turn.step(angle_target if use_target else angle), -1.0, 1.0))
        brake = desired_speed < cfg.brake_speed or speed / max(desired_speed, 1e-9) > cfg.brake_ratio
        delta = float(np.clip(desired_speed - speed, 0.0, cfg.clip_delta))
        throttle = float(np.clip(self.speed.step(delta), 0.0, cfg.max_throttle))
        throttle = 0.0 if brake else throttle
        brake_value = float(brake)
        # The agents' post-processing (uniad_b2d_agent.py / vad_b2d_agent.py).
        if brake_value < 0.05:
            brake_value = 0.0
        if throttle > brake_value:
            brake_value = 0.0
        if cfg.speed_cap is not None and speed > cfg.speed_cap:
            throttle = 0.0
        meta = {"desired_speed": desired_speed, "aim": aim.tolist(), "angle": angle, "angle_target": angle_target,
                "use_target": bool(use_target)}
        return steer, throttle, brake_value, meta

"""VAD/SSR planning-label conventions (spec nuscenes_format.md section 3.2).

Ego futures are the LIDAR_TOP origin's positions over the next 6 keyframes, expressed in the **current
LiDAR frame** (x right, y forward), as per-step offsets. The navigation command comes from the final
cumulative point: lateral x >= 2 m is "right", x <= -2 m is "left", otherwise "straight", one-hot in the
order [right, left, straight].
"""

from __future__ import annotations

import numpy as np
from pyquaternion import Quaternion

COMMANDS = ("right", "left", "straight")  # index order of the one-hot command
COMMAND_THRESHOLD = 2.0  # [m] lateral offset of the final waypoint
FUTURE_STEPS = 6


def vad_command(final_xy: np.ndarray) -> int:
    """Command index from the final cumulative future point [2] in the current LiDAR frame."""
    x = float(final_xy[0])
    if x >= COMMAND_THRESHOLD:
        return 0
    if x <= -COMMAND_THRESHOLD:
        return 1
    return 2


def lidar_to_global(nusc, sample: dict) -> np.ndarray:
    """[4, 4] LIDAR_TOP -> global transform of a sample's lidar keyframe."""
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    T = np.eye(4)
    T[:3, :3] = Quaternion(pose["rotation"]).rotation_matrix @ Quaternion(cs["rotation"]).rotation_matrix
    T[:3, 3] = Quaternion(pose["rotation"]).rotate(cs["translation"]) + np.array(pose["translation"])
    return T


def ego_future(nusc, sample: dict, steps: int = FUTURE_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """Per-step offsets [steps, 2] of the LiDAR origin in the current LiDAR frame, and the mask [steps].

    Past the end of the scene the position is held (offsets 0, mask 0), as VAD does."""
    T_cur = np.linalg.inv(lidar_to_global(nusc, sample))
    pos = [np.zeros(3)]
    mask = np.zeros(steps)
    s = sample
    for k in range(steps):
        if s["next"]:
            s = nusc.get("sample", s["next"])
            p = T_cur @ lidar_to_global(nusc, s)[:, 3]
            pos.append(p[:3])
            mask[k] = 1.0
        else:
            pos.append(pos[-1])
    pos = np.array(pos)[:, :2]
    return np.diff(pos, axis=0), mask

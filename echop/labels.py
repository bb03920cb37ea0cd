"""VAD/SSR planning-label conventions (spec nuscenes_format.md section 3.2).

Ego futures are the LIDAR_TOP origin's positions over the next 6 keyframes, expressed in the **current
LiDAR frame** (x right, y forward), as per-step offsets. The navigation command comes from the final
cumulative point: lateral x >= 2 m is "right", x <= -2 m is "left", otherwise "straight", one-hot in the
order [right, left, straight]. CARLA's route options (``RoadOption``, Bench2Drive's ``command_near``) map
onto the same three commands (``roadoption_to_index``), for the Bench2Drive reader and agent alike.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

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


class RoadOption(IntEnum):
    """CARLA's high-level route commands (``agents.navigation.local_planner.RoadOption``)."""

    VOID = -1
    LEFT = 1
    RIGHT = 2
    STRAIGHT = 3
    LANEFOLLOW = 4
    CHANGELANELEFT = 5
    CHANGELANERIGHT = 6


def roadoption_to_index(option: int) -> int:
    """Mapping (a): a CARLA RoadOption value -> the command index (0 right, 1 left, 2 straight)."""
    option = int(option)
    if option in (RoadOption.LEFT, RoadOption.CHANGELANELEFT):
        return 1
    if option in (RoadOption.RIGHT, RoadOption.CHANGELANERIGHT):
        return 0
    if option in (RoadOption.VOID, RoadOption.STRAIGHT, RoadOption.LANEFOLLOW):
        return 2
    raise ValueError(f"unknown RoadOption value {option}; CARLA's are -1 and 1..6")

"""VAD/SSR planning-label conventions (spec nuscenes_format.md section 3.2).

Ego futures are the LIDAR_TOP origin's positions over the next 6 keyframes, expressed in the **current
LiDAR frame** (x right, y forward), as per-step offsets. The navigation command comes from the final
cumulative point: lateral x >= 2 m is "right", x <= -2 m is "left", otherwise "straight", one-hot in the
order [right, left, straight].
"""

from __future__ import annotations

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

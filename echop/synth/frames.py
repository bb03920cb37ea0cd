"""Coordinate frames of the synthetic world and the nuScenes sensor rig.

Frames used here (all metres, radians):

* ``world``  -- highway-env's simulation frame: x right, **y down** (screen convention), heading
  positive clockwise seen from above. Vehicle positions are box centres.
* ``global`` -- the nuScenes map frame of one location: x east, y north, z up, yaw counter-clockwise.
  A road network is placed in its location's canvas at a ``Tile`` offset:
  ``X = x + ox``, ``Y = oy - y``, ``yaw = -heading``. Flipping y and negating the heading keeps the
  picture (and right-hand traffic) unchanged; it only changes the handedness of the numbers.
* ``ego``    -- nuScenes ego frame: x forward, y left, z up, origin at the rear axle on the ground.
* ``sensor`` -- each ``calibrated_sensor`` (sensor -> ego). Cameras follow OpenCV (x right, y down,
  z forward); LIDAR_TOP has x right, y forward, z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pyquaternion import Quaternion

# The ego car (a Renault Zoe, as in nuScenes; VAD/SSR use 4.084 x 1.85 for collisions).
EGO_LENGTH = 4.084
EGO_WIDTH = 1.85
EGO_HEIGHT = 1.56
# Rear axle sits this far behind the box centre along the heading (wheelbase 2.59 m, front overhang 0.78 m).
EGO_CENTER_TO_REAR_AXLE = EGO_LENGTH / 2 - 0.80

CAMERA_CHANNELS = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
LIDAR_CHANNEL = "LIDAR_TOP"

# Typical nuScenes calibration (spec nuscenes_format.md, section 2.2), for 1600 x 900 images:
# channel -> (translation xyz in ego [m], rotation wxyz sensor->ego, f, cx, cy).
NUSCENES_RIG_1600 = {
    "CAM_FRONT": ((1.70079, 0.01595, 1.51096), (0.49980, -0.50303, 0.49978, -0.49737), 1266.417, 816.267, 491.507),
    "CAM_FRONT_RIGHT": ((1.55085, -0.49340, 1.49575), (0.20603, -0.20269, 0.68245, -0.67136), 1260.847, 807.968, 495.334),
    "CAM_FRONT_LEFT": ((1.52388, 0.49463, 1.50933), (0.67573, -0.67363, 0.21214, -0.21123), 1272.598, 826.615, 479.752),
    "CAM_BACK": ((0.02833, 0.00345, 1.57910), (0.50379, -0.49740, -0.49419, 0.50455), 809.221, 829.220, 481.778),
    "CAM_BACK_LEFT": ((1.03569, 0.48480, 1.59097), (0.69242, -0.70316, -0.11648, 0.11203), 1256.741, 792.113, 492.776),
    "CAM_BACK_RIGHT": ((1.01488, -0.48057, 1.56240), (0.12281, -0.13240, -0.70043, 0.69050), 1259.514, 807.253, 501.196),
}
LIDAR_TRANSLATION = (0.943713, 0.0, 1.84023)
LIDAR_ROTATION = (0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817)

# Camera exposure times relative to the LIDAR_TOP keyframe [s]: the cameras fire as the spinning lidar
# sweeps past them (clockwise from the front), as on the real car.
CAMERA_TIME_OFFSETS = {
    "CAM_FRONT": 0.012,
    "CAM_FRONT_RIGHT": 0.020,
    "CAM_BACK_RIGHT": 0.029,
    "CAM_BACK": 0.037,
    "CAM_BACK_LEFT": 0.045,
    "CAM_FRONT_LEFT": 0.004,
}


@dataclass(frozen=True)
class Tile:
    """Where one road network sits inside its location's map canvas (world -> global)."""

    ox: float
    oy: float

    def to_global(self, xy_world: np.ndarray) -> np.ndarray:
        """[..., 2] world xy -> [..., 2] global xy."""
        xy_world = np.asarray(xy_world, dtype=np.float64)
        return np.stack([xy_world[..., 0] + self.ox, self.oy - xy_world[..., 1]], axis=-1)

    @staticmethod
    def yaw(heading_world: np.ndarray | float) -> np.ndarray | float:
        """World heading (clockwise) -> global yaw (counter-clockwise)."""
        return -np.asarray(heading_world) if isinstance(heading_world, np.ndarray) else -heading_world


@dataclass(frozen=True)
class Calibration:
    """One ``calibrated_sensor`` record: sensor -> ego, plus the intrinsics for a camera."""

    channel: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # w, x, y, z
    intrinsic: np.ndarray | None  # [3, 3] for cameras, None for the lidar
    width: int = 0
    height: int = 0

    def sensor_to_ego(self) -> np.ndarray:
        """[4, 4] homogeneous transform sensor -> ego."""
        T = np.eye(4)
        T[:3, :3] = Quaternion(self.rotation).rotation_matrix
        T[:3, 3] = self.translation
        return T


def pose_matrix(xy: np.ndarray, yaw: float, z: float = 0.0) -> np.ndarray:
    """[4, 4] transform of a flat pose (e.g. ego -> global)."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (xy[0], xy[1], z)
    return T


def ego_pose_from_center(center_global: np.ndarray, yaw: float) -> np.ndarray:
    """Rear-axle (ego origin) position from the box centre of the ego car, both global xy."""
    return center_global - EGO_CENTER_TO_REAR_AXLE * np.array([np.cos(yaw), np.sin(yaw)])


def make_rig(width: int, height: int, rng: np.random.Generator | None = None, jitter_deg: float = 0.0,
             jitter_m: float = 0.0) -> dict[str, Calibration]:
    """The six-camera + LIDAR_TOP rig for images of ``width x height``.

    Intrinsics are the 1600 x 900 values scaled to the output size. ``jitter_deg`` / ``jitter_m`` add a
    small per-scene perturbation of each camera's mounting (what a real re-calibration would show);
    the perturbed values are what gets written to ``calibrated_sensor.json`` and used for rendering.
    """
    sx, sy = width / 1600.0, height / 900.0
    rig: dict[str, Calibration] = {}
    for channel in CAMERA_CHANNELS:
        t, q, f, cx, cy = NUSCENES_RIG_1600[channel]
        q = Quaternion(q).normalised
        t = np.array(t, dtype=np.float64)
        if rng is not None and (jitter_deg > 0 or jitter_m > 0):
            axis = rng.normal(size=3)
            delta = Quaternion(axis=axis / np.linalg.norm(axis), degrees=float(rng.uniform(0, jitter_deg)))
            q = (delta * q).normalised
            t = t + rng.uniform(-jitter_m, jitter_m, size=3)
        K = np.array([[f * sx, 0.0, cx * sx], [0.0, f * sy, cy * sy], [0.0, 0.0, 1.0]])
        rig[channel] = Calibration(channel, tuple(float(v) for v in np.round(t, 6)),
                                   tuple(float(v) for v in np.round(q.elements, 9)), np.round(K, 4), width, height)
    rig[LIDAR_CHANNEL] = Calibration(LIDAR_CHANNEL, LIDAR_TRANSLATION, LIDAR_ROTATION, None)
    return rig

"""Mirrored samples: the sample's world reflected left to right, a training augmentation (``data.mirror``).

A mirrored sample is what the sensors would record in the world's mirror image, so that every left turn
of the training set also appears as a right turn and every scene as a second, unseen one. The reflection
is exact, for every frame of the sample (the temporal queue and the world model's future frame):

* ``lidar`` frame (x right, y forward): x -> -x. ``ego`` frame (x forward, y left): y -> -y. ``global``
  frame: X -> -X, so a heading ``yaw`` becomes ``pi - yaw``.
* Cameras: camera slot ``CAM_*_LEFT`` holds the horizontally flipped image of ``CAM_*_RIGHT`` and the
  reverse (``CAM_FRONT`` and ``CAM_BACK`` their own, flipped). A pixel (u, v) of the source camera moves
  to (W - u, v), so the slot's ``lidar2img`` is ``F @ lidar2img_source @ M_lidar``: a mirrored point
  projects where the original point's content now lies.
* can_bus (``absolute_can_bus``, before the temporal deltas): the global position and orientation are
  reflected, the ego-frame acceleration and velocity lose their lateral sign, the rotation rate (a
  pseudo-vector) becomes (-w_x, w_y, -w_z), and the yaw ``pi - yaw``. The deltas between frames follow
  (without ``data.wrap_yaw_delta`` the yaw delta jumps by 360 deg where the mirrored heading crosses 0, as
  BEVFormer's does wherever a heading crosses 0).
* Labels: the trajectories' x (lateral) changes sign, the command swaps right and left, and
  ``ego_lcf_feat`` = (vx, vy, ax, ay, w, length, width, v0, kappa) becomes (vx, -vy, ax, -ay, -w, length,
  width, v0, -kappa) (its velocity uses the global yaw, VAD's quirk: under X -> -X that keeps vx).
* The drivable-area target is the original's at the reflected cell centres.

The synthetic world and nuScenes drive on the right; their mirror image drives on the left. That is the
price of the augmentation: a mirrored sample shows a right-hand-traffic rule broken (docs/cameras.md).
"""

from __future__ import annotations

import numpy as np
from pyquaternion import Quaternion

from .infos import CAMERAS

# the camera whose image a slot holds in the mirrored sample
SOURCE_CAMERA = {cam: cam.replace("LEFT", "RIGHT") if "LEFT" in cam else cam.replace("RIGHT", "LEFT") for cam in CAMERAS}
M_LIDAR = np.diag([-1.0, 1.0, 1.0, 1.0])  # lidar frame, x right: the reflection in homogeneous coordinates
M_EGO = np.diag([1.0, -1.0, 1.0])  # ego frame, y left
M_GLOBAL = np.diag([-1.0, 1.0, 1.0])  # global frame: X -> -X


def mirror_lidar2img(l2i: np.ndarray, width: int) -> np.ndarray:
    """[4, 4] lidar2img of the source camera, image ``width`` pixels wide -> the mirrored slot's: the
    reflected point [-x, y, z] lands at u' = width - u, with the same depth (homogeneous [u d, v d, d, 1])."""
    flip = np.eye(4)
    flip[0, 0], flip[0, 2] = -1.0, float(width)
    return flip @ l2i @ M_LIDAR


def mirror_can_bus(can: np.ndarray) -> np.ndarray:
    """[18] absolute can_bus (``absolute_can_bus``: global pose [0:7], ego-frame acceleration [7:10], rotation
    rate [10:13] and velocity [13:16], yaw [16] rad and [17] deg in [0, 360)) of the mirrored frame."""
    out = np.array(can, dtype=np.float64)
    out[0] = -out[0]
    R = Quaternion(out[3:7]).rotation_matrix
    out[3:7] = Quaternion(matrix=M_GLOBAL @ R @ M_EGO, atol=1e-6).elements
    out[8], out[14] = -out[8], -out[14]  # lateral acceleration and velocity
    out[10], out[12] = -out[10], -out[12]  # roll and yaw rate
    yaw = (180.0 - out[17]) % 360.0
    out[16], out[17] = yaw / 180 * np.pi, yaw
    return out


def mirror_labels(fut: np.ndarray, his: np.ndarray, cmd: np.ndarray, lcf: np.ndarray) -> tuple[np.ndarray, ...]:
    """Planning labels of the mirrored sample: ``gt_ego_fut_trajs`` [6, 2] and ``gt_ego_his_trajs`` [2, 2]
    (lidar frame, x right), ``gt_ego_fut_cmd`` [3] ([right, left, straight]) and ``gt_ego_lcf_feat`` [9]."""
    fut, his, lcf = np.array(fut, np.float32), np.array(his, np.float32), np.array(lcf, np.float32)
    fut[:, 0], his[:, 0] = -fut[:, 0], -his[:, 0]
    cmd = np.asarray(cmd, np.float32)[[1, 0, 2]]
    lcf[[1, 3, 4, 8]] = -lcf[[1, 3, 4, 8]]
    return fut, his, cmd, lcf

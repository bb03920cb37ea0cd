"""A coarse LIDAR_TOP scan: 32 beams (the HDL-32E elevation fan of nuScenes) ray-cast against the flat
ground and boxes: the vehicles, and the poles, light heads and sign plates of a junction's signals. Output follows ``.pcd.bin``: float32 (x, y, z, intensity, ring) in the
LIDAR_TOP frame (x right, y forward, z up)."""

from __future__ import annotations

import numpy as np

ELEVATIONS = np.radians(np.linspace(-30.67, 10.67, 32))
MAX_RANGE = 70.0  # [m]


def ray_directions(azimuth_step_deg: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions [R, 3] in the lidar frame and their ring (beam) index [R]."""
    az = np.radians(np.arange(0.0, 360.0, azimuth_step_deg))
    el, a = np.meshgrid(ELEVATIONS, az, indexing="ij")
    d = np.stack([np.cos(el) * np.sin(a), np.cos(el) * np.cos(a), np.sin(el)], axis=-1).reshape(-1, 3)
    ring = np.repeat(np.arange(len(ELEVATIONS)), len(az))
    return d, ring


def scan(lidar_to_global: np.ndarray, boxes: list[tuple[np.ndarray, float, tuple[float, float, float]]],
         rng: np.random.Generator, directions: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast one sweep.

    :param lidar_to_global: [4, 4] pose of the sensor.
    :param boxes: (centre [3] global, yaw, (length, width, height)) per vehicle.
    :return: points [N, 5] float32 in the lidar frame, and the number of points on each box [B].
    """
    d_l, ring = directions
    R, o = lidar_to_global[:3, :3], lidar_to_global[:3, 3]
    d = d_l @ R.T  # [R, 3] global directions
    t = np.full(len(d), np.inf)
    hit = np.full(len(d), -1)
    down = d[:, 2] < -1e-6
    t[down] = -o[2] / d[down, 2]  # ground plane z = 0
    for k, (center, yaw, (l, w, h)) in enumerate(boxes):
        if np.linalg.norm(center[:2] - o[:2]) > MAX_RANGE + l:
            continue
        c, s = np.cos(-yaw), np.sin(-yaw)
        Rb = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        ob = Rb @ (o - center)
        db = d @ Rb.T
        half = np.array([l / 2, w / 2, h / 2])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - ob) / db
            t2 = (half - ob) / db
        t_near = np.nanmax(np.minimum(t1, t2), axis=1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=1)
        ok = (t_near <= t_far) & (t_near > 0.5) & (t_near < t)
        t[ok] = t_near[ok]
        hit[ok] = k
    valid = t < MAX_RANGE
    t = t[valid] + rng.normal(0.0, 0.02, size=int(valid.sum()))
    pts = d_l[valid] * t[:, None]
    intensity = np.where(hit[valid] >= 0, rng.uniform(20, 80, size=len(t)), rng.uniform(2, 15, size=len(t)))
    cloud = np.concatenate([pts, intensity[:, None], ring[valid, None].astype(np.float64)], axis=1).astype(np.float32)
    counts = np.bincount(hit[valid][hit[valid] >= 0], minlength=len(boxes))
    return cloud, counts

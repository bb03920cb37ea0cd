"""Open-loop planning metrics: L2 and collision rate at 1/2/3 s under the VAD and the UniAD protocols
(spec metrics.md). Frame: the current LiDAR frame, x right, y forward, metres; trajectories are
cumulative positions of the LiDAR origin at 0.5 s steps.

* **VAD protocol**: per sample, the mean over steps 0 .. 2k-1; then the mean over valid samples.
* **UniAD protocol as SSR/EchoP compute it**: per sample, the value at step 2k-1; same samples.
* A sample is valid iff all 6 future steps exist (``gt_mask`` all ones); others are dropped.
* Collision: STP3/VAD occupancy (200 x 200 cells of 0.5 m, y flipped, corners rounded half-to-even,
  ``cv2.fillPoly``) of the GT agents' future boxes; the ego is the fixed 32-cell footprint, shifted
  0.5 m forward and axis-aligned, cells clipped onto the grid border. A step counts when the planned
  waypoint collides and the GT waypoint does not. Categories are resolved by **name** (all pedestrian
  sub-classes and all vehicle classes of the lidarseg list), never by file order.

``score`` input (an ``.npz``): ``pred_traj`` [N, 6, 2], ``gt_traj`` [N, 6, 2], ``gt_mask`` [N, 6],
``agent_fut_box`` [N, 6, A, 5] (x, y, yaw counter-clockwise from +x, length, width at each future step),
``agent_fut_mask`` [N, 6, A], ``agent_category`` [N, A] (nuScenes names, '' for padding).
"""

from __future__ import annotations

import cv2
import numpy as np

from .errors import InputError

STEPS = 6
HORIZONS = {"1s": 2, "2s": 4, "3s": 6}  # number of 0.5 s steps
GRID, RES, BX = 200, 0.5, -49.75
EGO_FORWARD_CELLS = np.arange(97, 105)  # a: 8 cells (4.084 m long, 0.5 m ahead of the LiDAR)
EGO_LATERAL_CELLS = np.arange(98, 102)  # b: 4 cells (1.85 m wide)
COLLISION_CATEGORIES = frozenset({
    "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility", "human.pedestrian.police_officer", "human.pedestrian.stroller",
    "human.pedestrian.wheelchair", "vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.car",
    "vehicle.construction", "vehicle.emergency.ambulance", "vehicle.emergency.police", "vehicle.motorcycle",
    "vehicle.trailer", "vehicle.truck"})
SHAPES = {"pred_traj": ("N", 6, 2), "gt_traj": ("N", 6, 2), "gt_mask": ("N", 6), "agent_fut_box": ("N", 6, "A", 5),
          "agent_fut_mask": ("N", 6, "A"), "agent_category": ("N", "A")}


def validate(data: dict) -> dict[str, np.ndarray]:
    """Check keys, shapes and finiteness; raise ``ValueError`` naming the offending key."""
    missing = [k for k in SHAPES if k not in data]
    if missing:
        raise InputError(f"missing key(s) {', '.join(missing)}; expected {', '.join(SHAPES)}")
    out = {k: np.asarray(data[k]) for k in SHAPES}
    dims: dict[str, int] = {}
    for key, shape in SHAPES.items():
        arr = out[key]
        if arr.ndim != len(shape):
            raise InputError(f"{key} has shape {arr.shape}; expected {shape}")
        for size, want in zip(arr.shape, shape):
            if isinstance(want, str):
                if dims.setdefault(want, size) != size:
                    raise InputError(f"{key} has shape {arr.shape}: {want} = {size} disagrees with {dims[want]} elsewhere")
            elif size != want:
                raise InputError(f"{key} has shape {arr.shape}; expected {shape}")
        if key != "agent_category" and not np.isfinite(arr.astype(np.float64)).all():
            raise InputError(f"{key} contains NaN or inf values")
    return out


def occupancy(boxes: np.ndarray, mask: np.ndarray, categories: np.ndarray) -> np.ndarray:
    """GT occupancy [6, 200, 200] (uint8) from future boxes [6, A, 5], mask [6, A] and names [A]."""
    occ = np.zeros((STEPS, GRID, GRID), np.uint8)
    counted = np.array([c in COLLISION_CATEGORIES for c in categories], dtype=bool)
    for t in range(STEPS):
        for a in np.nonzero(counted & (mask[t] > 0))[0]:
            x, y, yaw, length, width = boxes[t, a].astype(np.float32)
            local = np.array([[length / 2, width / 2], [-length / 2, width / 2], [-length / 2, -width / 2],
                              [length / 2, -width / 2]], np.float32)
            c, s = np.cos(yaw), np.sin(yaw)
            corners = local @ np.array([[c, s], [-s, c]], np.float32) + np.array([x, y], np.float32)
            cols = (corners[:, 0] - BX + RES / 2) / RES
            rows = (-corners[:, 1] - BX + RES / 2) / RES  # y flipped: up in the image is forward
            pts = np.stack([np.round(cols), np.round(rows)], -1).astype(np.int32)
            cv2.fillPoly(occ[t], [pts], 1)
    return occ


def box_collisions(traj: np.ndarray, occ: np.ndarray) -> np.ndarray:
    """[6] bool: does the ego footprint at each waypoint of ``traj`` [6, 2] touch the occupancy?"""
    out = np.zeros(STEPS, dtype=bool)
    for t in range(STEPS):
        x2 = np.float64(np.float32(traj[t, 0]) / np.float32(RES))
        y2 = np.float64(np.float32(traj[t, 1]) / np.float32(RES))
        rows = np.clip((GRID - (y2 + EGO_FORWARD_CELLS)).astype(np.int64), 0, GRID - 1)  # int() truncates
        cols = np.clip((x2 + EGO_LATERAL_CELLS).astype(np.int64), 0, GRID - 1)
        out[t] = bool(occ[t][rows[:, None], cols[None, :]].any())
    return out


def per_step(data: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-sample, per-step L2 [N, 6], counted collisions [N, 6] and the validity [N]."""
    d = validate(data)
    N = len(d["pred_traj"])
    l2 = np.linalg.norm(d["pred_traj"].astype(np.float32) - d["gt_traj"].astype(np.float32), axis=-1)
    col = np.zeros((N, STEPS), dtype=bool)
    valid = (d["gt_mask"] > 0).all(-1)
    for i in np.nonzero(valid)[0]:
        occ = occupancy(d["agent_fut_box"][i], d["agent_fut_mask"][i], d["agent_category"][i])
        col[i] = box_collisions(d["pred_traj"][i], occ) & ~box_collisions(d["gt_traj"][i], occ)
    return l2, col, valid


def aggregate(l2: np.ndarray, col: np.ndarray, valid: np.ndarray) -> dict:
    """Both protocols from per-step values; L2 in m, CR in %. ``collisions`` gives each CR's counts as
    [colliding, scored]: samples colliding at the horizon step (UniAD), colliding (sample, step) pairs
    up to the horizon (VAD), so that a 0 % rate can be read against how much was scored."""
    l2, col = l2[valid], col[valid].astype(np.float64)
    out = {"num_samples": int(valid.sum())}
    for name in ("vad", "uniad"):
        res = {"L2": {}, "CR": {}, "collisions": {}}
        for h, n in HORIZONS.items():
            if name == "vad":
                l2_h, cr_h, hits = l2[:, :n].mean(-1), col[:, :n].mean(-1), col[:, :n]
            else:
                l2_h, cr_h, hits = l2[:, n - 1], col[:, n - 1], col[:, n - 1]
            res["L2"][h] = float(l2_h.mean()) if len(l2_h) else float("nan")
            res["CR"][h] = 100.0 * float(cr_h.mean()) if len(cr_h) else float("nan")
            res["collisions"][h] = [int(hits.sum()), int(hits.size)]
        for k in ("L2", "CR"):
            res[k]["avg"] = float(np.mean([res[k][h] for h in HORIZONS]))
        out[name] = res
    return out


def score(data: dict) -> dict:
    """The metric for one prediction file (see the module docstring); a file with no scorable sample is an
    ``InputError``, not a table of NaNs."""
    l2, col, valid = per_step(data)
    if not valid.any():
        raise InputError(f"no sample has all {l2.shape[1]} GT steps (gt_mask all 1): nothing to score")
    return aggregate(l2, col, valid)


def markdown_table(rows: dict[str, dict]) -> str:
    """Rows named like the paper's open-loop table: L2 (m) and CR (%) at 1s/2s/3s/Avg per protocol."""
    head = "| method | protocol | L2 1s | L2 2s | L2 3s | L2 avg | CR 1s | CR 2s | CR 3s | CR avg |"
    lines = [head, "|" + "---|" * 10]
    for method, res in rows.items():
        for proto, label in (("uniad", "UniAD (at step)"), ("vad", "VAD (average)")):
            r = res[proto]
            vals = [f"{r['L2'][h]:.2f}" for h in (*HORIZONS, "avg")] + [f"{r['CR'][h]:.2f}" for h in (*HORIZONS, "avg")]
            lines.append(f"| {method} | {label} | " + " | ".join(vals) + " |")
    return "\n".join(lines)

"""Figures: the BEV view of the paper's Fig. 3 and a camera mosaic with the plan projected into the images.

BEV (current LiDAR frame, x right, y forward): map vectors from the dataset's map, the ego in green,
other agents as red boxes, the GT trajectory (black, dashed), the planned one (blue) and optionally a
second model's (orange), and the command. Camera mosaic: the six images with the planned waypoints
projected onto the ground (z = ground height in the LiDAR frame) with each camera's ``lidar2img``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .data.dataset import lidar2img  # noqa: E402
from .errors import InputError  # noqa: E402
from .data.infos import CAMERAS, EGO_LENGTH, EGO_WIDTH, PC_RANGE  # noqa: E402
from .labels import COMMANDS  # noqa: E402

TRAJ_BGR = (255, 0, 255)  # magenta: not used by the synthetic world's palette for roads
MAP_COLOURS = {"divider": "#e08f00", "ped_crossing": "#2b8cbe", "boundary": "#555555"}


def _box(x, y, w, l, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    pts = np.array([[l / 2, w / 2], [-l / 2, w / 2], [-l / 2, -w / 2], [l / 2, -w / 2], [l / 2, w / 2]])
    return pts @ np.array([[c, s], [-s, c]]) + (x, y)


def bev_figure(info: dict, plan: np.ndarray, path: str | Path, second: np.ndarray | None = None,
               labels: tuple[str, str] = ("EchoP", "SSR")) -> None:
    """``plan`` / ``second``: cumulative positions [6, 2] in the LiDAR frame."""
    fig, ax = plt.subplots(figsize=(4, 7), dpi=100)
    for vec in info.get("map_vectors", []):
        ax.plot(vec["pts"][:, 0], vec["pts"][:, 1], color=MAP_COLOURS.get(vec["cls_name"], "grey"), lw=1)
    ego = _box(0.0, 0.5, EGO_WIDTH, EGO_LENGTH, np.pi / 2)
    ax.fill(ego[:, 0], ego[:, 1], color="#2ca02c")
    for b in np.asarray(info["gt_boxes"]).reshape(-1, 7):
        poly = _box(b[0], b[1], b[3], b[4], -b[6] - np.pi / 2)
        ax.plot(poly[:, 0], poly[:, 1], color="#d62728", lw=1.2)
    gt = np.cumsum(info["gt_ego_fut_trajs"], axis=0)
    ax.plot(gt[:, 0], gt[:, 1], "k--", marker="o", ms=3, label="GT")
    ax.plot(plan[:, 0], plan[:, 1], color="#1f77b4", marker="o", ms=3, label=labels[0])
    if second is not None:
        ax.plot(second[:, 0], second[:, 1], color="#ff7f0e", marker="o", ms=3, label=labels[1])
    ax.set_xlim(PC_RANGE[0], PC_RANGE[3]), ax.set_ylim(PC_RANGE[1], PC_RANGE[4]), ax.set_aspect("equal")
    ax.set_title(f"command: {COMMANDS[int(np.argmax(info['gt_ego_fut_cmd']))]}")
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def project_plan(info: dict, plan: np.ndarray, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [6, 2] of the planned waypoints on the ground in ``camera`` and a mask of those in front."""
    ground_z = -float(info["lidar2ego_translation"][2])
    pts = np.concatenate([plan, np.full((len(plan), 1), ground_z), np.ones((len(plan), 1))], axis=1)
    uvw = pts @ lidar2img(info["cams"][camera], (1.0, 1.0)).T
    front = uvw[:, 2] > 0.5
    return uvw[:, :2] / np.maximum(uvw[:, 2:3], 1e-6), front


def camera_mosaic(info: dict, plan: np.ndarray, path: str | Path) -> dict[str, np.ndarray]:
    """Six images (2 x 3, nuScenes layout) with the plan drawn; returns the drawn pixels per camera."""
    layout = [["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"], ["CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]]
    drawn, rows = {}, []
    for row in layout:
        imgs = []
        for cam in row:
            img = cv2.imread(info["cams"][cam]["data_path"])
            uv, front = project_plan(info, plan, cam)
            pts = np.round(uv[front]).astype(np.int32)
            inside = pts[(pts[:, 0] >= 0) & (pts[:, 0] < img.shape[1]) & (pts[:, 1] >= 0) & (pts[:, 1] < img.shape[0])]
            if len(pts) > 1:
                cv2.polylines(img, [pts], False, TRAJ_BGR, 2)
            for p in inside:
                cv2.circle(img, tuple(int(v) for v in p), 3, TRAJ_BGR, -1)
            drawn[cam] = inside
            imgs.append(img)
        rows.append(np.concatenate(imgs, axis=1))
    cv2.imwrite(str(path), np.concatenate(rows, axis=0))
    return drawn


def visualize(checkpoint: str, infos_path: str, out_dir: str, samples: list[int], second: str | None = None) -> list[Path]:
    """Plan with one (or two) checkpoints on the chosen samples and write their BEV figure and camera mosaic."""
    import torch

    from .config import from_dict
    from .data.dataset import PlanningDataset, collate
    from .data.infos import load_infos
    from .train import build_model, load_checkpoint

    infos, _ = load_infos(infos_path)
    models = []
    for ckpt in [checkpoint] + ([second] if second else []):
        state = load_checkpoint(ckpt)
        cfg = from_dict(state["config"])
        model = build_model(cfg)
        model.load_state_dict(state["ema"])
        models.append((model.eval(), PlanningDataset(infos, cfg.data, train=False)))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for i in samples:
        if not 0 <= i < len(infos):
            raise InputError(f"sample index {i} out of range (0..{len(infos) - 1})")
        with torch.no_grad():
            plans = [m(collate([ds[i]]))["traj"][0].cumsum(0).numpy() for m, ds in models]
        bev_figure(infos[i], plans[0], out / f"bev_{i:05d}.png", second=plans[1] if len(plans) > 1 else None)
        camera_mosaic(infos[i], plans[0], out / f"cams_{i:05d}.png")
        written += [out / f"bev_{i:05d}.png", out / f"cams_{i:05d}.png"]
    return written

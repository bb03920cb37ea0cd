"""Figures: the BEV view of the paper's Fig. 3 and a camera mosaic with the plan projected into the images.

BEV (current LiDAR frame, x right, y forward): map vectors from the dataset's map (stop lines thick, in
their light's state at the keyframe: red, amber, green; dark red for a stop sign), the ego in green,
other agents as red boxes, the GT trajectory (black, dashed), the planned one (blue) and optionally a
second model's (orange), and the command. Camera mosaic: the six images with the planned waypoints
projected onto the ground (z = ground height in the LiDAR frame) with each camera's ``lidar2img``.
Scene animation: a GIF at 2 Hz of the BEV figure beside CAM_FRONT, keyframe by keyframe.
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
from .data.infos import EGO_LENGTH, EGO_WIDTH, PC_RANGE  # noqa: E402
from .labels import COMMANDS  # noqa: E402

TRAJ_BGR = (255, 0, 255)  # magenta: not used by the synthetic world's palette for roads
MAP_COLOURS = {"divider": "#e08f00", "ped_crossing": "#2b8cbe", "boundary": "#555555"}
SIGNAL_COLOURS = {"red": "#e41a1c", "yellow": "#ffbf00", "green": "#2ca02c", "stop": "#8b0000", "unknown": "#999999"}


def _box(x, y, w, l, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    pts = np.array([[l / 2, w / 2], [-l / 2, w / 2], [-l / 2, -w / 2], [l / 2, -w / 2], [l / 2, w / 2]])
    return pts @ np.array([[c, s], [-s, c]]) + (x, y)


def bev_figure(info: dict, plan: np.ndarray, path, second: np.ndarray | None = None,
               labels: tuple[str, str] = ("EchoP", "SSR")) -> None:
    """``plan`` / ``second``: cumulative positions [6, 2] in the LiDAR frame; ``path``: a file name or a binary file."""
    fig, ax = plt.subplots(figsize=(4, 7), dpi=100)
    for vec in info.get("map_vectors", []):
        if vec["cls_name"] == "stop_line":  # a stop line in its light's state (dark red: a stop sign)
            ax.plot(vec["pts"][:, 0], vec["pts"][:, 1], color=SIGNAL_COLOURS[vec["state"]], lw=4, solid_capstyle="butt")
            continue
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
    fig.savefig(path, format="png")
    plt.close(fig)


def project_plan(info: dict, plan: np.ndarray, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [6, 2] of the planned waypoints on the ground in ``camera`` and a mask of those in front."""
    ground_z = -float(info["lidar2ego_translation"][2])
    pts = np.concatenate([plan, np.full((len(plan), 1), ground_z), np.ones((len(plan), 1))], axis=1)
    uvw = pts @ lidar2img(info["cams"][camera], (1.0, 1.0)).T
    front = uvw[:, 2] > 0.5
    return uvw[:, :2] / np.maximum(uvw[:, 2:3], 1e-6), front


def draw_plan(img: np.ndarray, info: dict, plan: np.ndarray, camera: str) -> np.ndarray:
    """Draw the plan into ``img`` (BGR, the camera's full-size image) in place; returns the waypoint pixels drawn."""
    uv, front = project_plan(info, plan, camera)
    pts = np.round(uv[front]).astype(np.int32)
    inside = pts[(pts[:, 0] >= 0) & (pts[:, 0] < img.shape[1]) & (pts[:, 1] >= 0) & (pts[:, 1] < img.shape[0])]
    if len(pts) > 1:
        cv2.polylines(img, [pts], False, TRAJ_BGR, 2)
    for p in inside:
        cv2.circle(img, tuple(int(v) for v in p), 3, TRAJ_BGR, -1)
    return inside


def read_image(path: str) -> np.ndarray:
    img = cv2.imread(path)
    if img is None:
        raise InputError(f"image {path} is missing or unreadable; check the dataroot the infos were built from")
    return img


def camera_mosaic(info: dict, plan: np.ndarray, path: str | Path) -> dict[str, np.ndarray]:
    """Six images (2 x 3, nuScenes layout) with the plan drawn; returns the drawn pixels per camera."""
    layout = [["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"], ["CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]]
    drawn, rows = {}, []
    for row in layout:
        imgs = []
        for cam in row:
            img = read_image(info["cams"][cam]["data_path"])
            drawn[cam] = draw_plan(img, info, plan, cam)
            imgs.append(img)
        rows.append(np.concatenate(imgs, axis=1))
    cv2.imwrite(str(path), np.concatenate(rows, axis=0))
    return drawn


def load_infos_for(data: str, out: Path, version: str | None = None) -> list[dict]:
    """Infos from an info pickle, or from a nuScenes dataroot (its val split, built once into ``out``)."""
    from .data.infos import load_infos
    from .data.prepare import prepare

    root = Path(data)
    if not root.is_dir():
        return load_infos(root)[0]
    if version is None:
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0-"))
        if len(found) != 1:
            raise InputError(f"dataroot {root} holds {len(found)} v1.0-* table folders ({', '.join(found) or 'none'}); "
                             f"pass --version")
        version = found[0]
    split = "mini_val" if version == "v1.0-mini" else "val"
    path = prepare(str(root), version, str(out / "infos_{split}.pkl"), splits=(split,))[split]
    return load_infos(path, str(root))[0]


class Planners:
    """One or two checkpoints (EMA weights) planning on the samples of ``infos``: cumulative positions [6, 2]."""

    def __init__(self, checkpoints: list[str], infos: list[dict]):
        from .data.dataset import PlanningDataset
        from .checkpoint import load_model

        self.models = []
        for ckpt in checkpoints:
            model, cfg = load_model(ckpt)
            self.models.append((model, PlanningDataset(infos, cfg.data, train=False)))

    def __call__(self, i: int) -> list[np.ndarray]:
        import torch

        from .data.dataset import collate

        with torch.no_grad():
            return [m(collate([ds[i]]))["traj"][0].cumsum(0).numpy() for m, ds in self.models]


def scene_animation(infos: list[dict], planners: Planners, scene: int, path: str | Path) -> Path:
    """A GIF at the keyframe rate (2 Hz) of one scene: the BEV figure beside CAM_FRONT with the plan drawn."""
    import io

    from PIL import Image
    from tqdm import tqdm

    scenes = list(dict.fromkeys(i["scene_token"] for i in infos))
    if not 0 <= scene < len(scenes):
        raise InputError(f"scene index {scene} out of range (0..{len(scenes) - 1})")
    frames = []
    for i in tqdm([k for k, info in enumerate(infos) if info["scene_token"] == scenes[scene]], desc="animation"):
        plans = planners(i)
        buf = io.BytesIO()
        bev_figure(infos[i], plans[0], buf, second=plans[1] if len(plans) > 1 else None)
        bev = cv2.imdecode(np.frombuffer(buf.getvalue(), np.uint8), cv2.IMREAD_COLOR)
        cam = read_image(infos[i]["cams"]["CAM_FRONT"]["data_path"])
        draw_plan(cam, infos[i], plans[0], "CAM_FRONT")
        cam = cv2.resize(cam, (round(cam.shape[1] * bev.shape[0] / cam.shape[0]), bev.shape[0]))
        frames.append(Image.fromarray(cv2.cvtColor(np.concatenate([bev, cam], axis=1), cv2.COLOR_BGR2RGB)))
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=500, loop=0, optimize=True)
    return Path(path)


def visualize(checkpoint: str, data: str, out_dir: str, samples: list[int], second: str | None = None,
              scene: int | None = None, version: str | None = None) -> list[Path]:
    """Plan with one (or two) checkpoints on the chosen samples and write their BEV figure and camera mosaic;
    with ``scene``, also a GIF of that scene. ``data``: an info pickle or a nuScenes dataroot."""
    out = Path(out_dir)
    infos = load_infos_for(data, out, version)
    bad = [i for i in samples if not 0 <= i < len(infos)]
    if bad:
        raise InputError(f"sample index {bad[0]} out of range (0..{len(infos) - 1})")
    planners = Planners([checkpoint] + ([second] if second else []), infos)
    out.mkdir(parents=True, exist_ok=True)  # only once the inputs are known to be good
    written = []
    for i in samples:
        plans = planners(i)
        bev_figure(infos[i], plans[0], out / f"bev_{i:05d}.png", second=plans[1] if len(plans) > 1 else None)
        camera_mosaic(infos[i], plans[0], out / f"cams_{i:05d}.png")
        written += [out / f"bev_{i:05d}.png", out / f"cams_{i:05d}.png"]
    if scene is not None:
        written.append(scene_animation(infos, planners, scene, out / f"scene_{scene:03d}.gif"))
    return written


def training_curves(runs: dict[str, str | Path], path: str | Path, smoothing: float = 0.9) -> Path:
    """Loss curves of several runs from their TensorBoard events (``<run>/tb``), one panel per loss term.

    TensorBoard's reader drops the steps a resumed run logged again, so a run interrupted and resumed draws
    one clean curve. Raw values faint, on top their exponential moving average (``smoothing``) taken in log
    space to match the log axis.
    """
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    series = {}
    for name, run in runs.items():
        acc = EventAccumulator(str(Path(run) / "tb"), size_guidance={"scalars": 0})
        acc.Reload()
        tags = [t for t in acc.Tags()["scalars"] if t.startswith("loss/")]
        if not tags:
            raise InputError(f"no loss curves in {Path(run) / 'tb'}; was this run trained?")
        series[name] = {t[5:]: np.array([(e.step, e.value) for e in acc.Scalars(t)]) for t in tags}
    terms = [t for t in ("total", "traj", "futbev", "curbev") if any(t in s for s in series.values())]
    fig, axes = plt.subplots(1, len(terms), figsize=(3.6 * len(terms), 3), dpi=100)
    for ax, term in zip(np.atleast_1d(axes), terms):
        for k, (name, s) in enumerate(series.items()):
            if term not in s:
                continue
            keep = s[term][:, 1] > 0  # a keyframe without a future has exactly zero loss: not a point of the curve
            steps, vals = s[term][keep, 0], s[term][keep, 1]
            ema, m = np.empty_like(vals), 0.0
            for j, v in enumerate(np.log(vals)):  # debiased moving average (as TensorBoard's), in log space
                m = smoothing * m + (1 - smoothing) * v
                ema[j] = np.exp(m / (1 - smoothing ** (j + 1)))
            ax.plot(steps, vals, color=f"C{k}", alpha=0.25, lw=0.8)
            ax.plot(steps, ema, color=f"C{k}", lw=1.6, label=name)
        ax.set_title(f"L_{term}" if term != "total" else "total loss"), ax.set_xlabel("step")
        ax.set_yscale("log"), ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)

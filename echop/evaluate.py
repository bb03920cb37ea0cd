"""``echop eval``: run a checkpoint on the val split, write ``predictions.npz`` (the ``score`` format),
``metrics.json`` and, for a camera model, ``camera_plans.npz`` (the plans of the camera-reliance diagnostic
below: cumulative [N, 6, 2] per variant, and the donors [N]); print the open-loop table (both protocols), a
per-command breakdown, the temporal consistency L_curbev, the BEV's spread across samples (a collapse diagnostic), whether the plan varies
with the input and follows the command (``plan``), and two references scored the same way: constant
velocity, and the per-command mean GT plan (the best plan that uses nothing but the command).

The camera-reliance diagnostic (``camera`` in ``metrics.json``) plans every sample of a camera model three
times: (a) with its own images; (b) with the images of another sample (that sample's whole temporal queue),
chosen by a fixed, seeded permutation that takes the donor from another scene wherever it can
(``donor_permutation``), the sample's own ego status, command and calibration kept; (c) with blank images
(every pixel the normalisation mean, i.e. zero after normalising: no camera signal). The ratio of (b)'s L2 to
(a)'s is the camera reliance: about 1 for a planner that plans from ego status and the command alone.

Agents in the occupancy follow VAD's test pipeline (spec metrics.md section 3.2): GT boxes of the current
keyframe with at least one LiDAR point, centre inside the pc_range window (|x| < 15 m, |y| < 30 m) and of a
detection class, propagated along their annotated futures.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from .checkpoint import load_model
from .data.dataset import PlanningDataset, collate, subset_indices
from .data.infos import NAME_MAPPING, PC_RANGE, load_infos
from .errors import InputError
from .labels import COMMANDS
from .metrics import aggregate, markdown_table, per_step
from .model.echop import EchoP


def agent_futures(info: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Future boxes [6, A, 5] (x, y, yaw, l, w), masks [6, A] and names [A] of the scored agents of one info."""
    boxes = np.asarray(info["gt_boxes"], np.float64).reshape(-1, 7)
    names = np.asarray(info["gt_names"])
    keep = (np.asarray(info["valid_flag"], bool) & (np.abs(boxes[:, 0]) < PC_RANGE[3]) & (np.abs(boxes[:, 1]) < PC_RANGE[4])
            & np.array([n in NAME_MAPPING for n in names], bool))
    boxes, names = boxes[keep], names[keep]
    offs = np.asarray(info["gt_agent_fut_trajs"], np.float64).reshape(-1, 6, 2)[keep]
    dyaw = np.asarray(info["gt_agent_fut_yaw"], np.float64).reshape(-1, 6)[keep]
    mask = np.asarray(info["gt_agent_fut_masks"], np.float64).reshape(-1, 6)[keep]
    yaw = -boxes[:, 6] - np.pi / 2  # mmdet3d SECOND yaw -> nuScenes yaw
    xy = boxes[:, None, :2] + np.cumsum(offs, axis=1)
    yaws = yaw[:, None] + np.cumsum(dyaw, axis=1)
    fut = np.concatenate([xy, yaws[..., None], np.repeat(boxes[:, None, [4, 3]], 6, axis=1)], -1)  # l, w
    return fut.transpose(1, 0, 2), mask.T, names


def constant_velocity(info: dict) -> np.ndarray:
    """Positions [6, 2] continuing the last observed 0.5 s displacement."""
    v = np.asarray(info["gt_ego_his_trajs"], np.float64)[-1]
    return v[None] * np.arange(1, 7)[:, None]


def command_mean_plans(gt: np.ndarray, valid: np.ndarray, cmds: np.ndarray) -> np.ndarray:
    """[N, 6, 2]: each sample gets the mean GT plan of the scored samples with its command. A reference,
    not a method (it reads the scored GT): the best a plan can do that uses nothing but the command."""
    out = np.zeros_like(gt)
    for k in np.unique(cmds):
        sel = cmds == k
        out[sel] = gt[sel & valid].mean(0) if (sel & valid).any() else 0.0
    return out


def plan_diagnostics(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, cmds: np.ndarray) -> dict:
    """Does the plan use its input? From cumulative positions pred, gt [N, 6, 2] (lidar frame, x right,
    y forward), the validity [N] and the command indices [N]:

    * ``spread``: the standard deviation of the planned final position across samples over the GT's
      (2-D, the square root of the trace of the covariance); 0 for a plan that ignores its input;
    * ``spread_forward``: the same for the forward coordinate y alone;
    * ``final_x``: per command, the mean final lateral position of the plan and of the GT (a plan that
      follows the command ends right, x > 0, for ``right`` and left, x < 0, for ``left``)."""
    p, g, c = pred[valid, -1], gt[valid, -1], cmds[valid]
    out = {"spread": float(np.sqrt(p.var(0).sum() / max(g.var(0).sum(), 1e-12))) if len(p) > 1 else float("nan"),
           "spread_forward": float(p[:, 1].std() / max(g[:, 1].std(), 1e-12)) if len(p) > 1 else float("nan"),
           "final_x": {}}
    for k, name in enumerate(COMMANDS):
        sel = c == k
        out["final_x"][name] = {"samples": int(sel.sum()), "plan": float(p[sel, 0].mean()) if sel.any() else None,
                                "gt": float(g[sel, 0].mean()) if sel.any() else None}
    return out


DONOR_SEED = 0  # the fixed permutation of the camera-reliance diagnostic


def bev_spread(total: torch.Tensor, total_sq: torch.Tensor, n: int) -> float:
    """How much the BEV varies between samples: the per-element standard deviation across samples, averaged
    over cells and channels, relative to the elements' RMS. 0 means every sample gets the same BEV (the
    collapse a world-model loss can drive a short run into), about 1 a BEV that is mostly sample-specific."""
    mean = total / n
    std = (total_sq / n - mean**2).clamp(min=0).sqrt()
    return float(std.mean() / (total_sq / n).mean().sqrt())


def donor_permutation(scenes: list[str], seed: int = 0) -> np.ndarray:
    """[n] donors: sample k is planned again with the images of sample ``perm[k]``. A fixed permutation
    (``seed``) that takes each donor from another scene wherever it can: the samples are grouped by scene
    (scenes in a random order, samples shuffled within each), and each takes the images of the sample half the
    list away, which lies in another scene whenever no scene holds more than half of the samples."""
    rng = np.random.default_rng(seed)
    names = sorted(set(scenes))
    order = []
    for s in rng.permutation(len(names)):
        members = [k for k, scene in enumerate(scenes) if scene == names[s]]
        order += [members[i] for i in rng.permutation(len(members))]
    n = len(order)
    perm = np.empty(n, dtype=np.int64)
    for pos, k in enumerate(order):
        perm[k] = order[(pos + n // 2) % n]
    return perm


CAMERA_VARIANTS = {"own": "its own images", "other": "another sample's images (its whole queue)",
                   "blank": "blank images (no camera signal)"}


def camera_reliance(arrays: dict, plans: dict[str, np.ndarray], cmds: np.ndarray, donors: np.ndarray,
                    scenes: list[str], seed: int) -> dict:
    """L2 avg (UniAD) of each ``CAMERA_VARIANTS`` plan [N, 6, 2], overall and per command, and the ratios to
    the own-image plan: ``reliance`` = other / own (the camera reliance), ``blank_ratio`` = blank / own."""
    out: dict = {"donor_seed": seed, "donors_from_same_scene": float(np.mean([scenes[k] == scenes[d] for k, d in enumerate(donors)]))}
    for name, pred in plans.items():
        l2, col, valid = per_step(dict(arrays, pred_traj=pred))
        per = {c: aggregate(l2, col, valid & (cmds == k))["uniad"]["L2"]["avg"] for k, c in enumerate(COMMANDS)
               if (valid & (cmds == k)).any()}
        out[name] = {"l2_avg_uniad": aggregate(l2, col, valid)["uniad"]["L2"]["avg"], "per_command": per}
    for ratio, name in (("reliance", "other"), ("blank_ratio", "blank")):
        out[ratio] = out[name]["l2_avg_uniad"] / out["own"]["l2_avg_uniad"]
        out[f"{ratio}_per_command"] = {c: v / out["own"]["per_command"][c] for c, v in out[name]["per_command"].items()}
    return out


def evaluate(checkpoint: str, infos_path: str | None, out_dir: str, weights: str = "ema", max_samples: int = 0,
             subset: int = 0, log=print, compile: bool = False, amp: str = "none") -> dict:
    """Score ``checkpoint`` on the infos (the first ``max_samples``; of those, ``subset`` samples spread
    evenly, as ``echop train subset=N`` picks them). ``compile``: see ``EchoP.prepare_for_inference``.
    ``amp`` "bf16": the forward under CPU bfloat16 autocast (matrix products and convolutions in bf16), to
    measure what bf16 inference does to the metrics; "none": float32."""
    if max_samples < 0 or subset < 0:
        raise InputError(f"--max-samples and --subset count samples (0: all); got {max_samples} and {subset}")
    if amp not in ("none", "bf16"):
        raise InputError(f"--amp is 'none' or 'bf16'; got {amp!r}")
    model, cfg = load_model(checkpoint, weights, compile=compile)
    infos_path = infos_path or cfg.val_infos
    if not infos_path:
        raise InputError(f"{checkpoint} names no val_infos: pass --infos")
    all_infos, _ = load_infos(infos_path)
    if max_samples:
        all_infos = all_infos[:max_samples]
    indices = subset_indices(all_infos, subset)
    infos = [all_infos[i] for i in indices]  # the scored samples
    if not any(bool(info["fut_valid_flag"]) for info in infos):
        raise InputError(f"{infos_path}: none of the {len(infos)} samples chosen has a complete 3 s future "
                         f"(fut_valid_flag): nothing to score")
    ds = PlanningDataset(all_infos, cfg.data, train=False, seed=cfg.seed, indices=indices)
    loader = DataLoader(ds, batch_size=1, shuffle=False, num_workers=cfg.workers, collate_fn=collate)
    cameras = isinstance(model, EchoP)  # the ego-status MLP reads no image: no camera diagnostic
    if cameras and not compile:  # each frame enters three queues (and the donors'): its trunk runs once
        model.backbone.cache_trunk(size=8)
    scenes = [info["scene_token"] for info in infos]
    donors = donor_permutation(scenes, DONOR_SEED)
    preds, consistency, bev_sum, bev_sq = [], [], 0.0, 0.0
    plans = {v: [None] * len(infos) for v in CAMERA_VARIANTS}
    rest: list[dict] = [{} for _ in infos]  # each sample's inputs but its images, for pass (b)
    from tqdm import tqdm

    def plan(batch: dict) -> dict:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp == "bf16"):
            out = model(batch)
        return {k: v.float() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in out.items()}

    with torch.no_grad():
        for k, batch in enumerate(tqdm(loader, desc="eval", dynamic_ncols=True)):
            if "img" not in batch:
                continue
            out = plan(batch)  # (a) its own images
            preds.append(out["traj"][0].cumsum(0).numpy())
            if cameras:
                plans["own"][k] = preds[-1]
                plans["blank"][k] = plan(dict(batch, img=torch.zeros_like(batch["img"])))["traj"][0].cumsum(0).numpy()  # (c)
                rest[k] = {key: v for key, v in batch.items() if key not in ("img", "future_img")}
                consistency.append(float(model.consistency(out["bev"], batch["ego_fut_cmd"].argmax(-1), model.ego_status(batch))[0]))
                bev = out["bev"][0].double()  # [HW, C]
                bev_sum, bev_sq = bev_sum + bev, bev_sq + bev**2
        if cameras:  # (b): in the donors' order, so that their frames come from the feature cache
            recipient = np.argsort(donors)
            for d, batch in enumerate(tqdm(loader, desc="eval, another sample's images", dynamic_ncols=True)):
                k = int(recipient[d])
                if "img" in batch and rest[k]:
                    plans["other"][k] = plan(dict(rest[k], img=batch["img"]))["traj"][0].cumsum(0).numpy()
    A = max(1, max(len(agent_futures(i)[2]) for i in infos))
    arrays = {"pred_traj": np.stack(preds), "gt_traj": np.stack([np.cumsum(i["gt_ego_fut_trajs"], 0) for i in infos]),
              "gt_mask": np.stack([np.asarray(i["gt_ego_fut_masks"]) * bool(i["fut_valid_flag"]) for i in infos]),
              "agent_fut_box": np.zeros((len(infos), 6, A, 5)), "agent_fut_mask": np.zeros((len(infos), 6, A)),
              "agent_category": np.full((len(infos), A), "", dtype="<U40")}
    for n, info in enumerate(infos):
        fut, mask, names = agent_futures(info)
        k = len(names)
        arrays["agent_fut_box"][n, :, :k], arrays["agent_fut_mask"][n, :, :k], arrays["agent_category"][n, :k] = fut, mask, names
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "predictions.npz", **arrays)
    l2, col, valid = per_step(arrays)
    cmds = np.array([int(np.argmax(i["gt_ego_fut_cmd"])) for i in infos])
    baseline = dict(arrays, pred_traj=np.stack([constant_velocity(i) for i in infos]))
    command_mean = dict(arrays, pred_traj=command_mean_plans(arrays["gt_traj"], valid, cmds))
    metrics = {"checkpoint": str(checkpoint), "weights": weights, "amp": amp, "model": aggregate(l2, col, valid),
               "per_command": {c: aggregate(l2, col, valid & (cmds == k)) for k, c in enumerate(COMMANDS)},
               "constant_velocity": aggregate(*per_step(baseline)),
               "command_mean": aggregate(*per_step(command_mean)),
               "plan": plan_diagnostics(arrays["pred_traj"], arrays["gt_traj"], valid, cmds),
               "camera": camera_reliance(arrays, {v: np.stack(p) for v, p in plans.items()}, cmds, donors, scenes, DONOR_SEED)
               if cameras else None,
               "L_curbev": float(np.mean(consistency)) if consistency else None,
               "bev_spread": bev_spread(bev_sum, bev_sq, len(consistency)) if consistency else None,
               "num_infos": len(infos),
               "agents_per_keyframe": float(arrays["agent_fut_mask"][:, 0].sum(-1).mean()) if len(infos) else 0.0}
    if cameras:
        np.savez(out / "camera_plans.npz", donors=donors, **{v: np.stack(p) for v, p in plans.items()})
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    name = "ego-status MLP" if cfg.planner == "ego_mlp" else "EchoP" if cfg.model.cfc else "SSR"
    table = markdown_table({name: metrics["model"], "constant velocity": metrics["constant_velocity"],
                            "per-command GT mean (reference)": metrics["command_mean"]})
    log(table)
    log(markdown_table({f"command {c}": m for c, m in metrics["per_command"].items() if m["num_samples"]}))
    if metrics["camera"]:
        c = metrics["camera"]
        log(f"camera reliance (L2 avg UniAD with another sample's images / with its own): {c['reliance']:.2f} "
            f"({c['other']['l2_avg_uniad']:.3f} / {c['own']['l2_avg_uniad']:.3f} m); blank images: "
            f"{c['blank']['l2_avg_uniad']:.3f} m; per command: "
            + ", ".join(f"{cmd} {r:.2f}" for cmd, r in c["reliance_per_command"].items()))
    if consistency:
        log(f"temporal consistency L_curbev: {metrics['L_curbev']:.4f} over {len(consistency)} samples")
        log(f"BEV spread across samples: {metrics['bev_spread']:.3f} (near 0: the BEV has collapsed to one map)")
    return metrics

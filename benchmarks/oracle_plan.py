"""What could a planner gain from the scene on this data? Privileged plans from perfect scene rasters.

    python -m benchmarks.oracle_plan --train data/infos/demo_train.pkl --val data/infos/demo_val.pkl

An MLP (scikit-learn, two hidden layers of 256, 3 seeds) regresses the GT plan [6 x 2 positions] from the ego
status and the command alone (the ego-status MLP's inputs: can_bus acceleration, rotation rate and velocity,
ego_his_trajs, ego_lcf_feat, the command), and from the same plus a perfect raster of the scene on the BEV
grid (16 x 16 cells of the current LiDAR frame, reduced to its first k principal components): the map's
drivable area at each cell centre, and the GT boxes of the current keyframe covering it. Each is scored
(UniAD L2 average) on the val keyframes with their own rasters and with another keyframe's
(``evaluate.donor_permutation``): the second is the camera reliance of a planner that reads the scene
perfectly. No camera is involved: it bounds what seeing the road and the traffic can add to ego status here.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from benchmarks.probe_bev import drivable_targets
from echop.config import load
from echop.data.dataset import PlanningDataset
from echop.data.infos import PC_RANGE, load_infos
from echop.evaluate import donor_permutation
from echop.checkpoint import build_model
from echop.metrics import aggregate
from echop.model.ego_mlp import EgoStatusMLP


def samples(path: str) -> dict[str, np.ndarray]:
    """The scored keyframes' ego status + command [N, 25], rasters [N, HW] (road, agents), GT positions [N, 12],
    scenes [N]."""
    infos, meta = load_infos(path)
    cfg = load("tiny")
    ds = PlanningDataset(infos, cfg.data, train=False)
    keep = [k for k, i in enumerate(infos) if i["fut_valid_flag"]]
    cells = build_model(cfg).encoder.cell_centres().numpy().astype(np.float64)  # [HW, 2] the tiny BEV's cells, lidar frame
    road = drivable_targets([infos[k] for k in keep], meta["dataroot"], cells).astype(np.float32)
    half = np.array([(PC_RANGE[3] - PC_RANGE[0]) / cfg.model.bev_w / 2, (PC_RANGE[4] - PC_RANGE[1]) / cfg.model.bev_h / 2])
    agents = np.zeros_like(road)
    ego = []
    for n, k in enumerate(keep):
        info = infos[k]
        can = ds.queue_can_bus(ds.queue_indices(k, None))[-1]
        current = {"can_bus": can[None], "ego_his_trajs": info["gt_ego_his_trajs"], "ego_lcf_feat": info["gt_ego_lcf_feat"],
                   "ego_fut_cmd": info["gt_ego_fut_cmd"]}  # a batch of one, can_bus as a queue of one frame
        ego.append(EgoStatusMLP.inputs({key: torch.as_tensor(np.asarray(v, np.float32))[None] for key, v in current.items()})[0].numpy())
        for b in np.asarray(info["gt_boxes"]).reshape(-1, 7):  # cells whose centre a box's centre is within a cell of
            agents[n] = np.maximum(agents[n], (np.abs(cells - b[:2]) < half * 2).all(-1))
    return {"ego": np.array(ego), "road": road, "agents": agents,
            "gt": np.stack([np.cumsum(infos[k]["gt_ego_fut_trajs"], 0).ravel() for k in keep]),
            "scenes": np.array([infos[k]["scene_token"] for k in keep])}


def uniad_l2(pred: np.ndarray, gt: np.ndarray) -> float:
    """L2 avg (UniAD protocol) of positions [N, 12]."""
    l2 = np.linalg.norm((pred - gt).reshape(-1, 6, 2), axis=-1)
    return aggregate(l2, np.zeros(l2.shape, bool), np.ones(len(l2), bool))["uniad"]["L2"]["avg"]


def main() -> None:
    from sklearn.decomposition import PCA
    from sklearn.neural_network import MLPRegressor
    from sklearn.preprocessing import StandardScaler

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", required=True)
    ap.add_argument("--val", required=True)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    tr, va = samples(args.train), samples(args.val)
    donors = donor_permutation(list(va["scenes"]))
    rows = [("ego status + command", None, 0)] + [(f"+ {what}, {k} components", what, k)
                                                  for what in ("road", "road and agents") for k in (4, 8, 16)]
    print(f"Privileged plans: {len(tr['gt'])} training and {len(va['gt'])} val keyframes, {args.seeds} seeds\n")
    print("| inputs | L2 avg UniAD (m), per seed | mean | with another keyframe's raster (m), mean | reliance |")
    print("|---|---|---|---|---|")
    for label, what, k in rows:
        def design(d, raster_rows=None, pca=None):
            if what is None:
                return d["ego"]
            raster = np.concatenate([d["road"], d["agents"]], 1) if what == "road and agents" else d["road"]
            raster = raster if raster_rows is None else raster[raster_rows]
            return np.concatenate([d["ego"], pca.transform(raster)], 1)
        pca = None
        if what is not None:
            pca = PCA(k, random_state=0).fit(np.concatenate([tr["road"], tr["agents"]], 1) if what == "road and agents" else tr["road"])
        x_tr, x_va, x_other = design(tr, pca=pca), design(va, pca=pca), design(va, donors, pca)
        scaler = StandardScaler().fit(x_tr)
        own, other = [], []
        for seed in range(args.seeds):
            mlp = MLPRegressor(hidden_layer_sizes=(256, 256), max_iter=400, alpha=1e-3, random_state=seed)
            mlp.fit(scaler.transform(x_tr), tr["gt"])
            own.append(uniad_l2(mlp.predict(scaler.transform(x_va)), va["gt"]))
            other.append(uniad_l2(mlp.predict(scaler.transform(x_other)), va["gt"]))
        print(f"| {label} | {', '.join(f'{v:.3f}' for v in own)} | {np.mean(own):.3f} | "
              + ("–" if what is None else f"{np.mean(other):.3f}") + " | "
              + ("–" if what is None else f"{np.mean(other) / np.mean(own):.2f}") + " |")


if __name__ == "__main__":
    main()

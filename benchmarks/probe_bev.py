"""Does the BEV carry the road? A probe of the drivable area from a checkpoint's BEV.

    python -m benchmarks.probe_bev --checkpoint runs/demo/echop/checkpoints/best.pt \
        --train data/infos/demo_train.pkl --val data/infos/demo_val.pkl

For every keyframe, the target of each BEV cell is whether its centre (current LiDAR frame) lies on the map's
drivable area (the ``drivable_area`` layer, read with nuscenes-devkit's map API). A classifier from the
cell's BEV feature [C] (the checkpoint's EMA weights, the evaluation forward with its temporal queue) is
fitted on the training keyframes and scored on the val keyframes. Three references, scored the same way:

* **position**: each cell's drivable-area frequency over the training keyframes (the prior of where road
  lies in front of the ego, which a BEV without any camera content can reach through its positional table);
* **other images**: the same probe on the BEV of each val keyframe computed from another keyframe's images
  (``evaluate.donor_permutation``), its own ego status kept: a BEV that carries the road scores like the
  position prior or worse here;
* **raw RGB**: the same classifier on the colour the cameras see at each cell's ground point (the
  ground-appearance loss's target, ``model/ground_appearance.py``), without any model, alone and with the
  cell's position: how much of the road the images hold at the cells.

Scores: balanced accuracy (the mean of the road and off-road recalls) and the road IoU. The targets are those of
the optional drivable-area loss (``echop/data/drivable.py``); unless a checkpoint was trained with that loss
(``model.loss.drivable``), no map label reached its training and the map is read here only, as the measurement.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from echop.checkpoint import load_model
from echop.data.dataset import PlanningDataset, collate
from echop.data.drivable import DrivableArea
from echop.data.infos import load_infos
from echop.evaluate import donor_permutation


def drivable_targets(infos: list[dict], dataroot: str, cells_xy: np.ndarray) -> np.ndarray:
    """[N, HW] bool: is each cell centre ``cells_xy`` [HW, 2] (LiDAR frame) on the drivable area?"""
    return np.stack([DrivableArea(dataroot, cells_xy)(info) for info in infos])


def bevs(model, infos: list[dict], cfg, donors: np.ndarray | None = None) -> np.ndarray:
    """[N, HW, C] BEVs of the infos (with ``donors``: sample k's BEV from the images of sample ``donors[k]``, its
    own ego status and calibration kept)."""
    ds = PlanningDataset(infos, cfg.data, train=False, seed=cfg.seed)
    model.backbone.cache_trunk(size=8)
    with torch.no_grad():
        if donors is None:
            return np.stack([model(collate([ds[k]]))["bev"][0].numpy() for k in range(len(infos))])
        rest = [{key: v for key, v in collate([ds[k]]).items() if key not in ("img", "future_img")} for k in range(len(infos))]
        out = [None] * len(infos)
        for d, k in enumerate(np.argsort(donors)):  # in the donors' order, so that their frames come from the cache
            out[k] = model(dict(rest[k], img=collate([ds[d]])["img"]))["bev"][0].numpy()
    return np.stack(out)


def ground_rgb(infos: list[dict], cfg, cells: torch.Tensor) -> np.ndarray:
    """[N, HW, 4]: the normalised RGB that the current frame's cameras see at each cell's ground point (the
    ground-appearance loss's target, box-filtered over 4 x 4 pixels) and whether any camera sees it."""
    from echop.model.ground_appearance import GroundAppearance

    ds = PlanningDataset(infos, cfg.data, train=False, seed=cfg.seed)
    target = GroundAppearance(dim=1).target
    out = []
    for k, info in enumerate(infos):
        b = collate([ds[k]])
        colour, seen = target(b["img"][:, -1], b["lidar2img"][:, -1], cells, torch.tensor([info["lidar2ego_translation"][2]]),
                              tuple(cfg.data.image_size))
        out.append(torch.cat([colour[0], seen[0, :, None].float()], -1).numpy())
    return np.stack(out)


def scores(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    road, off = target, ~target
    recall_road = float((pred & road).sum() / max(road.sum(), 1))
    recall_off = float((~pred & off).sum() / max(off.sum(), 1))
    iou = float((pred & road).sum() / max((pred | road).sum(), 1))
    return {"balanced_accuracy": (recall_road + recall_off) / 2, "road_iou": iou}


def main() -> None:
    from sklearn.ensemble import HistGradientBoostingClassifier

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--train", required=True, help="training infos (probe fit)")
    ap.add_argument("--val", required=True, help="val infos (probe score)")
    args = ap.parse_args()
    model, cfg = load_model(args.checkpoint)
    train, meta = load_infos(args.train)
    val, _ = load_infos(args.val)
    cells = model.encoder.cell_centres().numpy().astype(np.float64)  # [HW, 2] cell centres, lidar frame
    y_tr, y_va = drivable_targets(train, meta["dataroot"], cells), drivable_targets(val, meta["dataroot"], cells)
    f_tr, f_va = bevs(model, train, cfg), bevs(model, val, cfg)
    f_other = bevs(model, val, cfg, donor_permutation([i["scene_token"] for i in val]))

    def fit(f):
        return HistGradientBoostingClassifier(random_state=0).fit(f.reshape(-1, f.shape[-1]), y_tr.reshape(-1))

    def predict(f, probe):
        return probe.predict(f.reshape(-1, f.shape[-1])).reshape(f.shape[:2]).astype(bool)

    probe = fit(f_tr)
    cells_t = torch.as_tensor(cells, dtype=torch.float32)
    rgb_tr, rgb_va = ground_rgb(train, cfg, cells_t), ground_rgb(val, cfg, cells_t)
    rgb_probe = fit(rgb_tr)
    with_xy = [np.concatenate([f, np.broadcast_to(cells, f.shape[:2] + (2,))], -1) for f in (rgb_tr, rgb_va)]
    rgb_xy_probe = fit(with_xy[0])

    prior = y_tr.mean(0) > 0.5  # [HW]
    rows = {"BEV features (own images)": scores(predict(f_va, probe), y_va),
            "BEV features (another keyframe's images)": scores(predict(f_other, probe), y_va),
            "position prior (no camera)": scores(np.broadcast_to(prior, y_va.shape), y_va),
            "BEV features, on the training keyframes": scores(predict(f_tr, probe), y_tr),
            "raw RGB at each cell's ground point (no model)": scores(predict(rgb_va, rgb_probe), y_va),
            "raw RGB at each cell's ground point and the cell's position": scores(predict(with_xy[1], rgb_xy_probe), y_va)}
    print(f"Drivable-area probe of {args.checkpoint}: {y_tr.shape[1]} cells, {len(train)} training / {len(val)} val "
          f"keyframes; road share {y_va.mean():.2f} of the val cells\n")
    print("| probe input | balanced accuracy | road IoU |\n|---|---|---|")
    for name, s in rows.items():
        print(f"| {name} | {s['balanced_accuracy']:.3f} | {s['road_iou']:.3f} |")


if __name__ == "__main__":
    main()

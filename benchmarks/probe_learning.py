"""Why a camera planner does (not) learn: measurements at initialisation.

    python -m benchmarks.probe_learning --train data/infos/demo_train.pkl --val data/infos/demo_val.pkl [key=value ...]

For a model built from the ``tiny`` preset plus the overrides (``--faithful`` first resets the
short-budget flags of ``config.SHORT_BUDGET`` to the paper's values), it prints:

1. the gradient norm that each loss term (unweighted, and weighted) sends to each part of the model, on
   a few training samples: which loss trains the trunk;
2. how far the initial plan moves when the ego's CAN-bus motion is doubled (the ego-status path through
   the BEV queries, the command gate and the TokenLearner to the waypoint queries);
3. how much of the plan a linear readout can recover from each stage's activations at initialisation:
   a ridge regression per command from the stage (the can_bus input, its embedding, the BEV and the scene
   tokens averaged over cells, the decoder's 18 query outputs) to the GT trajectory, fitted on the training
   infos and scored (UniAD L2 average) on the val infos. A stage that loses the ego status scores worse
   than the one before it; training must then first recover what the initialisation threw away.

Used by docs/why_the_planner_did_not_learn.md.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from echop.config import SHORT_BUDGET, get, load
from echop.data.dataset import PlanningDataset, collate, subset_indices
from echop.data.infos import load_infos
from echop.model.echop import EchoP
from echop.train import set_training_stats

PARTS = ("backbone", "encoder.can_bus_mlp", "encoder.layers", "scene", "decoder", "world")


def grad_norms(model: EchoP, loss: torch.Tensor) -> dict[str, float]:
    model.zero_grad(set_to_none=True)
    loss.backward(retain_graph=True)
    return {part: sum(float(p.grad.pow(2).sum()) for p in model.get_submodule(part).parameters() if p.grad is not None) ** 0.5
            for part in PARTS}


def stage_features(model: EchoP, dataset: PlanningDataset) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Per sample: each stage's activations of the current frame, the GT positions [N, 12] and the command."""
    last: dict[str, torch.Tensor] = {}

    def keep(name, pick):
        return lambda m, i, o: last.__setitem__(name, pick(o).detach().flatten().double())

    hooks = [model.encoder.can_bus_mlp.register_forward_hook(keep("can_bus embedding", lambda o: o)),
             model.encoder.register_forward_hook(keep("BEV (mean over cells)", lambda o: o.mean(1))),
             model.scene.register_forward_hook(keep("scene tokens S (mean)", lambda o: o[0].mean(1))),
             model.decoder.cross.register_forward_hook(keep("decoder output (18 queries)", lambda o: o))]
    feats: dict[str, list] = {}
    gt, cmd = [], []
    with torch.no_grad():
        for k in range(len(dataset)):
            b = collate([dataset[k]])
            if not bool(b["fut_valid_flag"][0]):
                continue
            can = b["can_bus"][0, -1].double()
            if model.cfg.can_bus_norm:
                can = (can - model.encoder.can_bus_mean) / model.encoder.can_bus_std
            feats.setdefault("can_bus input", []).append(can)
            last.clear()
            model(b)  # the hooks keep the current frame's (last) call
            for name, v in last.items():
                feats.setdefault(name, []).append(v)
            gt.append(b["ego_fut_trajs"][0].cumsum(0).flatten().numpy())
            cmd.append(int(b["ego_fut_cmd"][0].argmax()))
    for h in hooks:
        h.remove()
    return {k: torch.stack(v).numpy() for k, v in feats.items()}, np.stack(gt), np.array(cmd)


def per_command_design(x: np.ndarray, cmd: np.ndarray) -> np.ndarray:
    """[N, D] -> [N, 3 (D + 1)]: a separate linear map (with bias) per command, as the per-command modes allow."""
    xb = np.concatenate([x, np.ones((len(x), 1))], 1)
    return (np.eye(3)[cmd][:, :, None] * xb[:, None]).reshape(len(x), -1)


def uniad_l2(pred: np.ndarray, gt: np.ndarray) -> float:
    d = np.linalg.norm((pred - gt).reshape(-1, 6, 2), axis=-1)
    return float(np.mean([d[:, 1].mean(), d[:, 3].mean(), d[:, 5].mean()]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", required=True, help="training infos (statistics, gradients, readout fit)")
    ap.add_argument("--val", required=True, help="val infos (readout score)")
    ap.add_argument("--samples", type=int, default=4, help="training samples for the gradient norms")
    ap.add_argument("--faithful", action="store_true", help="the short-budget flags at the paper's values")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    faithful = [f"{k}={str(get(load('paper'), k)).lower()}" for k in SHORT_BUDGET] if args.faithful else []
    cfg = load("tiny", None, [*faithful, *args.overrides])
    torch.manual_seed(0)
    train_infos, _ = load_infos(args.train)
    val_infos, _ = load_infos(args.val)
    model = EchoP(cfg.model)
    set_training_stats(model, PlanningDataset(train_infos, cfg.data, train=True))
    print(f"preset tiny, overrides: {' '.join([*faithful, *args.overrides]) or '(none)'}")

    idx = subset_indices(train_infos, args.samples)
    batch = collate([PlanningDataset(train_infos, cfg.data, train=False, indices=idx)[k] for k in range(len(idx))])
    model.train()
    torch.manual_seed(0)
    terms = {k: v for k, v in model(batch)["losses"].items() if k != "total"}
    weights = {"traj": cfg.model.loss.traj, "futbev": cfg.model.loss.futbev, "curbev": cfg.model.loss.curbev}
    norms = {k: grad_norms(model, v) for k, v in terms.items()}
    print(f"\n1. Gradient norms at initialisation ({len(idx)} training samples); loss values: "
          + ", ".join(f"L_{k} {float(v.detach()):.3f}" for k, v in terms.items()))
    print("\n| module | " + " | ".join(f"from L_{k}" for k in terms) + " | "
          + " | ".join(f"{weights[k]} x L_{k}" for k in terms) + " |")
    print("|---|" + "---|" * (2 * len(terms)))
    for part in PARTS:
        raw = [norms[k][part] for k in terms]
        print(f"| `{part}` | " + " | ".join(f"{v:.3g}" for v in raw) + " | "
              + " | ".join(f"{weights[k] * v:.3g}" for k, v in zip(terms, raw)) + " |")

    model.eval()
    with torch.no_grad():
        plan = model(batch)["traj"]
        moved = dict(batch, can_bus=batch["can_bus"].clone())
        moved["can_bus"][..., 0:3] *= 2  # translation since the previous frame
        moved["can_bus"][..., 7:16] *= 2  # acceleration, rotation rate, velocity
        shift = (model(moved)["traj"].sum(1) - plan.sum(1)).norm(dim=-1).mean()
    gt = batch["ego_fut_trajs"].sum(1)
    print(f"\n2. Doubling the CAN-bus motion moves the initial plan's 3 s endpoint by {float(shift):.4f} m "
          f"(the GT endpoints of these samples differ by {float(torch.cdist(gt, gt).mean()):.2f} m on average)")

    f_tr, y_tr, c_tr = stage_features(model, PlanningDataset(train_infos, cfg.data, train=False))
    f_va, y_va, c_va = stage_features(model, PlanningDataset(val_infos, cfg.data, train=False))
    print(f"\n3. Linear readout of the plan from each stage at initialisation (ridge per command, fitted on {len(y_tr)} "
          f"training samples, UniAD L2 avg on {len(y_va)} val samples)\n")
    print("| stage | dims | train L2 (m) | val L2 (m) |\n|---|---|---|---|")
    for name, x in f_tr.items():
        a, av = per_command_design(x, c_tr), per_command_design(f_va[name], c_va)
        w = np.linalg.solve(a.T @ a + np.eye(a.shape[1]), a.T @ y_tr)
        print(f"| {name} | {x.shape[1]} | {uniad_l2(a @ w, y_tr):.2f} | {uniad_l2(av @ w, y_va):.2f} |")


if __name__ == "__main__":
    main()

"""``echop ablate``: train and evaluate a list of configurations with the same budget and seed, and write
one comparison table (``ablations.md`` + ``ablations.json``): CFC on/off, N_s 8/16, the
(λ_curbev, λ_futbev) pairs of the paper's "Ablation for the loss weight" table, and, for the ``tiny``
preset, each short-budget setting (``config.SHORT_BUDGET``) set back to the paper's value."""

from __future__ import annotations

import json
from pathlib import Path

from .errors import InputError

ABLATIONS: dict[str, list[str]] = {
    "EchoP (CFC)": [],
    "SSR (no CFC, λ_futbev=1.0)": ["model.cfc=false", "model.loss.futbev=1.0"],
    "N_s=8": ["model.num_tokens=8"],
    "N_s=16": ["model.num_tokens=16"],
    # the paper's Table 4 pairs besides EchoP's own (λ_curbev=0.1, λ_futbev=0.5)
    "λ_curbev=0.5, λ_futbev=0.5": ["model.loss.curbev=0.5", "model.loss.futbev=0.5"],
    "λ_curbev=0.1, λ_futbev=0.8": ["model.loss.curbev=0.1", "model.loss.futbev=0.8"],
    "trajectory loss only": ["model.loss.futbev=0", "model.loss.curbev=0"],
    "EchoP, traj_norm=false": ["model.traj_norm=false"],
    "EchoP, can_bus_norm=false": ["model.can_bus_norm=false"],
    "EchoP, world_model_grad=1": ["model.world_model_grad=1.0"],
    "EchoP, wrap_yaw_delta=false": ["data.wrap_yaw_delta=false"],
    "EchoP, the paper's settings": ["model.traj_norm=false", "model.can_bus_norm=false", "model.world_model_grad=1.0",
                                    "data.wrap_yaw_delta=false"],
}


def ablate(preset: str, out_dir: str, overrides: list[str], only: list[str] | None = None, log=print) -> dict:
    from .config import load
    from .evaluate import evaluate
    from .train import train

    out = Path(out_dir)
    names = only or list(ABLATIONS)
    unknown = [n for n in names if n not in ABLATIONS]
    if unknown:
        raise InputError(f"unknown ablation(s) {unknown}; choose from {list(ABLATIONS)}")
    cfgs = {name: load(preset, None, [*overrides, *ABLATIONS[name], f"run_dir={out / f'run{i}'}"])  # all checked first
            for i, name in enumerate(names)}
    results = {}
    for name, cfg in cfgs.items():
        summary = train(cfg, log=log)
        results[name] = evaluate(summary["last_checkpoint"], cfg.val_infos, str(Path(cfg.run_dir) / "eval"), log=lambda *_: None)
    lines = ["| configuration | L2 avg UniAD (m) | CR avg UniAD (%) | L2 avg VAD (m) | CR avg VAD (%) | L_curbev | "
             "plan spread | final x right / left (m) | BEV spread | camera reliance |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, m in results.items():
        u, v, p = m["model"]["uniad"], m["model"]["vad"], m["plan"]
        turns = " / ".join("–" if p["final_x"][c]["plan"] is None else f"{p['final_x'][c]['plan']:+.2f}" for c in ("right", "left"))
        lines.append(f"| {name} | {u['L2']['avg']:.3f} | {u['CR']['avg']:.2f} | {v['L2']['avg']:.3f} | {v['CR']['avg']:.2f} "
                     f"| {m['L_curbev']:.4f} | {p['spread']:.2f} | {turns} | {m['bev_spread']:.3f} | {m['camera']['reliance']:.2f} |")
    table = "\n".join(lines)
    (out / "ablations.md").write_text(table + "\n")
    (out / "ablations.json").write_text(json.dumps(results, indent=1))
    log(table)
    return results

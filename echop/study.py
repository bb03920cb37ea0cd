"""``echop study``: the paper's central ablation, CFC on or off, over several seeds.

SSR (no cycle, SSR's own λ_futbev = 1.0) and EchoP are trained with the same budget for each seed on a
synthetic dataset, evaluated on its val split (both protocols, L_curbev, BEV spread, the camera-reliance diagnostic), and compared in one
table: the mean ± standard deviation over seeds of each model, and the paired difference EchoP − SSR
seed by seed (same data, same seed, same budget), with its mean ± standard deviation. Every stage is
reused or resumed on a re-run (``echop.stages``), so an interrupted study continues where it stopped.

Output (``--out``): ``seed<k>/{ssr,echop}/`` (runs and their ``eval/``), ``study.md`` and ``study.json``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .ablate import ABLATIONS
from .errors import InputError
from .stages import VERSION, check_settings, drop_stale_runs, ensure_dataset, ensure_evaluated, ensure_infos, ensure_trained

MODELS = {"SSR": ABLATIONS["SSR (no CFC, λ_futbev=1.0)"], "EchoP": ABLATIONS["EchoP (CFC)"]}
# (label, path in metrics.json, format); lower is better for each but the camera reliance.
METRICS = (("L2 avg UniAD (m)", "model.uniad.L2.avg", "{:.3f}"), ("L2 avg VAD (m)", "model.vad.L2.avg", "{:.3f}"),
           ("CR avg UniAD (%)", "model.uniad.CR.avg", "{:.3f}"), ("CR avg VAD (%)", "model.vad.CR.avg", "{:.3f}"),
           ("L_curbev", "L_curbev", "{:.4f}"), ("BEV spread", "bev_spread", "{:.3f}"),
           ("L2 avg UniAD, another sample's images (m)", "camera.other.l2_avg_uniad", "{:.3f}"),
           ("L2 avg UniAD, blank images (m)", "camera.blank.l2_avg_uniad", "{:.3f}"),
           ("camera reliance (another sample's images / own; higher: the plan uses the cameras more)", "camera.reliance", "{:.3f}"))


@dataclass(frozen=True)
class StudyConfig:
    data: str = "data/study"
    out: str = "runs/study"
    scenes: int = 30  # 24 train + 6 val scenes of 20 s: twice the demo's
    synth_seed: int = 7  # not chosen for anything (the demo's is 2)
    traffic: float = 2.5
    keyframes: int = 40
    image_size: tuple[int, int] = (640, 360)
    seeds: tuple[int, ...] = (0, 1, 2)
    epochs: int = 2
    save_every: int = 100

    def validate(self) -> None:
        if len(self.seeds) < 2 or len(set(self.seeds)) != len(self.seeds):
            raise InputError(f"--seeds needs at least two different seeds for a standard deviation (got {list(self.seeds)})")
        check_settings(self.scenes, self.epochs, self.traffic, min(self.seeds))

    def synth(self):
        from .synth.generate import SynthConfig

        return SynthConfig(out=self.data, scenes=self.scenes, seed=self.synth_seed, keyframes=self.keyframes,
                           width=self.image_size[0], height=self.image_size[1], version=VERSION, traffic=self.traffic)


def metric(metrics: dict, path: str) -> float:
    node = metrics
    for key in path.split("."):
        node = node[key]
    return float(node)


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof = 1)."""
    a = np.asarray(values, np.float64)
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def summarise(evals: dict[int, dict[str, dict]]) -> dict:
    """``evals[seed][model]`` = metrics.json -> per metric: both models' values by seed, mean ± std, and the
    paired EchoP − SSR differences with their mean ± std."""
    seeds = sorted(evals)
    out = {}
    for label, path, _ in METRICS:
        vals = {m: [metric(evals[s][m], path) for s in seeds] for m in MODELS}
        diff = [e - b for e, b in zip(vals["EchoP"], vals["SSR"])]
        out[label] = {"seeds": seeds, "values": vals, "mean_std": {m: mean_std(v) for m, v in vals.items()},
                      "paired_diff": diff, "paired_diff_mean_std": mean_std(diff),
                      "echop_better_in": sum(d < 0 for d in diff)}
    return out


def table(summary: dict) -> str:
    seeds = next(iter(summary.values()))["seeds"]
    head = ("| metric | SSR mean ± std | EchoP mean ± std | "
            + " | ".join(f"EchoP − SSR, seed {s}" for s in seeds) + " | EchoP − SSR mean ± std | EchoP lower in |")
    lines = [head, "|" + "---|" * (5 + len(seeds))]
    for label, _, fmt in METRICS:
        r = summary[label]
        ms = [f"{fmt.format(m)} ± {fmt.format(s)}" for m, s in (r["mean_std"]["SSR"], r["mean_std"]["EchoP"])]
        diffs = [("+" if d >= 0 else "") + fmt.format(d) for d in r["paired_diff"]]
        dm, ds = r["paired_diff_mean_std"]
        lines.append(f"| {label} | {ms[0]} | {ms[1]} | " + " | ".join(diffs)
                     + f" | {('+' if dm >= 0 else '') + fmt.format(dm)} ± {fmt.format(ds)} | {r['echop_better_in']}/{len(seeds)} seeds |")
    return "\n".join(lines)


def study(cfg: StudyConfig = StudyConfig(), log=print) -> Path:
    """Run (or continue) the study; returns the path of ``study.md``."""
    from .config import load
    from .data.infos import load_infos

    cfg.validate()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    root = ensure_dataset(cfg.synth(), log)
    paths = ensure_infos(root, VERSION, log)
    train_infos, _ = load_infos(paths["train"])
    val_infos, _ = load_infos(paths["val"])
    drop_stale_runs(out, [f"seed{s}" for s in cfg.seeds], {"tables_digest": load_infos(paths["train"])[1]["tables_digest"]}, log)
    evals, runs = {}, {}
    for seed in cfg.seeds:
        for name, overrides in MODELS.items():
            run = out / f"seed{seed}" / name.lower()
            tcfg = load("tiny", None, [*overrides, f"train_infos={paths['train']}", f"val_infos={paths['val']}",
                                       f"run_dir={run}", f"optim.epochs={cfg.epochs}", f"seed={seed}",
                                       f"save_every={cfg.save_every}", "keep_last=1"])
            trained = ensure_trained(f"{name} seed {seed}", tcfg, log)
            evals.setdefault(seed, {})[name] = ensure_evaluated(f"{name} seed {seed}", Path(trained["checkpoint"]),
                                                                paths["val"], run / "eval", log)
            runs[f"{name} seed {seed}"] = {k: trained[k] for k in ("steps", "train_seconds")}
    summary = summarise(evals)
    text = "\n".join([
        "# CFC study: SSR against EchoP over seeds",
        "",
        f"Synthetic dataset `{root}` ({cfg.scenes} scenes, seed {cfg.synth_seed}, traffic x{cfg.traffic:g}): "
        f"{len(train_infos)} training and {len(val_infos)} validation keyframes. Preset `tiny`, {cfg.epochs} epochs "
        f"({runs[next(iter(runs))]['steps']} steps of batch 1) per run, seeds {', '.join(map(str, cfg.seeds))}; EMA weights. "
        f"Differences are paired: the same data, seed and budget with the echo pass on or off.",
        "",
        table(summary),
        "",
        "Training time per run: " + ", ".join(f"{k} {v['train_seconds']:.0f} s" for k, v in runs.items()) + ".",
    ])
    (out / "study.json").write_text(json.dumps({"config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
                                                "summary": summary, "runs": runs}, indent=1))
    path = out / "study.md"
    path.write_text(text + "\n")
    log(text)
    return path

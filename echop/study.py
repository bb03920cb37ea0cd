"""``echop study``: the paper's ablations over seeds, open and closed loop, with paired statistics.

Every *arm* (a model configuration) is trained once per seed on the study's synthetic dataset with the same
budget, evaluated on its val split (both protocols, L_curbev, BEV spread, the camera-reliance diagnostic) and
driven on a route set of ``echop drive`` (DS, SR, efficiency, the share driven outside the lanes). A *table*
compares arms seed by seed:

* ``cfc``: SSR (no cycle, SSR's own λ_futbev = 1.0) against EchoP, the paper's Table 2;
* ``tokens``: 8 against 16 scene tokens, each with and without the cycle (Table 3);
* ``weights``: EchoP's three (λ_curbev, λ_futbev) pairs (Table 4);
* ``consistency``: L_curbev of SSR and EchoP on the val split (the temporal-consistency table), from the
  ``cfc`` runs.

For each metric a table gives every arm's mean ± std over seeds and, for each pair it names, the paired
difference seed by seed (same data, seed and budget), its mean with a 95 % confidence interval (Student's t
over seeds), whether that interval excludes zero, and in how many seeds the first arm is lower (lower is
better for L2, CR, L_curbev and the share outside the lanes; higher for the camera reliance, DS, SR and
efficiency).

The setting (``--setting``) is the paper's by default (``faithful``: the four modelling flags of
``config.SHORT_BUDGET`` at the paper's values, ``world_model_grad=1`` among them); ``short`` keeps the
``tiny`` preset's short-budget values. Both keep the ``tiny`` preset's cost settings (C3 features, no image
augmentation), without which the CPU budget does not hold. Every stage is reused or resumed on a re-run
(``echop.stages``), so an interrupted study continues where it stopped; runs shared by two tables (SSR and
EchoP with 16 tokens) are trained once.

Given one seed (``--seeds 2``), the study makes only that seed's runs and no tables: a study can so be split
across processes or machines that share ``--out``, and a last call with every seed makes the tables from
the finished runs.

The references are trained or driven once: the ego-status MLP (no cameras; first seed) and, on the route set,
the privileged expert and constant velocity.

Output (``--out``): ``seed<k>/<arm>/`` (runs, ``eval/``, ``drive/``), ``ego_mlp/``, ``drive_references/``, ``<table>.md`` and
``<table>.json`` per table, and ``study.md``, which holds every table made so far.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .ablate import ABLATIONS
from .errors import InputError
from .stages import (VERSION, check_settings, drop_stale_runs, ensure_dataset, ensure_evaluated, ensure_infos, ensure_trained,
                     read_json)

# The modelling flags of config.SHORT_BUDGET; the other short-budget settings are the CPU preset's costs.
MODELLING_FLAGS = ("model.traj_norm", "model.can_bus_norm", "model.world_model_grad", "data.wrap_yaw_delta")
SETTINGS = ("faithful", "short")

SSR = ABLATIONS["SSR (no CFC, λ_futbev=1.0)"]


@dataclass(frozen=True)
class Arm:
    label: str
    folder: str  # under seed<k>/
    overrides: tuple[str, ...]


ARMS = {a.label: a for a in (
    Arm("SSR", "ssr", tuple(SSR)),
    Arm("EchoP", "echop", ()),
    Arm("SSR, N_s=16", "ssr_tokens16", (*SSR, *ABLATIONS["N_s=16"])),  # the tiny preset has 8 scene tokens
    Arm("EchoP, N_s=16", "echop_tokens16", tuple(ABLATIONS["N_s=16"])),
    *(Arm(f"EchoP, {pair}", f"echop_{pair.replace('λ_', '').replace('=', '').replace(', ', '_')}", tuple(ABLATIONS[pair]))
      for pair in ("λ_curbev=0.5, λ_futbev=0.5", "λ_curbev=0.1, λ_futbev=0.8")),
)}


@dataclass(frozen=True)
class Table:
    title: str
    arms: tuple[str, ...]
    pairs: tuple[tuple[str, str], ...]  # (arm, against): the paired difference arm − against
    metrics: tuple[str, ...] | None = None  # None: all


TABLES = {
    "cfc": Table("The cycle on and off (the paper's Table 2)", ("SSR", "EchoP"), (("EchoP", "SSR"),)),
    "tokens": Table("8 against 16 scene tokens, with and without the cycle (Table 3; SSR and EchoP of the tiny preset have 8)",
                    ("SSR", "EchoP", "SSR, N_s=16", "EchoP, N_s=16"),
                    (("EchoP", "SSR"), ("EchoP, N_s=16", "SSR, N_s=16"), ("SSR, N_s=16", "SSR"), ("EchoP, N_s=16", "EchoP"))),
    "weights": Table("EchoP's loss weights (Table 4; EchoP is λ_curbev=0.1, λ_futbev=0.5)",
                     ("EchoP", "EchoP, λ_curbev=0.5, λ_futbev=0.5", "EchoP, λ_curbev=0.1, λ_futbev=0.8"),
                     (("EchoP, λ_curbev=0.5, λ_futbev=0.5", "EchoP"), ("EchoP, λ_curbev=0.1, λ_futbev=0.8", "EchoP"))),
    "consistency": Table("Temporal consistency: L_curbev on the val split (the paper: 0.2442 → 0.0962)",
                         ("SSR", "EchoP"), (("EchoP", "SSR"),), ("L_curbev",)),
}


@dataclass(frozen=True)
class Metric:
    label: str
    source: str  # "eval": metrics.json, "drive": the arm's aggregate in drive/results.json
    path: str
    fmt: str
    scale: float = 1.0  # applied to the stored value (a share -> %)


METRICS = {m.label: m for m in (
    Metric("L2 avg UniAD (m)", "eval", "model.uniad.L2.avg", "{:.3f}"),
    Metric("L2 avg VAD (m)", "eval", "model.vad.L2.avg", "{:.3f}"),
    Metric("CR avg UniAD (%)", "eval", "model.uniad.CR.avg", "{:.3f}"),
    Metric("CR avg VAD (%)", "eval", "model.vad.CR.avg", "{:.3f}"),
    Metric("L_curbev", "eval", "L_curbev", "{:.4f}"),
    Metric("BEV spread", "eval", "bev_spread", "{:.3f}"),
    Metric("L2 avg UniAD, another sample's images (m)", "eval", "camera.other.l2_avg_uniad", "{:.3f}"),
    Metric("camera reliance (another sample's images / own)", "eval", "camera.reliance", "{:.3f}"),
    Metric("closed loop: driving score", "drive", "driving_score", "{:.2f}"),
    Metric("closed loop: success rate (%)", "drive", "success_rate", "{:.1f}"),
    Metric("closed loop: efficiency", "drive", "efficiency", "{:.1f}"),
    Metric("closed loop: outside the lanes (%)", "drive", "outside_share", "{:.1f}", scale=100.0),
)}


@dataclass(frozen=True)
class StudyConfig:
    data: str = "data/study"
    out: str = "runs/study"
    scenes: int = 30  # 24 train + 6 val scenes of 20 s: twice the demo's
    synth_seed: int = 7  # not chosen for anything (the demo's is 2)
    traffic: float = 2.5
    keyframes: int = 40
    image_size: tuple[int, int] = (640, 360)
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    epochs: int = 2
    setting: str = "faithful"
    tables: tuple[str, ...] = ("cfc",)
    routes: str = "dev"  # echop drive's route set (or "none": open loop only)
    max_routes: int = 0  # 0: every route of the set
    save_every: int = 100

    @property
    def closed_loop(self) -> bool:
        """Whether each run is also driven (``routes`` is a route set, not "none")."""
        return self.routes != "none"

    def validate(self) -> None:
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise InputError(f"--seeds needs one seed or more, each once (got {list(self.seeds)})")
        if self.setting not in SETTINGS:
            raise InputError(f"--setting must be one of {', '.join(SETTINGS)} (got {self.setting!r})")
        unknown = [t for t in self.tables if t not in TABLES]
        if unknown or not self.tables:
            raise InputError(f"--tables: unknown table(s) {unknown or '(none given)'}; choose from {', '.join(TABLES)}")
        if self.max_routes < 0:
            raise InputError(f"--max-routes must be >= 0 (got {self.max_routes})")
        check_settings(self.scenes, self.epochs, self.traffic, min(self.seeds))
        if self.closed_loop:
            from .closed_loop.routes import load_route_set

            load_route_set(self.routes)  # an unknown set fails here, before anything is trained

    def synth(self):
        from .synth.generate import SynthConfig

        return SynthConfig(out=self.data, scenes=self.scenes, seed=self.synth_seed, keyframes=self.keyframes,
                           width=self.image_size[0], height=self.image_size[1], version=VERSION, traffic=self.traffic)

    def arms(self) -> list[str]:
        """The arms the requested tables need, each once, in table order."""
        return list(dict.fromkeys(a for t in self.tables for a in TABLES[t].arms))


QUICK = dict(data="data/study_quick", out="runs/study_quick", scenes=6, keyframes=16, image_size=(320, 180),
             seeds=(0, 1), epochs=1, tables=tuple(TABLES), routes="demo", max_routes=2)


def quick(cfg: StudyConfig, **given) -> StudyConfig:
    """``--quick``: the whole pipeline (every table) on a small dataset, 2 seeds and one short epoch per run,
    in minutes; what the user set explicitly (``given``) wins."""
    return replace(cfg, **{**QUICK, **given})


def setting_overrides(setting: str) -> list[str]:
    """``faithful``: the modelling flags at the paper's values; ``short``: the ``tiny`` preset's own."""
    from .config import TrainConfig, get

    if setting == "short":
        return []
    return [f"{k}={str(get(TrainConfig(), k)).lower()}" for k in MODELLING_FLAGS]


def metric(node: dict, path: str) -> float:
    """The value at ``path`` (``a.b.c``); NaN where it is undefined (None)."""
    for key in path.split("."):
        node = node[key]
    return float("nan") if node is None else float(node)


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof = 1)."""
    a = np.asarray(values, np.float64)
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def paired(diff: list[float]) -> dict:
    """Paired differences over seeds: mean, std, 95 % CI (Student's t, n − 1 degrees of freedom), whether it
    excludes zero, and in how many seeds the first arm is lower."""
    from scipy.stats import t

    m, s = mean_std(diff)
    half = float(t.ppf(0.975, len(diff) - 1)) * s / np.sqrt(len(diff))
    return {"diff": diff, "mean": m, "std": s, "ci95": (m - half, m + half), "excludes_zero": bool(m - half > 0 or m + half < 0),
            "lower_in": sum(d < 0 for d in diff), "seeds": len(diff)}


def summarise(results: dict[int, dict[str, dict]], table: Table) -> dict:
    """``results[seed][arm]`` = {"eval": metrics.json, "drive": the drive aggregate or None} -> per metric: each
    arm's values by seed and mean ± std, and each pair's paired statistics."""
    seeds = sorted(results)
    out = {}
    for label in table.metrics or METRICS:
        m = METRICS[label]
        if any(results[s][a].get(m.source) is None for s in seeds for a in table.arms):
            continue  # closed-loop metrics when the study was run open loop only
        vals = {a: [m.scale * metric(results[s][a][m.source], m.path) for s in seeds] for a in table.arms}
        if any(np.isnan(v) for vs in vals.values() for v in vs):
            continue  # undefined in some run (efficiency where no vehicle drove near the ego): see markdown
        out[label] = {"seeds": seeds, "values": vals, "mean_std": {a: mean_std(v) for a, v in vals.items()},
                      "pairs": {f"{a} − {b}": paired([x - y for x, y in zip(vals[a], vals[b])])
                                for a, b in table.pairs}}
    return out


def _signed(fmt: str, v: float) -> str:
    return ("+" if v >= 0 else "") + fmt.format(v)


def markdown(summary: dict, table: Table) -> str:
    """One row per metric: each arm's mean ± std, then per pair the mean difference, its 95 % CI, whether it
    excludes zero, and in how many seeds the first arm is lower; then the per-seed differences."""
    seeds = next(iter(summary.values()))["seeds"]
    head = ["metric", *(f"{a} mean ± std" for a in table.arms)]
    for a, b in table.pairs:
        head += [f"{a} − {b}: mean [95 % CI]", "CI excludes 0", f"{a} lower in"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, r in summary.items():
        fmt = METRICS[label].fmt
        row = [label, *(f"{fmt.format(m)} ± {fmt.format(s)}" for m, s in (r["mean_std"][a] for a in table.arms))]
        for p in r["pairs"].values():
            lo, hi = p["ci95"]
            row += [f"{_signed(fmt, p['mean'])} [{_signed(fmt, lo)}, {_signed(fmt, hi)}]", "yes" if p["excludes_zero"] else "no",
                    f"{p['lower_in']}/{p['seeds']} seeds"]
        lines.append("| " + " | ".join(row) + " |")
    missing = [label for label in table.metrics or METRICS if label not in summary]
    if missing:
        lines += ["", f"Left out, because undefined in some run or not measured: {', '.join(missing)}."]
    lines += ["", "Paired differences seed by seed (" + ", ".join(f"seed {s}" for s in seeds) + "):", ""]
    for label, r in summary.items():
        fmt = METRICS[label].fmt
        lines.append(f"* {label}: " + "; ".join(f"{name}: " + ", ".join(_signed(fmt, d) for d in p["diff"])
                                               for name, p in r["pairs"].items()))
    return "\n".join(lines)


def ensure_driven(name: str, run: Path, checkpoints: dict[str, str], cfg: StudyConfig, log=print, references=()) -> dict:
    """``echop drive`` on the study's route set; resumed route by route, redriven when the checkpoint changed."""
    from .closed_loop.drive import DriveConfig, drive

    log(f"[drive] {name}: echop drive --routes {cfg.routes}")
    res = drive(DriveConfig(routes=cfg.routes, out=str(run / "drive"), checkpoints=checkpoints, references=tuple(references),
                            render_size=cfg.image_size, max_routes=cfg.max_routes, restart_stale=True),
                log=lambda m: None)
    return res["planners"]


def ensure_arm(label: str, seed: int, cfg: StudyConfig, base: list[str], paths: dict, log=print) -> tuple[dict, dict]:
    """One arm's run of one seed, trained, evaluated and driven (each stage reused or resumed): the training's
    record and ``{"eval": metrics.json, "drive": the arm's aggregate or None}``."""
    from .config import load

    arm, name = ARMS[label], f"{label}, seed {seed}"
    run = Path(cfg.out) / f"seed{seed}" / arm.folder
    tcfg = load("tiny", None, [*setting_overrides(cfg.setting), *arm.overrides, *base, f"run_dir={run}", f"seed={seed}"])
    trained = ensure_trained(name, tcfg, log)
    ckpt = Path(trained["checkpoint"])
    evaluated = ensure_evaluated(name, ckpt, paths["val"], run / "eval", log)
    driven = ensure_driven(name, run, {label: str(ckpt)}, cfg, log)[label] if cfg.closed_loop else None
    return trained, {"eval": evaluated, "drive": driven}


def study(cfg: StudyConfig = StudyConfig(), log=print) -> Path:
    """Run (or continue) the study; returns the path of ``study.md``. With one seed, only that seed's runs are
    made (a share of a study split across processes or machines) and its folder is returned."""
    from .config import load
    from .data.infos import load_infos

    cfg.validate()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    root = ensure_dataset(cfg.synth(), log)
    paths = ensure_infos(root, VERSION, log)
    train_infos, meta = load_infos(paths["train"])
    val_infos, _ = load_infos(paths["val"])
    drop_stale_runs(out, ["ego_mlp", *(f"seed{s}" for s in cfg.seeds)], {"tables_digest": meta["tables_digest"], "setting": cfg.setting}, log)
    base = [f"train_infos={paths['train']}", f"val_infos={paths['val']}", f"optim.epochs={cfg.epochs}", f"save_every={cfg.save_every}",
            "keep_last=1"]
    if len(cfg.seeds) == 1:  # one share of a study split across processes or machines: its runs, no tables
        for label in cfg.arms():
            ensure_arm(label, cfg.seeds[0], cfg, base, paths, log)
        log(f"[study] seed {cfg.seeds[0]}: its runs are made; the tables need two seeds or more: run echop study again "
            "with all of them and the same --out")
        return out / f"seed{cfg.seeds[0]}"
    references = ensure_driven("the references", out / "drive_references", {}, cfg, log,
                               ("expert", "constant velocity")) if cfg.closed_loop else {}
    mlp_cfg = load("tiny", None, [*base, "planner=ego_mlp", f"run_dir={out / 'ego_mlp'}", f"seed={cfg.seeds[0]}"])
    mlp = ensure_evaluated("ego-status MLP", Path(ensure_trained("ego-status MLP", mlp_cfg, log)["checkpoint"]), paths["val"],
                           out / "ego_mlp" / "eval", log)  # the reference without cameras, one seed
    results, runs = {}, {}
    for seed in cfg.seeds:
        for label in cfg.arms():
            trained, results.setdefault(seed, {})[label] = ensure_arm(label, seed, cfg, base, paths, log)
            runs[f"{label}, seed {seed}"] = {k: trained[k] for k in ("steps", "train_seconds")}
    some = next(iter(runs.values()))
    flags = "the paper's modelling flags" if cfg.setting == "faithful" else "the tiny preset's short-budget flags"
    loop = "Open loop only."
    if cfg.closed_loop:
        subset = f" (its first {cfg.max_routes} routes)" if cfg.max_routes else ""
        refs = ", ".join(f"{r} DS {v['driving_score']:.2f}, SR {v['success_rate']:.1f} %" for r, v in references.items())
        loop = f"Closed loop: `echop drive --routes {cfg.routes}`{subset}; on it the references score: {refs}."
    intro = (f"Synthetic dataset `{root}` ({cfg.scenes} scenes, seed {cfg.synth_seed}, traffic x{cfg.traffic:g}): "
             f"{len(train_infos)} training and {len(val_infos)} validation keyframes. Preset `tiny`, setting `{cfg.setting}` "
             f"({flags}), {some['steps']} steps of batch 1 per run, seeds {', '.join(map(str, cfg.seeds))}; EMA weights. "
             f"Without cameras on this val split: constant velocity {mlp['constant_velocity']['uniad']['L2']['avg']:.3f} m L2 avg "
             f"(UniAD), the ego-status MLP {mlp['model']['uniad']['L2']['avg']:.3f} m (seed {cfg.seeds[0]}). {loop}")
    for key in [t for t in TABLES if t in cfg.tables or (t == "consistency" and "cfc" in cfg.tables)]:
        table = TABLES[key]
        summary = summarise(results, table)
        text = f"## {table.title}\n\n{intro}\n\n{markdown(summary, table)}\n"
        (out / f"{key}.md").write_text(text)
        (out / f"{key}.json").write_text(json.dumps({"config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
                                                     "summary": summary, "runs": runs, "references": references}, indent=1))
        log(text)
    parts = []  # every table made so far in this folder, unless with another setting or dataset
    for key in TABLES:
        made = read_json(out / f"{key}.json")
        if made and made["config"]["setting"] == cfg.setting and made["config"]["data"] == cfg.data:
            parts.append((out / f"{key}.md").read_text())
    path = out / "study.md"
    path.write_text("# echop study\n\n" + "\n".join(parts))
    return path

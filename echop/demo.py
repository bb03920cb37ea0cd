"""``echop demo`` (``make demo``): the whole system on the synthetic world, in stages that a re-run continues.

1. data: a small synthetic nuScenes-format dataset with dense traffic (kept in ``data/demo`` and reused
   while its settings match);
2. infos: ``echop prepare`` (reused unless stale);
3. training, preset ``tiny``, the same epochs and seed for each: the ego-status MLP (what ego status alone
   reaches, no camera), the SSR baseline and EchoP; checkpoints every ``save_every`` steps, so an
   interrupted run resumes from its last checkpoint, exactly;
4. evaluation of each (EMA weights) on the val split, with the constant-velocity baseline (reused while
   the checkpoint is the same);
5. figures: training curves, BEV figures and camera mosaics for one val keyframe per command, a GIF of a
   val scene;
6. ``runs/demo/report.md`` (``echop.report``), whose path is printed.

The stages are ``echop.stages``: Ctrl-C at any point leaves only complete files behind, so running
``make demo`` again continues where it stopped.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .ablate import ABLATIONS
from .errors import InputError
from .labels import COMMANDS
from .report import write_report
from .stages import VERSION, check_settings, drop_stale_runs, ensure_dataset, ensure_evaluated, ensure_infos, ensure_trained

# The trained models, in training order: the ego-status baseline (no camera), then the ablation runner's
# definitions of SSR (no cycle, SSR's own λ_futbev = 1.0) and EchoP. Run folders are the lower-case names.
MODELS = {"ego-status MLP": ["planner=ego_mlp"], "SSR": ABLATIONS["SSR (no CFC, λ_futbev=1.0)"],
          "EchoP": ABLATIONS["EchoP (CFC)"]}


def run_folder(name: str) -> str:
    return name.lower().replace("-status ", "_").replace(" ", "_")  # ego_mlp, ssr, echop


@dataclass(frozen=True)
class DemoConfig:
    data: str = "data/demo"
    out: str = "runs/demo"
    scenes: int = 15  # 12 train + 3 val scenes of 20 s
    # Chosen from the scenes' routes alone, before any training: its val scenes turn right (intersection)
    # and left (roundabout) and hold a highway, so that command following and collisions can be measured.
    synth_seed: int = 2
    keyframes: int = 40
    image_size: tuple[int, int] = (640, 360)
    traffic: float = 2.5  # denser than the default mix: 4.3 scored agents per val keyframe instead of 0.6
    recovery_every: float = 0.0  # [s] recovery data: disturbed twins of the training scenes (0: none; echop synth)
    signals: float = 0.0  # the share of intersection scenes with traffic lights or stop signs (echop synth --signals)
    epochs: int = 4  # 1920 steps of batch 1 (6, 2880 steps, would exceed make demo's 20 min)
    seed: int = 0
    save_every: int = 50
    drive_routes: str = "demo"  # closed loop: one route per family of echop drive's default set (v3) and one with lights
    drive_max_routes: int = 0  # 0: all routes of drive_routes

    def validate(self) -> None:
        check_settings(self.scenes, self.epochs, self.traffic, self.seed)
        if not 0 <= self.signals <= 1:
            raise InputError(f"--signals must be a share between 0 and 1 (got {self.signals})")

    def synth(self):
        from .synth.generate import SynthConfig

        return SynthConfig(out=self.data, scenes=self.scenes, seed=self.synth_seed, keyframes=self.keyframes,
                           width=self.image_size[0], height=self.image_size[1], version=VERSION, traffic=self.traffic,
                           recovery_every=self.recovery_every, signals=self.signals)


def figure_samples(infos: list[dict]) -> list[int]:
    """One val keyframe per command (the one whose GT plan turns or travels the most), in COMMANDS order."""
    picks = []
    for k, _ in enumerate(COMMANDS):
        cands = [i for i, info in enumerate(infos) if info["fut_valid_flag"] and int(np.argmax(info["gt_ego_fut_cmd"])) == k]
        if cands:
            reach = [abs(np.sum(infos[i]["gt_ego_fut_trajs"], 0)[0 if k < 2 else 1]) for i in cands]
            picks.append(cands[int(np.argmax(reach))])
    return picks


def dataset_summary(root: Path, paths: dict[str, Path]) -> dict:
    from .data.infos import load_infos

    train, val = (load_infos(paths[s])[0] for s in ("train", "val"))
    with_future = [i for i in train + val if i["fut_valid_flag"]]
    cmds = np.array([int(np.argmax(i["gt_ego_fut_cmd"])) for i in with_future])
    return {"dataroot": str(root), "scenes": len({i["scene_token"] for i in train + val}), "train_samples": len(train),
            "val_samples": len(val), "commands": {c: float(np.mean(cmds == k)) for k, c in enumerate(COMMANDS)}}


DRIVE_GIF = "intersection-00"


def ensure_driven(cfg: DemoConfig, out: Path, checkpoints: dict[str, str], log=print) -> dict:
    """``echop drive`` of the references and the trained models on the demo route set, with cameras rendered at
    the dataset's image size (reused route by route while the checkpoints are the same); returns what the
    report shows."""
    from .closed_loop.drive import DriveConfig, drive, markdown

    log(f"[closed loop] echop drive --routes {cfg.drive_routes}: the expert, constant velocity and the three models")
    res = drive(DriveConfig(routes=cfg.drive_routes, out=str(out / "drive"), checkpoints=checkpoints, gif=(DRIVE_GIF,),
                            render_size=cfg.image_size, max_routes=cfg.drive_max_routes, restart_stale=True),
                log=lambda m: log(f"[closed loop] {m}"))
    return {"table": markdown(res), "results": "drive/results.json", "gif": f"drive/echop/{DRIVE_GIF}.gif",
            "planners": {k: {m: v.get(m) for m in ("driving_score", "success_rate", "efficiency", "comfort")}
                         for k, v in res["planners"].items()}}


def demo(cfg: DemoConfig = DemoConfig(), log=print) -> Path:
    """Run every stage (each reused when complete); returns the report's path."""
    from .config import departures, load
    from .data.infos import load_infos
    from .viz import training_curves, visualize

    cfg.validate()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    root = ensure_dataset(cfg.synth(), log)
    paths = ensure_infos(root, VERSION, log)
    drop_stale_runs(out, [run_folder(m) for m in MODELS],
                    {"tables_digest": load_infos(paths["train"])[1]["tables_digest"], "seed": cfg.seed}, log)
    runs, train_cfg = {}, None
    for name, overrides in MODELS.items():
        train_cfg = load("tiny", None, [*overrides, f"train_infos={paths['train']}", f"val_infos={paths['val']}",
                                        f"run_dir={out / run_folder(name)}", f"optim.epochs={cfg.epochs}", f"seed={cfg.seed}",
                                        f"save_every={cfg.save_every}", "keep_last=1", "log_every=5"])
        runs[name] = ensure_trained(name, train_cfg, log)
        runs[name]["metrics"] = ensure_evaluated(name, Path(runs[name]["checkpoint"]), paths["val"],
                                                 out / run_folder(name) / "eval", log)
        runs[name]["departures"] = departures(train_cfg)
    log("[figures] training curves, BEV figures, camera mosaics, scene GIF")
    curves = training_curves({m: out / run_folder(m) for m in ("EchoP", "SSR")}, out / "curves.png")
    val, _ = load_infos(paths["val"])
    samples = figure_samples(val)
    figs = visualize(runs["EchoP"]["checkpoint"], str(paths["val"]), str(out / "figures"), samples,
                     second=runs["SSR"]["checkpoint"], scene=0)
    rel = [str(p.relative_to(out)) for p in figs]
    closed_loop = ensure_driven(cfg, out, {m: runs[m]["checkpoint"] for m in ("EchoP", "SSR", "ego-status MLP")}, log)
    results = {
        "dataset": dataset_summary(root, paths) | {"traffic": cfg.traffic},
        "budget": {"preset": "tiny", "epochs": cfg.epochs, "steps": runs["EchoP"]["steps"], "batch_size": train_cfg.batch_size,
                   "seed": cfg.seed},
        "runs": runs,
        "curves": str(curves.relative_to(out)),
        "figures": {"bev": [p for p in rel if Path(p).name.startswith("bev_")],
                    "cams": [p for p in rel if Path(p).name.startswith("cams_")],
                    "animation": next((p for p in rel if p.endswith(".gif")), None)},
        "closed_loop": closed_loop,
    }
    return write_report(results, out)

"""``echop demo`` (``make demo``): the whole system on the synthetic world, in stages that a re-run continues.

1. data: a small synthetic nuScenes-format dataset (kept in ``data/demo`` and reused while its settings match);
2. infos: ``echop prepare`` (reused unless stale);
3. training: the SSR baseline and EchoP, preset ``tiny``, the same epochs and seed; checkpoints every
   ``save_every`` steps, so an interrupted run resumes from its last checkpoint, exactly;
4. evaluation of both (EMA weights) on the val split, with the constant-velocity baseline (reused while
   the checkpoint is the same);
5. figures: training curves, BEV figures and camera mosaics for one val keyframe per command, a GIF of a
   val scene;
6. ``runs/demo/report.md`` (``echop.report``), whose path is printed.

Ctrl-C at any point leaves only complete files behind (all writes are atomic or redone), so running
``make demo`` again continues where it stopped.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .ablate import ABLATIONS
from .errors import InputError
from .labels import COMMANDS
from .report import write_report

# The two trained models: the ablation runner's definitions (SSR: no cycle, SSR's own λ_futbev = 1.0).
MODELS = {"SSR": ABLATIONS["SSR (no CFC, λ_futbev=1.0)"], "EchoP": ABLATIONS["EchoP (CFC)"]}
VERSION = "v1.0-synth"


@dataclass(frozen=True)
class DemoConfig:
    data: str = "data/demo"
    out: str = "runs/demo"
    scenes: int = 10  # 8 train + 2 val scenes of 20 s
    synth_seed: int = 1  # its 10 scenes: right 19.7 %, left 18.8 %, straight 61.5 % of the keyframes
    keyframes: int = 40
    image_size: tuple[int, int] = (640, 360)
    epochs: int = 2
    seed: int = 0
    save_every: int = 50


def read_json(path: Path) -> dict | None:
    """The JSON object in ``path``, or None when it is missing or was cut short by an interruption."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def write_json(path: Path, data: dict) -> None:
    """Atomic: a temp file, then rename, so an interrupted write leaves the previous file or none."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def ensure_dataset(cfg: DemoConfig, log=print) -> Path:
    """Generate the dataset unless ``cfg.data`` already holds one made with the same settings."""
    from tqdm import tqdm

    from .synth.generate import SynthConfig, generate

    root = Path(cfg.data)
    meta_path = root / "echop_synth.json"
    if meta_path.is_file():
        saved = (read_json(meta_path) or {}).get("config", {})
        wanted = {"scenes": cfg.scenes, "seed": cfg.synth_seed, "keyframes": cfg.keyframes, "width": cfg.image_size[0],
                  "height": cfg.image_size[1], "version": VERSION}
        if all(saved.get(k) == v for k, v in wanted.items()):
            log(f"[data] reusing {root} ({cfg.scenes} scenes, seed {cfg.synth_seed}; delete it to regenerate)")
            return root
        log(f"[data] {root} was generated with other settings; regenerating it")
    elif root.exists() and any(root.iterdir()):
        raise InputError(f"{root} is not empty and holds no echop synthetic dataset (no echop_synth.json); "
                         f"the demo will not overwrite it: pass another --data folder")
    synth = SynthConfig(out=str(root), scenes=cfg.scenes, seed=cfg.synth_seed, keyframes=cfg.keyframes,
                        width=cfg.image_size[0], height=cfg.image_size[1], version=VERSION, overwrite=True)
    with tqdm(total=cfg.scenes, unit="scene", desc="[data] echop synth") as bar:
        generate(synth, progress=lambda s: bar.update(1))
    return root


def ensure_infos(root: Path, log=print) -> dict[str, Path]:
    from tqdm import tqdm

    from .data.prepare import prepare

    bars = []  # opened on the first keyframe built, so reused infos draw no empty bar

    def tick():
        if not bars:
            bars.append(tqdm(unit="keyframe", desc="[infos] echop prepare"))
        bars[0].update(1)

    try:
        return prepare(str(root), VERSION, str(root.parent / "infos" / f"{root.name}_{{split}}.pkl"), progress=tick,
                       log=lambda m: log(f"[infos] {m}"))
    finally:
        for bar in bars:
            bar.close()


def drop_stale_runs(out: Path, made_from: dict, log=print) -> None:
    """Runs trained on another dataset or with another seed cannot be continued: remove them."""
    import shutil

    record = out / "made_from.json"
    if record.is_file() and read_json(record) != made_from:
        stale = [out / m.lower() for m in MODELS if (out / m.lower()).exists()]
        if stale:
            log(f"[train] {out} holds runs from another dataset or seed; starting them afresh")
        for run in stale:
            shutil.rmtree(run)
    write_json(record, made_from)


def ensure_trained(name: str, tcfg, log=print) -> dict:
    """Train (or resume, or reuse) one run: its final checkpoint, steps and training seconds (summed over resumes)."""
    from .train import load_checkpoint, train

    run = Path(tcfg.run_dir)
    ckpts = sorted((run / "checkpoints").glob("step_*.pt"))
    timing = run / "train_seconds.json"  # wall time spent training, interrupted attempts included
    before = (read_json(timing) or {}).get("seconds", 0.0) if ckpts else 0.0
    resume = None
    if ckpts:
        state = load_checkpoint(ckpts[-1])
        if state["epoch"] >= tcfg.optim.epochs:
            log(f"[train] {name}: finished ({state['step']} steps), reused {ckpts[-1]}")
            return {"checkpoint": str(ckpts[-1]), "steps": state["step"], "train_seconds": before}
        resume = str(ckpts[-1])
        log(f"[train] {name}: resuming from {resume} (step {state['step']})")
    else:
        log(f"[train] {name}: {tcfg.optim.epochs} epochs into {run}")
    run.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    try:
        summary = train(tcfg, resume=resume, log=lambda m: log(f"[train] {name}: {m}"))
    finally:
        seconds = before + time.time() - t0
        write_json(timing, {"seconds": seconds})
    return {"checkpoint": summary["last_checkpoint"], "steps": summary["steps"], "train_seconds": seconds}


def ensure_evaluated(name: str, ckpt: Path, val: Path, out: Path, log=print) -> dict:
    from .evaluate import evaluate

    path = out / "metrics.json"
    metrics = read_json(path)
    if metrics is not None and metrics.get("checkpoint") == str(ckpt):
        log(f"[eval] {name}: reusing {path}")
        return metrics
    log(f"[eval] {name}: {ckpt}")
    return evaluate(str(ckpt), str(val), str(out), log=lambda m: log(f"[eval] {name}:\n{m}"))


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


def demo(cfg: DemoConfig = DemoConfig(), log=print) -> Path:
    """Run every stage (each reused when complete); returns the report's path."""
    from .config import load
    from .data.infos import load_infos
    from .viz import training_curves, visualize

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    root = ensure_dataset(cfg, log)
    paths = ensure_infos(root, log)
    drop_stale_runs(out, {"tables_digest": load_infos(paths["train"])[1]["tables_digest"], "seed": cfg.seed}, log)
    runs, train_cfg = {}, None
    for name, overrides in MODELS.items():
        train_cfg = load("tiny", None, [*overrides, f"train_infos={paths['train']}", f"val_infos={paths['val']}",
                                        f"run_dir={out / name.lower()}", f"optim.epochs={cfg.epochs}", f"seed={cfg.seed}",
                                        f"save_every={cfg.save_every}", "keep_last=1", "log_every=5"])
        runs[name] = ensure_trained(name, train_cfg, log)
        runs[name]["metrics"] = ensure_evaluated(name, Path(runs[name]["checkpoint"]), paths["val"],
                                                 out / name.lower() / "eval", log)
    log("[figures] training curves, BEV figures, camera mosaics, scene GIF")
    curves = training_curves({m: out / m.lower() for m in ("EchoP", "SSR")}, out / "curves.png")
    val, _ = load_infos(paths["val"])
    samples = figure_samples(val)
    figs = visualize(runs["EchoP"]["checkpoint"], str(paths["val"]), str(out / "figures"), samples,
                     second=runs["SSR"]["checkpoint"], scene=0)
    rel = [str(p.relative_to(out)) for p in figs]
    results = {
        "dataset": dataset_summary(root, paths),
        "budget": {"preset": "tiny", "epochs": cfg.epochs, "steps": runs["EchoP"]["steps"], "batch_size": train_cfg.batch_size,
                   "seed": cfg.seed},
        "runs": runs,
        "curves": str(curves.relative_to(out)),
        "figures": {"bev": [p for p in rel if Path(p).name.startswith("bev_")],
                    "cams": [p for p in rel if Path(p).name.startswith("cams_")],
                    "animation": next((p for p in rel if p.endswith(".gif")), None)},
    }
    return write_report(results, out)

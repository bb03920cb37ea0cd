"""Resumable stages shared by ``echop demo`` and ``echop study``: each one reuses its finished output,
continues an interrupted one, or makes it, so that a run stopped at any point (Ctrl-C) continues where
it stopped. All writes are atomic or redone.

* ``ensure_dataset``: a synthetic nuScenes-format dataset, reused while its generator settings match;
* ``ensure_infos``: ``echop prepare`` (reused unless stale);
* ``drop_stale_runs``: training runs made from another dataset or seed are started afresh;
* ``ensure_trained``: train, resume from the last checkpoint, or reuse a finished run;
* ``ensure_evaluated``: ``echop eval``, reused while the checkpoint is the same.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

from .errors import InputError

VERSION = "v1.0-synth"


def check_settings(scenes: int, epochs: int, traffic: float, seed: int) -> None:
    """The demo's and the study's own arguments, checked before anything is written."""
    if scenes < 5:
        raise InputError(f"--scenes must be at least 5, so that the val split has a scene (got {scenes})")
    if epochs < 1:
        raise InputError(f"--epochs must be at least 1 (got {epochs})")
    if not 0.1 <= traffic <= 5:
        raise InputError(f"--traffic must be between 0.1 and 5 (got {traffic})")
    if seed < 0:
        raise InputError(f"--seed must be >= 0 (got {seed})")


def read_json(path: Path) -> dict | None:
    """The JSON object in ``path``, or None when it is missing or was cut short by an interruption."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def write_json(path: Path, data: dict) -> None:
    """Atomic: a temp file, then rename, so an interrupted write leaves the previous file or none."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def ensure_dataset(synth, log=print) -> Path:
    """Generate ``synth`` (a ``SynthConfig``) unless its folder already holds a dataset made with the same
    settings. A non-empty folder that holds no echop dataset is never overwritten."""
    from dataclasses import asdict

    from tqdm import tqdm

    from .synth.generate import SYNTH_FORMAT, generate, total_scenes

    root = Path(synth.out)
    meta_path = root / "echop_synth.json"
    wanted = {k: v for k, v in asdict(synth).items() if k not in ("out", "workers", "overwrite")}
    if meta_path.is_file():
        meta = read_json(meta_path) or {}
        saved = meta.get("config", {})
        saved.setdefault("traffic", 1.0)  # datasets from before the traffic setting
        saved.setdefault("recovery_every", 0.0)  # and before recovery data
        same = all(saved.get(k) == (list(v) if isinstance(v, tuple) else v) for k, v in wanted.items())
        if same and meta.get("format", 1) == SYNTH_FORMAT:
            log(f"[data] reusing {root} ({synth.scenes} scenes, seed {synth.seed}; delete it to regenerate)")
            return root
        log(f"[data] {root} was generated {'with other settings' if not same else 'by an older echop'}; regenerating it")
    elif root.exists() and any(root.iterdir()):
        raise InputError(f"{root} is not empty and holds no echop synthetic dataset (no echop_synth.json); "
                         f"it will not be overwritten: pass another --data folder")
    from dataclasses import replace

    with tqdm(total=total_scenes(synth), unit="scene", desc="[data] echop synth") as bar:
        generate(replace(synth, overwrite=True), progress=lambda s: bar.update(1))
    return root


def ensure_dagger(cfg, log=print) -> Path:
    """``echop dagger`` with ``cfg`` (a ``DaggerConfig``) unless its folder already holds the data of the same
    settings, base dataset and learner checkpoint."""
    from dataclasses import replace

    from tqdm import tqdm

    from .closed_loop.dagger import dagger, scenes_to_drive, settings, summary_line

    root = Path(cfg.out)
    meta = read_json(root / "echop_synth.json") if (root / "echop_synth.json").is_file() else None
    if meta is not None and meta.get("dagger") == settings(cfg):
        log(f"[dagger] reusing {root} (delete it to drive again)")
        return root
    if meta is None and root.exists() and any(root.iterdir()):
        raise InputError(f"{root} is not empty and holds no echop dataset (no echop_synth.json); it will not be overwritten")
    with tqdm(total=len(scenes_to_drive(cfg)[1]), unit="scene", desc="[dagger]") as bar:
        summary = dagger(replace(cfg, overwrite=True), progress=lambda s: bar.update(1))
    log(f"[dagger] {root}: {summary_line(summary)} ({summary['seconds']:.0f} s)")
    return root


def ensure_infos(root: Path, version: str = VERSION, log=print) -> dict[str, Path]:
    """``echop prepare`` into ``<root>/../infos/<root name>_{split}.pkl``; reused unless stale."""
    from tqdm import tqdm

    from .data.prepare import prepare

    bars = []  # opened on the first keyframe built, so reused infos draw no empty bar

    def tick():
        if not bars:
            bars.append(tqdm(unit="keyframe", desc="[infos] echop prepare"))
        bars[0].update(1)

    try:
        return prepare(str(root), version, str(root.parent / "infos" / f"{root.name}_{{split}}.pkl"), progress=tick,
                       log=lambda m: log(f"[infos] {m}"))
    finally:
        for bar in bars:
            bar.close()


def drop_stale_runs(out: Path, runs: list[str], made_from: dict, log=print) -> None:
    """Runs (subfolders of ``out``) trained on another dataset or with another seed cannot be continued:
    remove them. ``made_from`` is recorded in ``out/made_from.json``."""
    record = out / "made_from.json"
    if record.is_file() and read_json(record) != made_from:
        stale = [out / r for r in runs if (out / r).exists()]
        if stale:
            log(f"[train] {out} holds runs from another dataset or seed; starting them afresh")
        for run in stale:
            shutil.rmtree(run)
    write_json(record, made_from)


def ensure_trained(name: str, tcfg, log=print) -> dict:
    """Train (or resume, or reuse) one run: its final checkpoint, steps and training seconds (summed over resumes)."""
    from .checkpoint import load_checkpoint
    from .train import train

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
    """``echop eval`` of ``ckpt`` (EMA weights) on ``val`` into ``out``; reused while the checkpoint is the same
    (and the metrics hold the camera-reliance diagnostic)."""
    from .evaluate import evaluate

    path = out / "metrics.json"
    metrics = read_json(path)
    if metrics is not None and metrics.get("checkpoint") == str(ckpt) and "camera" in metrics:  # (older: no diagnostic)
        log(f"[eval] {name}: reusing {path}")
        return metrics
    log(f"[eval] {name}: {ckpt}")
    return evaluate(str(ckpt), str(val), str(out), log=lambda m: log(f"[eval] {name}:\n{m}"))

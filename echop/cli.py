"""The ``echop`` command line. Each subcommand lives next to the code it runs."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .errors import EchopError, InputError
from .runtime import keep_freed_memory


def _image_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 640x360, got {text!r}") from None
    return w, h


def _synth(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .synth.generate import SynthConfig, generate, total_scenes, validate

    cfg = SynthConfig(out=args.out, scenes=args.scenes, seed=args.seed, keyframes=args.keyframes,
                      width=args.image_size[0], height=args.image_size[1],
                      families=tuple(f.strip() for f in args.families.split(",") if f.strip()),
                      version=args.version, workers=args.workers, overwrite=args.overwrite, traffic=args.traffic,
                      recovery_every=args.recovery_every, signals=args.signals)
    validate(cfg)  # before the progress bar, so a bad argument prints only its message
    bar = tqdm(total=total_scenes(cfg), unit="scene", desc="echop synth")
    summary = generate(cfg, progress=lambda s: (bar.update(1), bar.set_postfix_str(f"{s['name']} {s['family']}")))
    bar.close()
    n_kf = cfg.scenes * cfg.keyframes
    fams = {f: sum(s["family"] == f for s in summary["scenes"]) for f in cfg.families}
    print(json.dumps({"dataroot": args.out, "version": cfg.version, "scenes": cfg.scenes, "keyframes": n_kf,
                      "families": fams, "train": len(summary["split"]["train"]), "val": len(summary["split"]["val"]),
                      "seconds": summary["seconds"]}, indent=1))
    return 0


def _prepare(args: argparse.Namespace) -> int:
    from .data.prepare import prepare

    splits = tuple(s for s in args.splits.split(",") if s)
    if args.format == "bench2drive":
        from .data.bench2drive import prepare_bench2drive

        prepare_bench2drive(args.dataroot, args.out, splits, command_rule=args.b2d_command)
        return 0
    if not args.version:
        raise InputError("--version is required for nuScenes data (v1.0-trainval, v1.0-mini, v1.0-synth, ...)")
    prepare(args.dataroot, args.version, args.out, tuple(s for s in args.splits.split(",") if s), args.can_bus,
            not args.no_map)
    return 0


def _info(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from .model.echop import PRESETS, EchoP

    if args.config not in PRESETS:
        raise InputError(f"unknown config {args.config!r}; choose from {', '.join(PRESETS)}")
    cfg = PRESETS[args.config]()
    print(json.dumps({"config": args.config, **EchoP(cfg).parameter_counts(), "model": asdict(cfg)}, indent=1))
    return 0


def _score(args: argparse.Namespace) -> int:
    import numpy as np

    from .metrics import markdown_table, score

    try:
        with np.load(args.predictions, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read {args.predictions} as .npz ({e})") from None
    try:
        result = score(data)
    except InputError as e:
        raise InputError(f"{args.predictions}: {e}") from None
    print(markdown_table({args.predictions: result}))
    print(f"{result['num_samples']} valid samples")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


def _train(args: argparse.Namespace) -> int:
    from .config import load
    from .train import train

    summary = train(load(args.preset, args.config, args.overrides), resume=args.resume)
    print(json.dumps({"steps": summary["steps"], "last_checkpoint": summary["last_checkpoint"],
                      "skipped_samples": len(summary["skipped"])}))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from .evaluate import evaluate

    evaluate(args.checkpoint, args.infos, args.out, args.weights, args.max_samples, args.subset, compile=args.compile,
             amp=args.amp)
    return 0


def _export_weights(args: argparse.Namespace) -> int:
    from .checkpoint import export_weights

    print(export_weights(args.checkpoint, args.out, args.weights))
    return 0


def _export(args: argparse.Namespace) -> int:
    from .export import run_export

    return run_export(args)


def _ablate(args: argparse.Namespace) -> int:
    from .ablate import ablate

    ablate(args.preset, args.out, args.overrides, [s for s in args.only.split(";") if s] if args.only else None)
    return 0


def _viz(args: argparse.Namespace) -> int:
    from .viz import visualize

    try:
        samples = [int(s) for s in args.samples.split(",") if s]
    except ValueError:
        raise InputError(f"--samples must be comma-separated info indices such as 0,10 (got {args.samples!r})") from None
    paths = visualize(args.checkpoint, args.data, args.out, samples, args.second, args.scene, args.version)
    print("\n".join(str(p) for p in paths))
    return 0


def _demo(args: argparse.Namespace) -> int:
    from .demo import DemoConfig, demo

    cfg = DemoConfig(data=args.data, out=args.out, scenes=args.scenes, synth_seed=args.synth_seed, traffic=args.traffic,
                     epochs=args.epochs, seed=args.seed, signals=args.signals)
    return _resumable("demo", lambda: demo(cfg))


def _study(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from .study import StudyConfig, quick, study

    given = {}
    if args.seeds is not None:
        try:
            given["seeds"] = tuple(int(s) for s in args.seeds.split(","))
        except ValueError:
            raise InputError(f"--seeds must be comma-separated integers such as 0,1,2 (got {args.seeds!r})") from None
    if args.tables is not None:
        given["tables"] = tuple(t.strip() for t in args.tables.split(",") if t.strip())
    for key in ("data", "out", "scenes", "synth_seed", "traffic", "epochs", "routes", "max_routes"):
        if getattr(args, key) is not None:
            given[key] = getattr(args, key)
    cfg = StudyConfig(setting=args.setting)
    cfg = quick(cfg, **given) if args.quick else replace(cfg, **given)
    if cfg.setting == "short" and "out" not in given:  # never into the faithful study's runs
        cfg = replace(cfg, out=f"{cfg.out}_short")
    return _resumable("study", lambda: study(cfg))


def _resumable(name: str, run) -> int:
    """Run a staged job; Ctrl-C keeps what is finished and says how to continue."""
    t0 = time.time()
    try:
        path = run()
    except KeyboardInterrupt:
        print(f"\nechop {name}: interrupted; everything finished so far is kept: run it again to continue", file=sys.stderr)
        return 130
    print(f"report: {path} (this run of echop {name}: {(time.time() - t0) / 60:.1f} min)")
    return 0


def _report(args: argparse.Namespace) -> int:
    from .report import ReportError, readme_figure, update_readme, write_report

    path = Path(args.run) / "results.json"
    if not path.is_file():
        raise ReportError(f"{path} does not exist; run `echop demo` (or `make demo`) first")
    results = json.loads(path.read_text())
    print(f"report: {write_report(results, Path(args.run))}")
    if args.readme:
        update_readme(Path(args.readme), results)
        print(f"updated the demo results in {args.readme}")
    if args.figure:
        print(f"README figure: {readme_figure(results, Path(args.run), Path(args.figure), args.figure_index)}")
    return 0


def _drive(args: argparse.Namespace) -> int:
    from .closed_loop.drive import DriveConfig, drive

    checkpoints = {}
    for item in args.checkpoint or []:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise InputError(f"--checkpoint expects NAME=PATH, e.g. EchoP=runs/demo/echop/checkpoints/best.pt (got {item!r})")
        checkpoints[name] = path
    refs = tuple(r.strip() for r in args.references.split(",") if r.strip())
    cfg = DriveConfig(routes=args.routes, out=args.out, checkpoints=checkpoints, references=refs,
                      plan_every=args.plan_every, command=args.nav_command, render_size=args.render_size,
                      gif=tuple(g for g in args.gif.split(",") if g), weights=args.weights, max_routes=args.max_routes,
                      workers=args.workers, pid_frame=args.pid_frame)
    drive(cfg)
    return 0


def _dagger(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .closed_loop.dagger import DaggerConfig, dagger, scenes_to_drive, summary_line, validate

    cfg = DaggerConfig(checkpoint=args.checkpoint, data=args.data, out=args.out, beta=args.beta, takeover_m=args.takeover_m,
                       pid_frame=args.pid_frame, weights=args.weights, seed=args.seed, first_scene=args.first_scene,
                       max_scenes=args.max_scenes, workers=args.workers, overwrite=args.overwrite)
    validate(cfg)
    bar = tqdm(total=len(scenes_to_drive(cfg)[1]), unit="scene", desc="echop dagger")
    summary = dagger(cfg, progress=lambda s: (bar.update(1), bar.set_postfix_str(f"{s['dagger_of']} {s['family']}")))
    bar.close()
    print(f"{args.out}: {summary_line(summary)} ({summary['seconds']:.0f} s); build its infos with "
          f"`echop prepare --dataroot {args.out} --version {summary['version']} --splits train "
          f"--out {Path(args.out).parent / 'infos' / Path(args.out).name}_train.pkl`")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="echop", description="Echo Planning for Autonomous Driving")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("synth", help="generate a synthetic dataset in the nuScenes on-disk format")
    p.add_argument("--out", required=True, help="dataroot to create")
    p.add_argument("--scenes", type=int, required=True, help="number of 20 s scenes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keyframes", type=int, default=40, help="keyframes per scene (2 Hz; 40 = 20 s)")
    p.add_argument("--image-size", type=_image_size, default=(640, 360), help="WIDTHxHEIGHT, e.g. 640x360 or 1600x900")
    p.add_argument("--families", default="intersection,roundabout,highway,merge",
                   help="comma-separated scenario families")
    p.add_argument("--version", default="v1.0-synth", help="table folder name, v1.0-<name>")
    p.add_argument("--traffic", type=float, default=1.0, help="traffic density multiplier (0.1-5; 1 = the default mix)")
    p.add_argument("--recovery-every", type=float, default=0.0, metavar="SECONDS",
                   help="recovery data: add a twin of each training scene whose expert is disturbed off the lane "
                        "centre about this often (0: none; 3-60 s)")
    p.add_argument("--signals", type=float, default=0.0, metavar="SHARE",
                   help="the share of intersection scenes with traffic lights or stop signs, half each (0-1; 0: none)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (the output does not depend on it)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    p.set_defaults(func=_synth)

    p = sub.add_parser("prepare", help="build the VAD-style planning infos of a nuScenes dataroot")
    p.add_argument("--dataroot", required=True)
    p.add_argument("--format", choices=("nuscenes", "bench2drive"), default="nuscenes",
                   help="nuscenes (through nuscenes-devkit) or bench2drive (its anno/*.json.gz clips)")
    p.add_argument("--version", help="nuScenes table folder: v1.0-trainval, v1.0-mini, v1.0-synth, ...")
    p.add_argument("--b2d-command", choices=("roadoption", "vad"), default="roadoption",
                   help="Bench2Drive command labels: command_near by the agent's mapping (a), or VAD's final-waypoint rule")
    p.add_argument("--out", required=True, help="pickle path; '{split}' in it is replaced, else _<split> is added")
    p.add_argument("--splits", default="train,val")
    p.add_argument("--can-bus", default=None, help="folder holding can_bus/ (default: dataroot or its parent)")
    p.add_argument("--no-map", action="store_true", help="skip the map vectors (visualisation only)")
    p.set_defaults(func=_prepare)

    p = sub.add_parser("info", help="parameter counts and settings of a model preset")
    p.add_argument("--config", default="paper", help="preset name: paper or tiny")
    p.set_defaults(func=_info)

    p = sub.add_parser("score", help="L2 and collision rate (VAD and UniAD protocols) of a predictions .npz")
    p.add_argument("predictions", help=".npz with pred_traj, gt_traj, gt_mask, agent_fut_box, agent_fut_mask, agent_category")
    p.add_argument("--json", help="also write the metrics here")
    p.set_defaults(func=_score)

    p = sub.add_parser("train", help="train EchoP (or the SSR baseline with model.cfc=false); works under torchrun")
    p.add_argument("--preset", default="paper", help="paper or tiny")
    p.add_argument("--config", help="YAML file of overrides")
    p.add_argument("--resume", help="checkpoint to continue from, exactly")
    p.add_argument("overrides", nargs="*", help="key=value, e.g. train_infos=data/infos/synth_train.pkl model.cfc=false")
    p.set_defaults(func=_train)

    p = sub.add_parser("eval", help="open-loop evaluation of a checkpoint on the val infos")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--infos", help="val info pickle (default: val_infos of the checkpoint's config)")
    p.add_argument("--out", default="runs/eval", help="folder for predictions.npz and metrics.json")
    p.add_argument("--weights", choices=("ema", "raw"), default="ema")
    p.add_argument("--max-samples", type=int, default=0)
    p.add_argument("--subset", type=int, default=0, help="score N samples spread evenly over the infos, the ones "
                   "`echop train subset=N` trains on (an overfitting check: pass the training infos)")
    p.add_argument("--compile", action="store_true", help="torch.compile the backbone and BEV encoder with frozen "
                   "weights: faster per frame after a one-off compile of minutes (benchmarks.bench_model measures it)")
    p.add_argument("--amp", choices=("none", "bf16"), default="none", help="bf16: the forward under CPU bfloat16 "
                   "autocast, to measure its effect on the metrics (on CPUs without AVX-512 BF16 or AMX it is slower)")
    p.set_defaults(func=_eval)

    p = sub.add_parser("export-weights", help="a checkpoint's weights as .safetensors (no pickle), the config inside; "
                       "eval and viz take it as --checkpoint")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--out", required=True, help="path ending in .safetensors")
    p.add_argument("--weights", choices=("ema", "raw"), default="ema")
    p.set_defaults(func=_export_weights)

    p = sub.add_parser("export", help="the inference path (six images, lidar2img, can_bus, previous BEV, command -> "
                       "trajectory, BEV) as ONNX, checked with onnxruntime, or as a torch.export program")
    p.add_argument("--checkpoint", required=True, help="a training checkpoint or .safetensors of EchoP/SSR")
    p.add_argument("--format", choices=("onnx", "torch-export"), default="onnx")
    p.add_argument("--out", default="runs/export/echop.onnx", help="file to write (.onnx, or .pt2 for torch-export)")
    p.add_argument("--weights", choices=("ema", "raw"), default="ema")
    p.add_argument("--opset", type=int, default=18)
    p.add_argument("--check", metavar="INFOS", help="an info pickle: compare onnxruntime with PyTorch on its first samples")
    p.add_argument("--check-samples", type=int, default=8)
    p.set_defaults(func=_export)

    p = sub.add_parser("ablate", help="train + evaluate the ablation list and write one comparison table")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--out", default="runs/ablations")
    p.add_argument("--only", help="';'-separated subset of the ablation names")
    p.add_argument("overrides", nargs="*", help="key=value applied to every run (train_infos=..., val_infos=..., max_steps=...)")
    p.set_defaults(func=_ablate)

    p = sub.add_parser("viz", help="BEV figures (paper Fig. 3 style) and camera mosaics with the planned trajectory")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="an info pickle from `echop prepare`, or a nuScenes dataroot (real or "
                   "synthetic; its val infos are built into --out once)")
    p.add_argument("--version", help="table folder of a --data dataroot (default: the only v1.0-* there)")
    p.add_argument("--samples", default="0", help="comma-separated info indices ('' for none)")
    p.add_argument("--scene", type=int, help="also write a GIF of this scene (index in the infos' scene order)")
    p.add_argument("--second", help="a second checkpoint drawn beside the first (e.g. the SSR baseline)")
    p.add_argument("--out", default="runs/viz")
    p.set_defaults(func=_viz)

    from .demo import DemoConfig  # its defaults are the demo's

    d = DemoConfig()
    p = sub.add_parser("demo", help="the main job: data, SSR and EchoP training, evaluation, figures, runs/demo/report.md")
    p.add_argument("--data", default=d.data, help="dataset folder (generated once, reused while settings match)")
    p.add_argument("--out", default=d.out)
    p.add_argument("--scenes", type=int, default=d.scenes)
    p.add_argument("--synth-seed", type=int, default=d.synth_seed)
    p.add_argument("--epochs", type=int, default=d.epochs, help="training epochs of each model (2: about 5 min per camera model)")
    p.add_argument("--traffic", type=float, default=d.traffic, help="traffic density multiplier of the dataset")
    p.add_argument("--seed", type=int, default=d.seed, help="training seed, the same for every model")
    p.add_argument("--signals", type=float, default=d.signals, metavar="SHARE",
                   help="the share of the dataset's intersection scenes with traffic lights or stop signs (0: none)")
    p.set_defaults(func=_demo)

    from .study import QUICK, SETTINGS, TABLES, StudyConfig

    st = StudyConfig()
    p = sub.add_parser("study", help="the paper's ablations over seeds, open and closed loop: every arm trained per seed, "
                                     "mean ± std, paired differences with 95 %% confidence intervals")
    p.add_argument("--tables", help=f"comma-separated, from {', '.join(TABLES)} (default: {','.join(st.tables)}; "
                                    "consistency comes with cfc)")
    p.add_argument("--setting", choices=SETTINGS, default=st.setting,
                   help="faithful: the paper's modelling flags (world_model_grad=1 ...); short: the tiny preset's "
                        "short-budget flags (default --out gets the suffix _short)")
    p.add_argument("--quick", action="store_true",
                   help="the whole pipeline, every table, on a small dataset with 2 seeds and one short epoch per run "
                        f"(into {QUICK['out']}): a check in minutes before committing hours")
    p.add_argument("--data", help=f"dataset folder, generated once and reused while settings match (default {st.data})")
    p.add_argument("--out", help=f"default {st.out}")
    p.add_argument("--scenes", type=int, help=f"default {st.scenes}")
    p.add_argument("--synth-seed", type=int, help=f"default {st.synth_seed}")
    p.add_argument("--traffic", type=float, help=f"default {st.traffic}")
    p.add_argument("--seeds", help=f"training seeds, e.g. 0,1,2 (default {','.join(map(str, st.seeds))})")
    p.add_argument("--epochs", type=int, help=f"training epochs of each run (default {st.epochs})")
    p.add_argument("--routes", help=f"echop drive's route set for the closed loop, or none (default {st.routes})")
    p.add_argument("--max-routes", type=int, help="drive only the set's first N routes (default: all)")
    p.set_defaults(func=_study)

    p = sub.add_parser("drive", help="closed loop on the synthetic world's simulator: Bench2Drive's PID, route planner "
                                     "and metrics (DS, SR, efficiency, comfort, abilities)")
    p.add_argument("--routes", default="v3", help="route set: v3 (60 routes, 12 of them with traffic lights or stop signs; the default), v2 (v3 without those), v1 (v2 before three routes were replaced), dev (8), demo (4), or a .json file")
    p.add_argument("--checkpoint", action="append", help="NAME=PATH of a checkpoint (or .safetensors) to drive; repeatable")
    p.add_argument("--references", default="expert,constant velocity",
                   help="comma-separated reference policies: expert, constant velocity ('' for none)")
    p.add_argument("--out", default="runs/drive", help="results folder; a killed run continues there route by route")
    p.add_argument("--plan-every", type=int, default=5, help="ticks (10 Hz) between model calls: 5 = 2 Hz, 1 = every tick")
    p.add_argument("--command", dest="nav_command", default="horizon", help="navigation command mapping: horizon, target or roadoption")
    p.add_argument("--render-size", type=_image_size, default=(640, 360), help="camera WIDTHxHEIGHT (as the training data)")
    p.add_argument("--gif", default="", help="comma-separated route ids to record as GIFs")
    p.add_argument("--weights", choices=("ema", "raw"), default="ema")
    p.add_argument("--max-routes", type=int, default=0, help="only the first N routes of the set (0: all)")
    p.add_argument("--workers", type=int, default=2, help="processes driving routes in parallel")
    p.add_argument("--pid-frame", default="lidar", help="the waypoint PID's frame: lidar (the LiDAR's axes, as "
                   "Bench2Drive's agents) or vehicle (+y along the vehicle's heading)")
    p.set_defaults(func=_drive)

    p = sub.add_parser("dagger", help="DAgger: drive a checkpoint on a synthetic dataset's training scenes and write "
                                      "the states it reaches, labelled with the privileged expert's drive, as a dataset")
    p.add_argument("--checkpoint", required=True, help="the learner (an echop checkpoint)")
    p.add_argument("--data", required=True, help="an echop synth dataroot whose training scenes are driven again")
    p.add_argument("--out", required=True, help="dataroot to create")
    p.add_argument("--beta", type=float, default=0.0, help="probability that the expert drives each 0.5 s (0-1)")
    p.add_argument("--takeover-m", type=float, default=1.5,
                   help="the expert takes over beyond this distance [m] from the route's centre line")
    p.add_argument("--pid-frame", default="vehicle", help="the learner's PID frame (lidar or vehicle), as in echop drive")
    p.add_argument("--weights", choices=("ema", "raw"), default="ema")
    p.add_argument("--seed", type=int, default=0, help="seed of the expert/learner mixture")
    p.add_argument("--first-scene", type=int, default=9000,
                   help="number of the first scene's name (scene-NNNN); datasets trained together need their own")
    p.add_argument("--max-scenes", type=int, default=0, help="only the first N training scenes (0: all)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (the output does not depend on it)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    p.set_defaults(func=_dagger)

    p = sub.add_parser("report", help="rewrite report.md from a demo's results.json (and the README's results block)")
    p.add_argument("--run", default="runs/demo")
    p.add_argument("--readme", help="README whose demo-results block to update")
    p.add_argument("--figure", help="also write the README picture (a BEV figure beside its camera mosaic) here")
    p.add_argument("--figure-index", type=int, default=0,
                   help="which of the demo's figure pairs (one per command present: right, left, straight)")
    p.set_defaults(func=_report)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    keep_freed_memory()  # large tensors reuse mapped pages instead of page-faulting afresh (echop/runtime.py)
    try:
        return args.func(args)
    except EchopError as e:  # the user's input: a message, not a traceback
        print(f"echop {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

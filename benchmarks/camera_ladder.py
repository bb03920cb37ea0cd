"""The camera ladder of docs/cameras.md: what makes the camera planners use their cameras, one change at a time.

    python -m benchmarks.camera_ladder [--rungs 0,1,2] [--out runs/ladder]

Each rung is EchoP (or SSR, where its row says so) trained on the demo's dataset with the demo's seed, evaluated on
the demo's val split with the camera-reliance diagnostic (``echop eval``) and driven on the ``demo`` set of the
default route set (``echop drive``). A rung is its parent rung plus the one change its row names: rungs 0, 1, 2, 3
lead from the demo's preset before issue 26 to today's demo, the others are measurements beside them. Every stage is
reused or resumed when run again (``echop.stages``), so an interrupted ladder continues where it stopped. Everything
runs on one torch thread, as the measurements in docs/cameras.md did: the thread count changes the rounding of
training's arithmetic, and with it the numbers (rung 2s's SSR scored 1.108 m trained on two threads, 1.125 m on
one). Writes ``<out>/ladder.json`` and ``<out>/ladder.md``. Rungs on other training data generate their own dataset
(``DATASETS``): ``data/demo30``, the demo's generator settings with 30 scenes, whose first 15 are the demo's, and
``data/demo60`` with 60; ``data/demo_rec`` and ``data/demo30_rec``, the same with recovery data (``echop synth
--recovery-every 6``), whose val scenes are untouched. The DAgger rungs (``DAGGER_ROUNDS``) add
``data/dagger_<out>_<rung>``: the demo's training scenes driven by a rung's checkpoint and labelled by the expert
(``echop dagger``). All are evaluated on the demo's val split.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import torch

from echop.closed_loop.dagger import DaggerConfig
from echop.stages import VERSION, ensure_dagger, ensure_dataset, ensure_evaluated, ensure_infos, ensure_trained, write_json

OLD_TINY = ["model.backbone.out_stage=4", "trunk_cache=0", "optim.epochs=2", "data.photometric=true", "data.grid_mask=true",
            "data.image_cache=0"]
SSR = ["model.cfc=false", "model.loss.futbev=1.0"]
# the training datasets: DemoConfig fields that differ from the demo's (the val split is always the demo's)
DATASETS = {"demo": {}, "demo30": {"data": "data/demo30", "scenes": 30}, "demo60": {"data": "data/demo60", "scenes": 60},
            "demo-rec": {"data": "data/demo_rec", "recovery_every": 6.0},
            "demo30-rec": {"data": "data/demo30_rec", "scenes": 30, "recovery_every": 6.0}}
# name -> (what changes, parent rung or None, overrides added to the parent's, training dataset)
RUNGS: dict[str, tuple[str, str | None, list[str], str]] = {
    "0": ("the demo's tiny preset before issue 26: C5 features (4 x 2 per camera), a 16 x 16 BEV, 960 steps", None,
          OLD_TINY, "demo"),
    "0s": ("the same for SSR", "0", SSR, "demo"),
    "1": ("C3 features (stride 8: 16 x 8 per camera)", "0", ["model.backbone.out_stage=2"], "demo"),
    "2": ("3x the steps (2880), affordable with frozen-trunk features and decoded images cached, so no image "
          "augmentation (the tiny preset)", "1",
          ["trunk_cache=2048", "data.image_cache=2048", "optim.epochs=6", "data.photometric=false", "data.grid_mask=false"],
          "demo"),
    "2s": ("the same for SSR", "2", SSR, "demo"),
    "3": ("rung 2 at the demo's budget, 1920 steps", "2", ["optim.epochs=4"],
          "demo"),
    "3s": ("the same for SSR", "3", SSR, "demo"),
    "2seed1": ("rung 2 with training seed 1", "2", ["seed=1"], "demo"),
    "2c5": ("rung 2 with C5 features (rung 1 undone)", "2", ["model.backbone.out_stage=4"], "demo"),
    "2c5s": ("the same for SSR", "2c5", SSR, "demo"),
    "2a": ("rung 2 with image augmentation (photometric distortion, GridMask)", "2",
           ["data.photometric=true", "data.grid_mask=true"], "demo"),
    "2b": ("rung 2 with a 32 x 32 BEV (0.94 m x 1.9 m cells)", "2", ["model.bev_h=32", "model.bev_w=32"], "demo"),
    "2b24": ("rung 2 with a 24 x 24 BEV", "2", ["model.bev_h=24", "model.bev_w=24"], "demo"),
    "2c": ("rung 2 with ego dropout 0.5", "2", ["model.ego_dropout=0.5"], "demo"),
    "2d": ("rung 2 with the label-free ground-appearance loss (weight 1)", "2", ["model.loss.appearance=1.0"], "demo"),
    "2e": ("rung 2b with the ground-appearance loss", "2b", ["model.loss.appearance=1.0"], "demo"),
    "2f": ("rung 2b with the ego status in the head (VAD's ego_lcf_feat option)", "2b", ["model.ego_in_head=true"], "demo"),
    "2g": ("rung 2f with ego dropout 0.3 (the head's ego input and the can_bus embedding)", "2f", ["model.ego_dropout=0.3"],
           "demo"),
    "2h": ("rung 2f on 30 scenes (24 for training), 2880 steps", "2f", ["optim.epochs=3", "trunk_cache=4096"], "demo30"),
    "2i": ("rung 2h with ego dropout 0.3", "2h", ["model.ego_dropout=0.3"], "demo30"),
    "3m": ("rung 3 with the map's drivable area as a BEV target (weight 1)", "3", ["model.loss.drivable=1.0"], "demo"),
    "3ms": ("the same for SSR", "3m", SSR, "demo"),
    "3mr": ("rung 3m with the turning samples repeated (1x straight, 3x left, 5x right per epoch; 3 epochs, 2040 "
            "steps)", "3m", ["command_repeat=true", "optim.epochs=3"], "demo"),
    "3mc": ("rung 3m with ego dropout 0.5", "3m", ["model.ego_dropout=0.5"], "demo"),
    "330": ("rung 3 on 30 scenes (24 for training), 2880 steps", "3", ["optim.epochs=3", "trunk_cache=4096"], "demo30"),
    "3m30": ("rung 3m on 30 scenes (24 for training), 2880 steps", "3m", ["optim.epochs=3", "trunk_cache=4096"], "demo30"),
    "3m30c": ("rung 3m30 with ego dropout 0.5", "3m30", ["model.ego_dropout=0.5"], "demo30"),
    "3v": ("rung 3 with recovery data: a twin of each training scene whose expert is disturbed off the lane centre "
           "about every 6 s (its disturbed steps masked); 2 epochs of twice the samples, 1920 steps", "3",
           ["optim.epochs=2", "trunk_cache=4096"], "demo-rec"),
    "3vs": ("the same for SSR", "3v", SSR, "demo-rec"),
    "3mv": ("rung 3v with the drivable-area target", "3v", ["model.loss.drivable=1.0"], "demo-rec"),
    "3vc": ("rung 3v with ego dropout 0.5", "3v", ["model.ego_dropout=0.5"], "demo-rec"),
    "3d": ("rung 3 with one round of DAgger (`echop dagger`): rung 3 drives the 12 training scenes, the expert labels "
           "every keyframe it reaches; trained on the demo's and these 480 samples, 2 epochs, 1920 steps", "3",
           ["optim.epochs=2", "trunk_cache=4096"], "demo+dagger"),
    "3dd": ("rung 3d with a second round: rung 3d drives them too; trained on the demo's and both rounds' 1440 samples, "
            "2 epochs, 2880 steps", "3d", ["trunk_cache=6144"], "demo+dagger"),
    "3seed1": ("rung 3 with training seed 1", "3", ["seed=1"], "demo"),
    "3dseed1": ("rung 3d with training seed 1, its round driven by rung 3seed1", "3d", ["seed=1"], "demo+dagger"),
    "3m30v": ("rung 3m30 with recovery data (48 training scenes), 3840 steps", "3m30", ["optim.epochs=2"],
              "demo30-rec"),
    "3x": ("rung 3 with mirrored samples: each training sample is its world's mirror image with probability 0.5 "
           "(data.mirror), so that every left turn is also a right turn", "3", ["data.mirror=0.5"], "demo"),
    "3xs": ("the same for SSR", "3x", SSR, "demo"),
    "3xseed1": ("rung 3x with training seed 1", "3x", ["seed=1"], "demo"),
    "3m30cseed1": ("rung 3m30c with training seed 1", "3m30c", ["seed=1"], "demo30"),
    "3m30cseed2": ("rung 3m30c with training seed 2", "3m30c", ["seed=2"], "demo30"),
    "3m30ch": ("rung 3m30c with the ego status in the head (model.ego_in_head; ego dropout hides it there too)", "3m30c",
               ["model.ego_in_head=true"], "demo30"),
    "3m60": ("rung 3m30 on 60 scenes (48 for training), 5760 steps", "3m30", [], "demo60"),
    "3m60c": ("rung 3m60 with ego dropout 0.5", "3m60", ["model.ego_dropout=0.5"], "demo60"),
    "3long": ("rung 3 with twice the steps, 3840", "3", ["optim.epochs=8"], "demo"),
    "3xlong": ("rung 3x with twice the steps, 3840: as many unmirrored samples as rung 3 sees", "3x", ["optim.epochs=8"],
               "demo"),
}


# DAgger rungs: the rungs whose checkpoints each drive one round of ``echop dagger`` on the demo's training scenes;
# the rung trains on the demo's data and every round's
DAGGER_ROUNDS = {"3d": ("3",), "3dd": ("3", "3d"), "3dseed1": ("3seed1",)}


def overrides(name: str) -> list[str]:
    what, parent, own, _ = RUNGS[name]
    return ([] if parent is None else overrides(parent)) + own


def drive_demo(name: str, checkpoint: str, out: Path) -> dict:
    """``echop drive --routes demo`` of one checkpoint (no references); its aggregate and per-route results."""
    from echop.closed_loop.drive import DriveConfig, drive

    res = drive(DriveConfig(routes="demo", out=str(out), checkpoints={name: checkpoint}, references=(), restart_stale=True),
                log=lambda m: None)
    return res["planners"][name]


def row(name: str, r: dict) -> str:
    m, d = r["metrics"], r["drive"]
    c = m["camera"]
    routes = d["per_route"]
    outside = " / ".join(f"{100 * (v['outside_share'] or 0.0):.0f}" for v in routes.values())
    return (f"| {name} | {r['change']} | {m['model']['uniad']['L2']['avg']:.3f} | {c['other']['l2_avg_uniad']:.3f} | "
            f"{c['reliance']:.2f} | {c['blank']['l2_avg_uniad']:.2f} | {m['plan']['spread']:.2f} | {d['driving_score']:.1f} | "
            f"{outside} | {r['train_seconds'] / 60:.1f} |")


def table(results: dict) -> str:
    routes = " / ".join(next(iter(results.values()))["drive"]["per_route"]) if results else ""
    lines = ["| rung | change | L2 avg UniAD (m) | with another sample's images (m) | camera reliance | with blank images (m) "
             f"| plan spread | demo drive DS | outside the lanes (%): {routes} | training (min) |", "|---|" * 1 + "---|" * 9]
    order = list(RUNGS)
    lines += [row(k, results[k]) for k in sorted(results, key=order.index)]
    return "\n".join(lines)


def main() -> None:
    from echop.config import load
    from echop.demo import DemoConfig

    torch.set_num_threads(1)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rungs", default="0,1,2", help=f"comma-separated rungs, of {', '.join(RUNGS)}")
    ap.add_argument("--out", default="runs/ladder")
    args = ap.parse_args()
    names = args.rungs.split(",")
    unknown = [n for n in names if n not in RUNGS]
    if unknown:
        raise SystemExit(f"unknown rung(s) {', '.join(unknown)}; choose from {', '.join(RUNGS)}")
    demo = DemoConfig()
    paths = ensure_infos(ensure_dataset(demo.synth()), VERSION)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = out / "ladder.json"
    results = json.loads(record.read_text()) if record.is_file() else {}

    def config(name: str):
        if RUNGS[name][3] == "demo+dagger":
            rounds = [dagger_round(learner, k) for k, learner in enumerate(DAGGER_ROUNDS[name])]
            train = ",".join([str(paths["train"]), *map(str, rounds)])
        else:
            train = ensure_infos(ensure_dataset(replace(demo, **DATASETS[RUNGS[name][3]]).synth()), VERSION)["train"]
        return load("tiny", None, [f"train_infos={train}", f"val_infos={paths['val']}", f"run_dir={out / f'rung{name}'}",
                                   f"seed={demo.seed}", f"save_every={demo.save_every}", "keep_last=1", *overrides(name)])

    def dagger_round(learner: str, k: int) -> Path:
        """The train infos of the DAgger data that rung ``learner`` drives (trained first if it is not yet)."""
        checkpoint = ensure_trained(f"rung {learner}", config(learner))["checkpoint"]
        root = ensure_dagger(DaggerConfig(checkpoint=checkpoint, data=str(demo.data), out=f"data/dagger_{out.name}_{learner}",
                                          first_scene=9000 + 500 * k))
        return ensure_infos(root, VERSION)["train"]

    for name in names:
        run = out / f"rung{name}"
        trained = ensure_trained(f"rung {name}", config(name))
        metrics = ensure_evaluated(f"rung {name}", Path(trained["checkpoint"]), paths["val"], run / "eval")
        results[name] = {"change": RUNGS[name][0], "overrides": overrides(name), "train_seconds": trained["train_seconds"],
                         "steps": trained["steps"], "metrics": metrics,
                         "drive": drive_demo("SSR" if "model.cfc=false" in overrides(name) else "EchoP", trained["checkpoint"],
                                             run / "drive")}
        write_json(record, results)
        (out / "ladder.md").write_text(table(results) + "\n")
    print(table(results))


if __name__ == "__main__":
    main()

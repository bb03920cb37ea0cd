"""Every command refuses bad input the same way: exit code 2, one message naming what to fix, no traceback, and
nothing written to the output folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from echop import cli

BAD_CONFIGS = ["model.dim=33", "model.heads=3", "batch_size=0", "max_steps=-3", "subset=-1", "optim.lr=0",
               "optim.epochs=0", "optim.ema_decay=1.0", "planner=foo", "amp=fp8", "data.on_corrupt=maybe",
               "data.image_size=[0,64]", "model.backbone.out_channels=64", "model.backbone.depth=19",
               "model.sca_points=3", "model.world_model_grad=2", "model.steps=8", "model.no_such_key=1", "optim=3",
               "model.cfc=maybe"]


def _cases(train_infos: str, val_infos: str, out: str) -> dict[str, list[str]]:
    tiny = ["train", "--preset", "tiny", f"train_infos={train_infos}", f"run_dir={out}"]
    cases = {f"train {bad}": [*tiny, bad] for bad in BAD_CONFIGS}
    cases |= {
        "train: unknown preset": ["train", "--preset", "huge", f"run_dir={out}"],
        "train: no such YAML": [*tiny, "--config", f"{out}.yaml"],
        "train: no such checkpoint": [*tiny, "--resume", f"{out}.pt"],
        "train: no infos": ["train", "--preset", "tiny", f"run_dir={out}"],
        "eval: no such checkpoint": ["eval", "--checkpoint", f"{out}.pt", "--out", out],
        "eval: negative --max-samples": ["eval", "--checkpoint", f"{out}.pt", "--out", out, "--max-samples", "-1"],
        "score: no such file": ["score", f"{out}.npz", "--json", f"{out}/m.json"],
        "synth: --scenes 0": ["synth", "--out", out, "--scenes", "0"],
        "synth: --traffic 9": ["synth", "--out", out, "--scenes", "1", "--traffic", "9"],
        "synth: unknown family": ["synth", "--out", out, "--scenes", "1", "--families", "desert"],
        "prepare: no such dataroot": ["prepare", "--dataroot", f"{out}-root", "--version", "v1.0-mini", "--out", f"{out}/x.pkl"],
        "prepare: no Bench2Drive clips": ["prepare", "--format", "bench2drive", "--dataroot", str(Path(out).parent),
                                          "--out", f"{out}/b2d.pkl"],
        "prepare: nuScenes without --version": ["prepare", "--dataroot", f"{out}-root", "--out", f"{out}/x.pkl"],
        "info: unknown preset": ["info", "--config", "huge"],
        "drive: unknown route set": ["drive", "--routes", "v9", "--out", out],
        "drive: --checkpoint without a name": ["drive", "--routes", "demo", "--checkpoint", f"{out}.pt", "--out", out],
        "drive: no such checkpoint": ["drive", "--routes", "demo", "--checkpoint", f"x={out}.pt", "--out", out],
        "drive: an info file as checkpoint": ["drive", "--routes", "demo", "--checkpoint", f"x={val_infos}", "--out", out],
        "drive: unknown command mapping": ["drive", "--routes", "demo", "--command", "north", "--out", out],
        "drive: unknown reference": ["drive", "--routes", "demo", "--references", "oracle", "--out", out],
        "dagger: no such checkpoint": ["dagger", "--checkpoint", f"{out}.pt", "--data", str(Path(out).parent), "--out", out],
        "dagger: an info file as checkpoint": ["dagger", "--checkpoint", val_infos, "--data", str(Path(out).parent),
                                               "--out", out],
        "viz: bad --samples": ["viz", "--checkpoint", f"{out}.pt", "--data", val_infos, "--samples", "a,b", "--out", out],
        "viz: no such checkpoint": ["viz", "--checkpoint", f"{out}.pt", "--data", val_infos, "--out", out],
        "viz: no such infos": ["viz", "--checkpoint", f"{out}.pt", "--data", f"{out}.pkl", "--out", out],
        "demo: --scenes 3": ["demo", "--scenes", "3", "--out", out, "--data", f"{out}/data"],
        "demo: --epochs 0": ["demo", "--epochs", "0", "--out", out, "--data", f"{out}/data"],
        "demo: --traffic -1": ["demo", "--traffic", "-1", "--out", out, "--data", f"{out}/data"],
        "demo: --signals 2": ["demo", "--signals", "2", "--out", out, "--data", f"{out}/data"],
        "study: a seed twice": ["study", "--seeds", "1,1", "--out", out, "--data", f"{out}/data"],
        "study: --traffic 0": ["study", "--traffic", "0", "--out", out, "--data", f"{out}/data"],
        "ablate: unknown name": ["ablate", "--only", "nope", "--out", out],
        "ablate: bad config": ["ablate", "--out", out, f"train_infos={train_infos}", "model.dim=33"],
        "report: no results": ["report", "--run", out],
        "export: no such checkpoint": ["export", "--checkpoint", f"{out}.pt", "--out", f"{out}/m.onnx"],
        "export: an info file as checkpoint": ["export", "--checkpoint", val_infos, "--out", f"{out}/m.onnx"],
        "export: --check without ONNX": ["export", "--checkpoint", f"{out}.pt", "--format", "torch-export",
                                         "--check", val_infos, "--out", f"{out}/m.pt2"],
        "export-weights: not .safetensors": ["export-weights", "--checkpoint", f"{out}.pt", "--out", f"{out}/w.bin"],
    }
    return cases


def test_every_command_refuses_bad_input_with_exit_2_a_message_and_nothing_written(infos, tmp_path, capsys):
    _, _, paths = infos
    out = tmp_path / "out"
    cases = _cases(str(paths["train"]), str(paths["val"]), str(out))
    assert {argv[0] for argv in cases.values()} == set(cli.build_parser()._subparsers._group_actions[0].choices)
    for name, argv in cases.items():
        capsys.readouterr()
        rc = cli.main(argv)  # any exception other than the handled ones fails the test: a traceback
        err = capsys.readouterr().err
        assert rc == 2, (name, rc, err)
        assert err.startswith(f"echop {argv[0]}: error: ") and err.count("\n") == 1, (name, err)
        assert not out.exists(), f"{name}: wrote {sorted(p.name for p in out.iterdir())}"


@pytest.mark.parametrize("bad, named", [("model.dim=33", "model.dim=33"), ("model.backbone.out_channels=64", "equal to model.dim (128)"),
                                        ("data.image_size=[64,64]", "equal to data.image_size ([64, 64])")])
def test_a_bad_config_names_the_key_its_value_and_what_is_allowed(bad, named):
    from echop.config import ConfigError, load

    with pytest.raises(ConfigError, match=named.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[").replace("]", r"\]")):
        load("tiny", None, [bad])

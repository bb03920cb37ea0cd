"""`echop demo` end to end on a very small world, interrupted twice (in training and before an evaluation)
and continued: the re-runs reuse every finished stage and resume training from its last checkpoint."""

from __future__ import annotations

import json

import pytest

import echop.train
from echop.demo import DemoConfig, demo


def test_demo_runs_is_interrupted_and_continues(tmp_path, monkeypatch):
    cfg = DemoConfig(data=str(tmp_path / "data"), out=str(tmp_path / "runs"), scenes=5, synth_seed=1, keyframes=10,
                     image_size=(160, 90), epochs=1, save_every=5, drive_max_routes=1)
    # 1. Ctrl-C during the first model's training (the ego-status MLP), at step 7 (its last checkpoint is step 5).
    real_lr_factor = echop.train.lr_factor

    def interrupt_at_step_7(step, epoch, c):
        if step == 7:
            raise KeyboardInterrupt
        return real_lr_factor(step, epoch, c)

    monkeypatch.setattr(echop.train, "lr_factor", interrupt_at_step_7)
    logs = []
    with pytest.raises(KeyboardInterrupt):
        demo(cfg, log=logs.append)
    assert (tmp_path / "runs/ego_mlp/checkpoints/step_0000005.pt").is_file()
    monkeypatch.setattr(echop.train, "lr_factor", real_lr_factor)

    # 2. Ctrl-C just before EchoP's evaluation.
    def interrupt_before_echop_eval(msg):
        logs.append(msg)
        if msg.startswith("[eval] EchoP"):
            raise KeyboardInterrupt

    logs = []
    with pytest.raises(KeyboardInterrupt):
        demo(cfg, log=interrupt_before_echop_eval)
    assert any("[data] reusing" in m for m in logs)
    assert any("[train] ego-status MLP: resuming from" in m and "(step 5)" in m for m in logs)

    # 3. The last run reuses all of it and writes the report.
    logs = []
    report = demo(cfg, log=logs.append)
    for stage in ("[data] reusing", "[train] ego-status MLP: finished", "[eval] ego-status MLP: reusing",
                  "[train] SSR: finished", "[eval] SSR: reusing", "[train] EchoP: finished"):
        assert any(m.startswith(stage) for m in logs), (stage, logs)
    assert any(m.startswith("[eval] EchoP: ") and "reusing" not in m for m in logs)
    text = report.read_text()
    results = json.loads((report.parent / "results.json").read_text())
    steps = {name: run["steps"] for name, run in results["runs"].items()}
    assert set(steps) == {"ego-status MLP", "SSR", "EchoP"} and set(steps.values()) == {results["budget"]["steps"]}
    assert results["budget"]["steps"] > 7
    assert "| EchoP | UniAD (at step) |" in text and "| SSR | VAD (average) |" in text and "nan" not in text.lower()
    assert "| ego-status MLP (no camera: ego status alone) | UniAD (at step) |" in text
    assert "| `model.world_model_grad` | 0.0 | 1.0 |" in text  # the tiny preset's departures, with reasons
    assert "L_curbev" in text and (report.parent / results["curves"]).stat().st_size > 1000
    for f in results["figures"]["bev"] + results["figures"]["cams"] + [results["figures"]["animation"]]:
        assert (report.parent / f).stat().st_size > 1000, f
    assert "## Closed loop (echop drive)" in text and "| expert |" in text and "| EchoP |" in text
    assert set(results["closed_loop"]["planners"]) == {"expert", "constant velocity", "EchoP", "SSR", "ego-status MLP"}
    assert (report.parent / results["closed_loop"]["gif"]).stat().st_size > 1000


def test_runs_from_another_dataset_or_seed_are_not_continued(tmp_path):
    from echop.stages import drop_stale_runs

    for run in ("ssr", "echop"):
        (tmp_path / run / "checkpoints").mkdir(parents=True)
    logs = []
    drop_stale_runs(tmp_path, ["ssr", "echop"], {"tables_digest": "a", "seed": 0}, logs.append)
    drop_stale_runs(tmp_path, ["ssr", "echop"], {"tables_digest": "a", "seed": 0}, logs.append)
    assert (tmp_path / "ssr").is_dir() and (tmp_path / "echop").is_dir() and not logs
    drop_stale_runs(tmp_path, ["ssr", "echop"], {"tables_digest": "b", "seed": 0}, logs.append)
    assert not (tmp_path / "ssr").exists() and not (tmp_path / "echop").exists() and "afresh" in logs[0]


def test_cut_short_json_is_treated_as_missing(tmp_path):
    from echop.stages import read_json, write_json

    write_json(tmp_path / "m.json", {"checkpoint": "a"})
    assert read_json(tmp_path / "m.json") == {"checkpoint": "a"}
    (tmp_path / "m.json").write_text('{"checkpoint": "a", "mod')  # interrupted mid-write
    assert read_json(tmp_path / "m.json") is None and read_json(tmp_path / "absent.json") is None


def test_demo_never_overwrites_a_folder_that_is_not_its_dataset(tmp_path):
    from echop import cli

    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "precious.txt").write_text("keep me")
    assert cli.main(["demo", "--data", str(tmp_path / "mine"), "--out", str(tmp_path / "runs")]) == 2
    assert (tmp_path / "mine" / "precious.txt").read_text() == "keep me"

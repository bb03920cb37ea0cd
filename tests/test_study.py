"""`echop study`: the CFC ablation over seeds, its statistics by hand, and a small run interrupted and continued."""

from __future__ import annotations

import json

import pytest

import echop.train
from echop import cli
from echop.study import METRICS, StudyConfig, mean_std, study, summarise, table


def _metrics(l2: float, curbev: float) -> dict:
    proto = {"L2": {"avg": l2}, "CR": {"avg": 0.0}}
    camera = {"own": {"l2_avg_uniad": l2}, "other": {"l2_avg_uniad": 1.2 * l2}, "blank": {"l2_avg_uniad": 2 * l2}, "reliance": 1.2}
    return {"model": {"uniad": proto, "vad": {"L2": {"avg": l2 / 2}, "CR": {"avg": 0.0}}}, "L_curbev": curbev, "bev_spread": 0.5,
            "camera": camera}


def test_summary_by_hand():
    evals = {0: {"SSR": _metrics(2.0, 0.30), "EchoP": _metrics(1.5, 0.10)},
             1: {"SSR": _metrics(2.2, 0.20), "EchoP": _metrics(2.4, 0.10)},
             2: {"SSR": _metrics(1.8, 0.25), "EchoP": _metrics(1.5, 0.05)}}
    s = summarise(evals)
    l2 = s["L2 avg UniAD (m)"]
    assert l2["values"] == {"SSR": [2.0, 2.2, 1.8], "EchoP": [1.5, 2.4, 1.5]}
    assert l2["mean_std"]["SSR"] == pytest.approx((2.0, 0.2))  # sample std (ddof 1) of 2.0, 2.2, 1.8
    assert l2["paired_diff"] == pytest.approx([-0.5, 0.2, -0.3]) and l2["echop_better_in"] == 2
    assert l2["paired_diff_mean_std"] == pytest.approx((-0.2, mean_std([-0.5, 0.2, -0.3])[1]))
    assert s["L_curbev"]["paired_diff"] == pytest.approx([-0.2, -0.1, -0.2]) and s["L_curbev"]["echop_better_in"] == 3
    text = table(s)
    assert "| L2 avg UniAD (m) | 2.000 ± 0.200 | 1.800 ± 0.520 | -0.500 | +0.200 | -0.300 | -0.200 ± 0.361 | 2/3 seeds |" in text
    assert len(text.splitlines()) == 2 + len(METRICS)
    assert s["camera reliance (another sample's images / own; higher: the plan uses the cameras more)"]["values"]["EchoP"] == [1.2] * 3
    assert "| L2 avg UniAD, another sample's images (m) | 2.400 ± 0.240 |" in text


def test_bad_settings_are_refused_before_any_work(tmp_path, capsys):
    for args, msg in ((["--seeds", "0"], "at least two"), (["--seeds", "0,0"], "at least two"), (["--seeds", "a,b"], "integers"),
                      (["--scenes", "3"], "at least 5"), (["--epochs", "0"], "at least 1")):
        assert cli.main(["study", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), *args]) == 2
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "d").exists() and not (tmp_path / "o").exists()


def test_study_runs_is_interrupted_and_continues(tmp_path, monkeypatch):
    cfg = StudyConfig(data=str(tmp_path / "data"), out=str(tmp_path / "runs"), scenes=5, synth_seed=1, keyframes=10,
                      image_size=(160, 90), seeds=(0, 1), epochs=1, save_every=5)
    real = echop.train.lr_factor

    def interrupt_in_the_third_run(step, epoch, c):  # seed 1's SSR run, at step 7 (its last checkpoint: step 5)
        if step == 7 and c.run_dir.endswith("seed1/ssr"):
            raise KeyboardInterrupt
        return real(step, epoch, c)

    monkeypatch.setattr(echop.train, "lr_factor", interrupt_in_the_third_run)
    with pytest.raises(KeyboardInterrupt):
        study(cfg, log=lambda *_: None)
    monkeypatch.setattr(echop.train, "lr_factor", real)
    logs = []
    path = study(cfg, log=logs.append)
    assert any("[train] SSR seed 0: finished" in m for m in logs) and any("[eval] EchoP seed 0: reusing" in m for m in logs)
    assert any("[train] SSR seed 1: resuming" in m and "(step 5)" in m for m in logs)
    text = path.read_text()
    result = json.loads((path.parent / "study.json").read_text())
    assert "| L2 avg UniAD (m) |" in text and "nan" not in text.lower() and "EchoP − SSR, seed 1" in text
    assert result["summary"]["L_curbev"]["seeds"] == [0, 1] and len(result["runs"]) == 4
    for seed in (0, 1):
        for run in ("ssr", "echop"):
            assert (tmp_path / "runs" / f"seed{seed}" / run / "eval" / "metrics.json").is_file()

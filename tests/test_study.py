"""`echop study`: the CFC ablation over seeds, its statistics by hand, and a small run interrupted and continued."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

import echop.train
from echop.closed_loop.routes import SEED_BASE
from echop import cli
from echop.study import ARMS, MODELLING_FLAGS, QUICK, TABLES, StudyConfig, markdown, mean_std, setting_overrides, study, summarise


def _metrics(l2: float, curbev: float) -> dict:
    proto = {"L2": {"avg": l2}, "CR": {"avg": 0.0}}
    camera = {"own": {"l2_avg_uniad": l2}, "other": {"l2_avg_uniad": 1.2 * l2}, "blank": {"l2_avg_uniad": 2 * l2}, "reliance": 1.2}
    return {"model": {"uniad": proto, "vad": {"L2": {"avg": l2 / 2}, "CR": {"avg": 0.0}}}, "L_curbev": curbev, "bev_spread": 0.5,
            "camera": camera}


def _drive(ds: float) -> dict:
    return {"driving_score": ds, "success_rate": 50.0, "efficiency": 90.0, "outside_share": 0.1}


def test_paired_statistics_by_hand():
    results = {0: {"SSR": {"eval": _metrics(2.0, 0.30), "drive": _drive(60)}, "EchoP": {"eval": _metrics(1.5, 0.10), "drive": _drive(70)}},
               1: {"SSR": {"eval": _metrics(2.2, 0.20), "drive": _drive(60)}, "EchoP": {"eval": _metrics(2.4, 0.10), "drive": _drive(65)}},
               2: {"SSR": {"eval": _metrics(1.8, 0.25), "drive": _drive(70)}, "EchoP": {"eval": _metrics(1.5, 0.05), "drive": _drive(60)}}}
    s = summarise(results, TABLES["cfc"])
    l2 = s["L2 avg UniAD (m)"]
    assert l2["values"] == {"SSR": [2.0, 2.2, 1.8], "EchoP": [1.5, 2.4, 1.5]}
    assert l2["mean_std"]["SSR"] == pytest.approx((2.0, 0.2))  # sample std (ddof 1) of 2.0, 2.2, 1.8
    p = l2["pairs"]["EchoP − SSR"]
    sd = mean_std([-0.5, 0.2, -0.3])[1]
    half = 4.302653 * sd / 3 ** 0.5  # Student's t, 2 degrees of freedom, 97.5 %
    assert p["diff"] == pytest.approx([-0.5, 0.2, -0.3]) and p["lower_in"] == 2 and not p["excludes_zero"]
    assert p["mean"] == pytest.approx(-0.2) and p["ci95"] == pytest.approx((-0.2 - half, -0.2 + half), abs=1e-5)
    curbev = s["L_curbev"]["pairs"]["EchoP − SSR"]  # -0.2, -0.1, -0.2: the interval lies below zero
    assert curbev["lower_in"] == 3 and curbev["excludes_zero"] and curbev["ci95"][1] < 0
    ds = s["closed loop: driving score"]["pairs"]["EchoP − SSR"]
    assert ds["diff"] == pytest.approx([10, 5, -10]) and ds["lower_in"] == 1
    assert s["closed loop: outside the lanes (%)"]["values"]["EchoP"] == pytest.approx([10.0] * 3)
    text = markdown(s, TABLES["cfc"])
    assert (f"| L2 avg UniAD (m) | 2.000 ± 0.200 | 1.800 ± 0.520 | -0.200 [{-0.2 - half:.3f}, +{half - 0.2:.3f}] | no | 2/3 seeds |"
            in text)
    assert "| L_curbev | " in text and "| yes | 3/3 seeds |" in text
    assert "* L2 avg UniAD (m): EchoP − SSR: -0.500, +0.200, -0.300" in text
    results[1]["SSR"]["drive"]["efficiency"] = None  # no vehicle near the ego on any route: undefined
    text = markdown(summarise(results, TABLES["cfc"]), TABLES["cfc"])
    assert "| closed loop: efficiency |" not in text and "undefined in some run or not measured: closed loop: efficiency." in text
    open_loop = {k: {a: {"eval": r["eval"], "drive": None} for a, r in v.items()} for k, v in results.items()}
    assert not any(k.startswith("closed loop") for k in summarise(open_loop, TABLES["cfc"]))
    assert list(summarise(open_loop, TABLES["consistency"])) == ["L_curbev"]


def test_arms_and_settings():
    """Tables share runs; the loss-weight arms are the paper's (λ_curbev, λ_futbev) pairs; ``faithful`` is the paper's
    modelling flags on the tiny preset, ``short`` the tiny preset's own."""
    from echop.config import SHORT_BUDGET, TrainConfig, get, load

    cfg = StudyConfig(tables=("cfc", "tokens", "weights"))
    assert cfg.arms() == list(ARMS) and len(set(a.folder for a in ARMS.values())) == len(ARMS)
    pairs = {(load("tiny", None, list(ARMS[a].overrides)).model.loss.curbev, load("tiny", None, list(ARMS[a].overrides)).model.loss.futbev)
             for a in TABLES["weights"].arms}
    assert pairs == {(0.1, 0.5), (0.5, 0.5), (0.1, 0.8)}
    tokens = {a: load("tiny", None, list(ARMS[a].overrides)).model.num_tokens for a in TABLES["tokens"].arms}
    assert tokens == {"SSR": 8, "EchoP": 8, "SSR, N_s=16": 16, "EchoP, N_s=16": 16}
    faithful, short = (load("tiny", None, setting_overrides(s)) for s in ("faithful", "short"))
    assert set(MODELLING_FLAGS) < set(SHORT_BUDGET)
    for key in MODELLING_FLAGS:
        assert get(faithful, key) == get(TrainConfig(), key) and get(short, key) == get(load("tiny", None, []), key)
    assert any(get(short, k) != get(TrainConfig(), k) for k in MODELLING_FLAGS)
    assert faithful.model.backbone.out_stage == short.model.backbone.out_stage  # the CPU preset's costs stay


def test_bad_settings_are_refused_before_any_work(tmp_path, capsys):
    for args, msg in ((["--seeds", "0,0"], "each once"), (["--seeds", "a,b"], "integers"),
                      (["--scenes", "3"], "at least 5"), (["--epochs", "0"], "at least 1"), (["--tables", "cfc,x"], "unknown table"),
                      (["--routes", "v9"], "unknown route set"), (["--max-routes", "-1"], ">= 0")):
        assert cli.main(["study", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), *args]) == 2
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "d").exists() and not (tmp_path / "o").exists()


def test_study_runs_is_interrupted_and_continues(tmp_path, monkeypatch):
    """Open and closed loop: each arm is trained, evaluated and driven per seed; seed 0 alone makes its runs and
    no tables; an interruption in the third training loses nothing, and the last call resumes it and reuses
    the rest."""
    routes = tmp_path / "short.json"  # one 40 m highway route
    routes.write_text(json.dumps([{"route_id": "r0", "family": "highway", "seed": SEED_BASE + 9003, "max_length": 40.0}]))
    cfg = StudyConfig(data=str(tmp_path / "data"), out=str(tmp_path / "runs"), scenes=5, synth_seed=1, keyframes=10,
                      image_size=(160, 90), seeds=(0, 1), epochs=1, save_every=5, routes=str(routes))
    real = echop.train.lr_factor

    def interrupt_in_the_third_run(step, epoch, c):  # seed 1's SSR run, at step 7 (its last checkpoint: step 5)
        if step == 7 and c.run_dir.endswith("seed1/ssr"):
            raise KeyboardInterrupt
        return real(step, epoch, c)

    seed0 = study(replace(cfg, seeds=(0,)), log=lambda *_: None)  # one share of the study: seed 0's runs, no tables
    made = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert seed0 == tmp_path / "runs" / "seed0" and made == ["made_from.json", "seed0"]  # no references, no tables
    assert all((seed0 / run / "eval" / "metrics.json").is_file() for run in ("ssr", "echop"))
    monkeypatch.setattr(echop.train, "lr_factor", interrupt_in_the_third_run)
    with pytest.raises(KeyboardInterrupt):
        study(cfg, log=lambda *_: None)
    monkeypatch.setattr(echop.train, "lr_factor", real)
    logs = []
    path = study(cfg, log=logs.append)
    assert any("[train] SSR, seed 0: finished" in m for m in logs) and any("[eval] EchoP, seed 0: reusing" in m for m in logs)
    assert any("[train] SSR, seed 1: resuming" in m and "(step 5)" in m for m in logs)
    text = path.read_text()
    result = json.loads((path.parent / "cfc.json").read_text())
    assert "| L2 avg UniAD (m) |" in text and "nan" not in text.lower() and "| closed loop: driving score |" in text
    assert "## Temporal consistency" in text and "the references score: expert DS 100.00" in text
    assert "the ego-status MLP " in text and (tmp_path / "runs" / "ego_mlp" / "eval" / "metrics.json").is_file()
    assert result["summary"]["L_curbev"]["seeds"] == [0, 1] and len(result["runs"]) == 4
    assert result["config"]["setting"] == "faithful"
    for seed in (0, 1):
        for run in ("ssr", "echop"):
            records = (tmp_path / "runs" / f"seed{seed}" / run / "drive").glob("*/records.jsonl")
            assert (tmp_path / "runs" / f"seed{seed}" / run / "eval" / "metrics.json").is_file()
            assert [len(r.read_text().splitlines()) for r in records] == [1]
    ds = result["summary"]["closed loop: driving score"]["values"]["EchoP"]
    assert ds == [json.loads((tmp_path / "runs" / f"seed{s}" / "echop" / "drive" / "results.json").read_text())
                  ["planners"]["EchoP"]["driving_score"] for s in (0, 1)]


def test_cli_settings_quick_and_short(monkeypatch, tmp_path):
    """``--quick`` runs every table on the small set-up unless told otherwise; ``--setting short`` goes to its own folder."""
    import echop.study

    seen = []
    monkeypatch.setattr(echop.study, "study", lambda cfg: seen.append(cfg) or tmp_path / "study.md")
    assert cli.main(["study", "--quick"]) == 0
    assert cli.main(["study", "--quick", "--seeds", "3,4", "--routes", "none"]) == 0
    assert cli.main(["study", "--setting", "short", "--tables", "cfc,tokens"]) == 0
    assert cli.main(["study", "--quick", "--setting", "short"]) == 0
    q, q2, short, quick_short = seen
    assert quick_short.out == QUICK["out"] + "_short" and quick_short.data == QUICK["data"]  # not into runs/study_short
    assert q.tables == tuple(TABLES) and q.seeds == (0, 1) and q.out == QUICK["out"] and q.scenes == QUICK["scenes"]
    assert q2.seeds == (3, 4) and q2.routes == "none" and q2.data == QUICK["data"]
    assert short.setting == "short" and short.out == "runs/study_short" and short.tables == ("cfc", "tokens")
    assert short.seeds == StudyConfig().seeds and StudyConfig().setting == "faithful" and len(StudyConfig().seeds) >= 5

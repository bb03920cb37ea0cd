"""Each rung of the learning ladder (docs/why_the_planner_did_not_learn.md) can carry information from its
input to its plan: trained on a few samples of the test world (no augmentation), it fits them far better
than the best plan that uses nothing but the command (the per-command mean of their GT plans)."""

from __future__ import annotations

import pytest

from echop.config import load
from echop.evaluate import evaluate
from echop.train import train

RUNGS = {
    "ego-status MLP": ["planner=ego_mlp"],
    "camera, trajectory loss only": ["model.loss.futbev=0", "model.loss.curbev=0"],
    "SSR": ["model.cfc=false", "model.loss.futbev=1.0"],
    "EchoP": [],
}
SAMPLES = 8  # of the 12 training samples with a complete future


@pytest.mark.parametrize("rung", RUNGS)
def test_each_rung_overfits_a_few_samples(rung, infos, tmp_path):
    _, _, paths = infos
    epochs = 60 if rung == "ego-status MLP" else 24
    cfg = load("tiny", None, [*RUNGS[rung], f"train_infos={paths['train']}", f"run_dir={tmp_path}", f"subset={SAMPLES}",
                              f"optim.epochs={epochs}", "optim.lr=3e-4", "optim.ema_decay=0.9", "data.photometric=false",
                              "data.grid_mask=false", "keep_last=1"])
    last = train(cfg, log=lambda *_: None)["last_checkpoint"]
    m = evaluate(last, str(paths["train"]), str(tmp_path / "eval"), weights="raw", subset=SAMPLES, log=lambda *_: None)
    fit, reference = m["model"]["uniad"]["L2"]["avg"], m["command_mean"]["uniad"]["L2"]["avg"]
    assert m["model"]["num_samples"] >= 4 and reference > 0.5, m["command_mean"]
    assert fit < 0.35 * reference, (rung, fit, reference)

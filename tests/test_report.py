"""The demo report prints every number it is given and refuses to print a missing one."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from echop.labels import COMMANDS
from echop.metrics import aggregate
from echop.report import README_BEGIN, README_END, ReportError, number, render, update_readme, write_report


def _metrics(l2_scale: float, curbev: float) -> dict:
    """metrics.json as echop eval writes it, from hand-set per-step errors (L2 grows by l2_scale per step)."""
    l2 = np.tile(l2_scale * np.arange(1, 7), (4, 1))
    col = np.zeros((4, 6), bool)
    col[0, 3] = True  # one collision at 2 s
    valid = np.ones(4, bool)
    cmds = np.array([0, 1, 2, 2])
    return {"model": aggregate(l2, col, valid), "constant_velocity": aggregate(2 * l2, col, valid),
            "per_command": {c: aggregate(l2, col, valid & (cmds == k)) for k, c in enumerate(COMMANDS)},
            "L_curbev": curbev, "bev_spread": 0.5, "num_infos": 4, "agents_per_keyframe": 3.25,
            "camera": None if curbev is None else {
                "own": {"l2_avg_uniad": 4 * l2_scale, "per_command": {"right": 4 * l2_scale, "left": 4 * l2_scale}},
                "other": {"l2_avg_uniad": 6 * l2_scale, "per_command": {"right": 8 * l2_scale, "left": 4 * l2_scale}},
                "blank": {"l2_avg_uniad": 10 * l2_scale, "per_command": {"right": 10 * l2_scale, "left": 10 * l2_scale}},
                "reliance": 1.5, "reliance_per_command": {"right": 2.0, "left": 1.0}},
            "plan": {"spread": 0.8, "spread_forward": 0.7,
                     "final_x": {"right": {"samples": 1, "plan": 4.5, "gt": 5.0}, "left": {"samples": 1, "plan": -3.0, "gt": -5.5},
                                 "straight": {"samples": 2, "plan": 0.1, "gt": 0.0}}}}


DEPARTURES = [{"key": "model.traj_norm", "value": True, "faithful": False, "why": "modes start at the mean"}]


@pytest.fixture()
def results(tmp_path):
    for name in ("curves.png", "figures/bev_00001.png", "figures/cams_00001.png"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"png")
    return {"dataset": {"dataroot": "data/demo", "scenes": 2, "train_samples": 30, "val_samples": 10,
                        "commands": {"right": 0.25, "left": 0.25, "straight": 0.5}, "traffic": 2.5},
            "budget": {"preset": "tiny", "epochs": 1, "steps": 30, "batch_size": 1, "seed": 0},
            "runs": {"SSR": {"metrics": _metrics(0.2, 0.08), "train_seconds": 10.0, "steps": 30, "departures": DEPARTURES},
                     "EchoP": {"metrics": _metrics(0.1, 0.06), "train_seconds": 11.0, "steps": 30, "departures": DEPARTURES},
                     "ego-status MLP": {"metrics": _metrics(0.05, None), "train_seconds": 1.0, "steps": 30, "departures": []}},
            "curves": "curves.png",
            "figures": {"bev": ["figures/bev_00001.png"], "cams": ["figures/cams_00001.png"], "animation": None}}


def test_report_holds_the_numbers(results, tmp_path):
    path = write_report(results, tmp_path)
    text = path.read_text()
    # EchoP: L2 at step k is 0.1 k; UniAD at 1/2/3 s = steps 2/4/6 -> 0.20 0.40 0.60, avg 0.40.
    assert "| EchoP | UniAD (at step) | 0.20 | 0.40 | 0.60 | 0.40 |" in text
    # VAD: means of steps 1..2, 1..4, 1..6 -> 0.15 0.25 0.35; CR 1 of 4 samples at step 4 -> 0, 6.25, 4.17 %.
    assert "| EchoP | VAD (average) | 0.15 | 0.25 | 0.35 | 0.25 | 0.00 | 6.25 | 4.17 |" in text
    assert "| constant velocity | UniAD (at step) | 0.40 | 0.80 | 1.20 |" in text
    assert "| EchoP | 0.0600 | -25.0 % | 0.500 |" in text  # L_curbev relative to SSR's 0.08
    assert "![training curves](curves.png)" in text and "nan" not in text.lower()
    assert (tmp_path / "results.json").is_file()
    # The ego-status MLP (L2 0.05 per step): labelled as what ego status alone reaches.
    assert "| ego-status MLP (no camera: ego status alone) | UniAD (at step) | 0.10 | 0.20 | 0.30 | 0.20 |" in text
    # Counts: 1 of 4 samples collides at step 4 (2.0 s): UniAD 0/4, 1/4, 0/4; VAD 1 of 24 (sample, step) pairs.
    assert "| EchoP | 0/4, 1/4, 0/4 | 1/24 |" in text and "| constant velocity | 0/4, 1/4, 0/4 | 1/24 |" in text
    assert "3.25 scored agents" in text and "collides in 0, 1 and 0 of 4 samples" in text
    assert "| SSR | 0.80 | +4.50 m (+5.00 m, 1 samples) | -3.00 m (-5.50 m, 1 samples) |" in text
    assert "| `model.traj_norm` | True | False | modes start at the mean |" in text
    assert "| EchoP | 0.400 | 0.600 | 1.000 | 1.50 | right 2.00, left 1.00 |" in text  # the camera-reliance diagnostic
    # EchoP 0.40 m against constant velocity 0.80 m (0.50x) and the ego-status MLP 0.20 m (2.00x).
    assert "SSR reaches 1.00x and EchoP 0.50x; against the ego-status MLP (0.20 m), 4.00x and 2.00x." in text


@pytest.mark.parametrize("path, named", [
    ("runs.EchoP.metrics.model.vad.L2.2s", "EchoP metrics: .*'vad.L2.2s'"),
    ("runs.SSR.metrics.L_curbev", "SSR metrics: .*'runs.SSR.metrics.L_curbev'"),
    ("runs.EchoP.metrics.bev_spread", "EchoP metrics: .*'runs.EchoP.metrics.bev_spread'"),
    ("runs.EchoP.metrics.constant_velocity.uniad.CR.avg", "constant-velocity metrics: .*'uniad.CR.avg'"),
    ("runs.SSR.metrics.per_command.left.uniad.L2.avg", "SSR metrics, command left: .*L2.avg"),
    ("runs.SSR.train_seconds", "'runs.SSR.train_seconds'"),
    ("runs.EchoP.metrics.plan.spread", "EchoP metrics: .*'runs.EchoP.metrics.plan.spread'"),
    ("runs.SSR.metrics.camera.reliance", "SSR metrics: .*'runs.SSR.metrics.camera.reliance'"),
    ("runs.EchoP.metrics.camera.reliance_per_command.right", "EchoP metrics: .*camera.reliance_per_command.right'"),
    ("runs.ego-status MLP.metrics.model.uniad.L2.avg", "ego-status MLP metrics: .*'uniad.L2.avg'"),
    ("runs.EchoP.metrics.agents_per_keyframe", "EchoP metrics: .*'runs.EchoP.metrics.agents_per_keyframe'"),
    ("budget.steps", "budget: .*'steps'"),
    ("dataset.commands.left", "dataset: .*'commands.left'")])
@pytest.mark.parametrize("how", ["delete", "none", "nan"])
def test_a_missing_number_is_an_error_that_names_it(results, tmp_path, path, named, how):
    broken = copy.deepcopy(results)
    *parents, leaf = path.split(".")
    node = broken
    for key in parents:
        node = node[key]
    if how == "delete":
        del node[leaf]
    else:
        node[leaf] = None if how == "none" else math.nan
    with pytest.raises(ReportError, match=named):
        write_report(broken, tmp_path)
    assert not (tmp_path / "report.md").exists()  # nothing half-written


def test_missing_run_or_figure_is_an_error(results, tmp_path):
    no_ssr = copy.deepcopy(results)
    del no_ssr["runs"]["SSR"]
    with pytest.raises(ReportError, match="no run for SSR"):
        render(no_ssr, tmp_path)
    no_ego = copy.deepcopy(results)
    del no_ego["runs"]["ego-status MLP"]
    with pytest.raises(ReportError, match="no run for ego-status MLP"):
        render(no_ego, tmp_path)
    uneven = copy.deepcopy(results)
    uneven["runs"]["SSR"]["steps"] = 29
    with pytest.raises(ReportError, match="different numbers of steps"):
        render(uneven, tmp_path)
    (tmp_path / "figures/cams_00001.png").unlink()
    with pytest.raises(ReportError, match="cams_00001.png"):
        render(results, tmp_path)


def test_number_rejects_non_numbers():
    assert number({"a": {"b": 2}}, "a.b", "x") == 2.0
    for bad in ({"a": {"b": "2"}}, {"a": {"b": True}}, {"a": 1}, {"a": {"b": math.inf}}):
        with pytest.raises(ReportError, match="x: "):
            number(bad, "a.b", "x")


def test_readme_block_is_replaced_between_the_markers(results, tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{README_BEGIN}\nold table\n{README_END}\noutro\n")
    update_readme(readme, results)
    text = readme.read_text()
    assert "old table" not in text and text.startswith("intro\n") and text.endswith("outro\n")
    assert "| EchoP | 0.40 | 8.33 | 0/4 | 0.25 | 3.47 | 0.0600 |" in text
    readme.write_text("no markers\n")
    with pytest.raises(ReportError, match="markers"):
        update_readme(readme, results)
    assert readme.read_text() == "no markers\n"


def test_readme_figure_puts_the_bev_beside_the_cameras(results, tmp_path):
    import cv2

    from echop.report import readme_figure

    cv2.imwrite(str(tmp_path / "figures/bev_00001.png"), np.full((70, 40, 3), 10, np.uint8))
    cv2.imwrite(str(tmp_path / "figures/cams_00001.png"), np.full((140, 300, 3), 200, np.uint8))
    img = cv2.imread(str(readme_figure(results, tmp_path, tmp_path / "docs/demo.png")))
    assert img.shape == (70, 40 + 150, 3) and img[:, :40].max() == 10 and img[:, 40:].min() == 200
    with pytest.raises(ReportError, match="no figure pair 1"):
        readme_figure(results, tmp_path, tmp_path / "docs/demo.png", which=1)

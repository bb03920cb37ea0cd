"""Planning metrics on hand-built cases with known answers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from echop import cli
from echop.metrics import occupancy, score

STRAIGHT = np.stack([np.zeros(6), 2.5 * np.arange(1, 7)], -1)  # 5 m/s along +y (forward)


def case(n=1, agents=1):
    return {"pred_traj": np.repeat(STRAIGHT[None], n, 0).copy(), "gt_traj": np.repeat(STRAIGHT[None], n, 0).copy(),
            "gt_mask": np.ones((n, 6)), "agent_fut_box": np.zeros((n, 6, agents, 5)),
            "agent_fut_mask": np.zeros((n, 6, agents)), "agent_category": np.full((n, agents), "", dtype="<U40")}


def put_car(d, i, t, x, y, name="vehicle.car", a=0):
    d["agent_fut_box"][i, t, a] = (x, y, np.pi / 2, 4.0, 2.0)
    d["agent_fut_mask"][i, t, a] = 1
    d["agent_category"][i, a] = name


def test_l2_both_protocols():
    d = case()
    d["pred_traj"][0] += (3.0, 4.0)  # 5 m off at every step
    d["pred_traj"][0, 5] += (0.0, 5.0)  # 10 m off at 3 s only
    r = score(d)
    assert r["uniad"]["L2"]["1s"] == pytest.approx(5) and r["uniad"]["L2"]["3s"] == pytest.approx(np.hypot(3, 9))
    assert r["vad"]["L2"]["3s"] == pytest.approx((5 * 5 + np.hypot(3, 9)) / 6)
    assert r["vad"]["L2"]["avg"] == pytest.approx((r["vad"]["L2"]["1s"] + r["vad"]["L2"]["2s"] + r["vad"]["L2"]["3s"]) / 3)


def test_collision_exactly_at_the_2s_step():
    d = case()
    d["gt_traj"][0, :, 0] = -10.0  # the GT drives 10 m to the left: never touches the car
    put_car(d, 0, 3, 0.0, STRAIGHT[3, 1] + 1.0)  # a car on the planned waypoint at step 3 (2.0 s) only
    r = score(d)
    assert r["vad"]["CR"] == pytest.approx({"1s": 0.0, "2s": 25.0, "3s": 100 / 6, "avg": (25 + 100 / 6) / 3})
    assert r["uniad"]["CR"] == pytest.approx({"1s": 0.0, "2s": 100.0, "3s": 0.0, "avg": 100 / 3})


def test_collision_counts_give_each_rate_its_numerator_and_denominator():
    d = case(n=4)
    d["gt_traj"][:, :, 0] = -10.0
    put_car(d, 0, 3, 0.0, STRAIGHT[3, 1] + 1.0)  # sample 0 collides at step 3 (2.0 s) only
    put_car(d, 1, 5, 0.0, STRAIGHT[5, 1] + 1.0)  # sample 1 at step 5 (3.0 s) only
    r = score(d)
    assert r["uniad"]["collisions"] == {"1s": [0, 4], "2s": [1, 4], "3s": [1, 4]}  # samples at the step
    assert r["vad"]["collisions"] == {"1s": [0, 8], "2s": [1, 16], "3s": [2, 24]}  # (sample, step) pairs
    assert r["uniad"]["CR"]["2s"] == 25.0 and r["vad"]["CR"]["3s"] == pytest.approx(100 * 2 / 24)


def test_steps_where_the_gt_collides_are_excluded():
    d = case()
    put_car(d, 0, 3, 0.0, STRAIGHT[3, 1] + 1.0)  # both the plan and the GT run into it at step 3
    assert score(d)["vad"]["CR"]["3s"] == 0.0 and score(d)["uniad"]["CR"]["2s"] == 0.0


def test_samples_without_six_future_steps_are_dropped():
    d = case(n=2)
    d["pred_traj"][1] += 100.0
    d["gt_mask"][1, 5] = 0
    r = score(d)
    assert r["num_samples"] == 1 and r["vad"]["L2"]["3s"] == 0.0


def test_waypoints_off_the_grid_are_clamped_onto_the_border():
    d = case()
    d["pred_traj"][0, 2] = (80.0, 5.0)  # 80 m to the right: off the +-50 m grid
    put_car(d, 0, 2, 49.0, 5.0)  # a car on the grid's right border, level with the waypoint
    r = score(d)
    assert r["uniad"]["CR"]["3s"] == 0.0 and r["vad"]["CR"]["2s"] == 25.0


def test_categories_are_resolved_by_name():
    d = case()
    d["gt_traj"][0, :, 0] = -10.0
    put_car(d, 0, 1, 0.0, STRAIGHT[1, 1] + 1.0, name="movable_object.barrier")
    assert score(d)["uniad"]["CR"]["1s"] == 0.0  # barriers do not count
    d["agent_category"][0, 0] = "human.pedestrian.adult"
    assert score(d)["uniad"]["CR"]["1s"] == 100.0
    occ = occupancy(d["agent_fut_box"][0], d["agent_fut_mask"][0], np.array(["vehicle.truck"]))
    assert occ[1].sum() == 9 * 5  # a 4 m x 2 m box: rows 2y +- 4, columns 2x +- 2 (inclusive)


def test_bad_input_and_the_command(tmp_path, capsys):
    d = case()
    with pytest.raises(ValueError, match="missing key.*gt_mask"):
        score({k: v for k, v in d.items() if k != "gt_mask"})
    with pytest.raises(ValueError, match="pred_traj has shape"):
        score(d | {"pred_traj": d["pred_traj"][:, :5]})
    with pytest.raises(ValueError, match="gt_traj contains NaN"):
        score(d | {"gt_traj": np.full((1, 6, 2), np.nan)})
    path = tmp_path / "pred.npz"
    np.savez(path, **d)
    assert cli.main(["score", str(path), "--json", str(tmp_path / "m.json")]) == 0
    assert "| UniAD (at step) |" in capsys.readouterr().out
    assert json.loads((tmp_path / "m.json").read_text())["vad"]["L2"]["avg"] == 0.0
    np.savez(tmp_path / "bad.npz", pred_traj=d["pred_traj"])
    assert cli.main(["score", str(tmp_path / "bad.npz")]) == 2 and "missing key" in capsys.readouterr().err
    # Nothing to score is an error, not a table of NaNs, and no JSON is written.
    np.savez(tmp_path / "none.npz", **(d | {"gt_mask": np.zeros((1, 6))}))
    assert cli.main(["score", str(tmp_path / "none.npz"), "--json", str(tmp_path / "none.json")]) == 2
    assert "nothing to score" in capsys.readouterr().err and not (tmp_path / "none.json").exists()


def test_evaluation_boxes_are_the_devkits_and_a_box_on_the_plan_collides_at_that_step(nusc, infos):
    """End to end: the scored agents' future boxes that eval builds from the infos (x, y, yaw, l, w in the
    current LiDAR frame) are the devkit's own boxes of those annotations, moved into that frame; and a devkit
    box put on the plan at one step makes exactly that step collide."""
    from pyquaternion import Quaternion

    from echop.evaluate import agent_futures

    _, val, _ = infos

    def in_lidar(box, info):
        box.translate(-np.asarray(info["ego2global_translation"])), box.rotate(Quaternion(info["ego2global_rotation"]).inverse)
        box.translate(-np.asarray(info["lidar2ego_translation"])), box.rotate(Quaternion(info["lidar2ego_rotation"]).inverse)
        return np.array([*box.center[:2], box.orientation.yaw_pitch_roll[0], box.wlh[1], box.wlh[0]])

    checked = 0
    for info in val:
        fut, mask, names = agent_futures(info)
        if not mask.any():
            continue
        devkit = {t: [] for t in range(6)}  # every annotation's box t + 1 keyframes ahead, in this frame
        for ann in nusc.get("sample", info["token"])["anns"]:
            a = nusc.get("sample_annotation", ann)
            for t in range(6):
                if not a["next"]:
                    break
                a = nusc.get("sample_annotation", a["next"])
                devkit[t].append(in_lidar(nusc.get_box(a["token"]), info))
        for t, agent in zip(*np.nonzero(mask)):
            ref = np.array(devkit[t])
            d = np.abs(ref - fut[t, agent])
            d[:, 2] = np.abs((d[:, 2] + np.pi) % (2 * np.pi) - np.pi)  # yaw, wrapped
            assert d.max(1).min() < 1e-3, (info["token"], t, agent, fut[t, agent], ref[np.argmin(d.max(1))])
            checked += 1
    assert checked > 20
    # A devkit box (real size and heading) centred on the plan at 2 s only: exactly that step collides.
    box = fut[t, agent].copy()
    plan = STRAIGHT + np.array([4.0, 0.0])  # 4 m to the right of the GT, clear of the GT's footprint
    d = case()
    d["pred_traj"][0] = plan
    box[:2] = plan[3]
    d["agent_fut_box"][0, 3, 0], d["agent_fut_mask"][0, 3, 0], d["agent_category"][0, 0] = box, 1, names[agent]
    r = score(d)
    assert r["uniad"]["CR"]["2s"] == 100.0 and r["uniad"]["CR"]["1s"] == 0.0 and r["uniad"]["CR"]["3s"] == 0.0
    assert r["uniad"]["collisions"]["2s"] == [1, 1] and r["vad"]["collisions"]["3s"] == [1, 6]

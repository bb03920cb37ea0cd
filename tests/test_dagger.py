"""``echop dagger``: the expert's branch, the labelled dataset it writes, and training on it with the original."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from echop import cli
from echop.closed_loop.agents import ConstantVelocityPolicy, ExpertPolicy
from echop.closed_loop.dagger import DaggerConfig, DaggerError, DaggerJob, dagger, drive_scene, expert_branch
from echop.closed_loop.routes import SEED_BASE, Route
from echop.closed_loop.sim import Episode
from echop.config import load
from echop.data.infos import InfoError, load_infos, load_train_infos
from echop.data.prepare import prepare
from echop.train import train

SMALL = (320, 180)


@pytest.fixture(scope="module")
def checkpoint(infos, tmp_path_factory):
    run = tmp_path_factory.mktemp("dagger_learner")
    cfg = load("tiny", None, [f"train_infos={infos[2]['train']}", f"run_dir={run}", "max_steps=2"])
    return train(cfg, log=lambda *_: None)["last_checkpoint"]


def test_the_branch_is_the_experts_own_drive_and_leaves_the_world_as_it_was():
    ep = Episode(Route("dg", "highway", SEED_BASE + 9002, traffic=0.5, max_length=80.0), SMALL)
    expert = ExpertPolicy()
    expert.reset(ep)
    for _ in range(7):
        ep.step(expert.act(ep))
    before = [(v.position.copy(), v.speed) for v in ep.road.vehicles]
    branch = expert_branch(ep, expert)  # [6, 3]
    assert [(v.position.tolist(), v.speed) for v in ep.road.vehicles] == [(p.tolist(), s) for p, s in before]
    for i in range(30):  # the expert drives on for real: the branch foresaw it
        ep.step(expert.act(ep))
        if (i + 1) % 5 == 0:
            got = np.array([*ep.ego.position, ep.ego.heading])
            assert got == pytest.approx(branch[i // 5], abs=0.05), i


def test_a_learner_off_the_lane_is_labelled_with_the_way_back():
    """Constant velocity from a start 1 m beside the lane does not steer back; every label does."""
    job = DaggerJob(0, "scene-9000", "highway", 1, "", *SMALL, num_keyframes=6, traffic=0.5, sim_seed=SEED_BASE + 9002,
                    of="dg", dagger=DaggerConfig(checkpoint="", data="", out="", takeover_m=5.0))

    class Offset(ConstantVelocityPolicy):  # starts the drive 1 m to the left
        def reset(self, ep):
            h = ep.ego.heading
            ep.ego.position = ep.ego.position + np.array([np.sin(h), -np.cos(h)])
            ep.log["pos"][0] = ep.ego.position.copy()
            super().reset(ep)

    log, counts = drive_scene(job, Offset(pid_frame="vehicle"))
    assert counts["learner_ticks"] > 0 and counts["expert_ticks"] == 0 and sorted(log.expert_futures) == list(range(6))
    from echop.synth.expert import route_path

    ep = Episode(Route("dg", "highway", SEED_BASE + 9002, traffic=0.5, max_length=80.0), SMALL)
    path = route_path(log.geometry, ep.world.route)
    for k, fut in log.expert_futures.items():
        tick = 15 + 5 * k
        now = abs(path.project(log.ego_pos[tick])[1])
        logged = abs(path.project(log.ego_pos[min(tick + 30, log.num_steps - 1)])[1])
        label = abs(path.project(fut[-1, :2])[1])
        assert now > 0.5 and logged > 0.5 and label < 0.6 * now, (k, now, logged, label)
    safe, counts = drive_scene(replace(job, dagger=replace(job.dagger, takeover_m=0.5)), Offset(pid_frame="vehicle"))  # the safety driver
    assert counts["takeovers"] == 1 and counts["expert_ticks"] > 0 and abs(path.project(safe.ego_pos[-1])[1]) < 0.3


def test_dagger_writes_a_dataset_that_prepare_labels_with_the_experts_drive(tiny_dataset, infos, checkpoint, tmp_path):
    root, summary = tiny_dataset
    out = tmp_path / "dagger"
    assert cli.main(["dagger", "--checkpoint", checkpoint, "--data", str(root), "--out", str(out), "--max-scenes", "2",
                     "--workers", "1", "--beta", "0.3", "--first-scene", "9100"]) == 0
    record = json.loads((out / "echop_synth.json").read_text())
    scenes = record["scenes"]
    two = tmp_path / "two_workers"  # the same data from two worker processes
    dagger(DaggerConfig(checkpoint=checkpoint, data=str(root), out=str(two), max_scenes=2, workers=2, beta=0.3,
                        first_scene=9100))
    assert json.loads((two / "echop_synth.json").read_text())["scenes"] == scenes
    for table in ("ego_pose", "sample_annotation"):
        assert (two / record["version"] / f"{table}.json").read_bytes() == (out / record["version"] / f"{table}.json").read_bytes()
    assert [s["name"] for s in scenes] == ["scene-9100", "scene-9101"] == record["split"]["train"] and not record["split"]["val"]
    assert [s["dagger_of"] for s in scenes] == summary["split"]["train"][:2] and record["dagger"]["beta"] == 0.3
    assert all(s["dagger"]["learner_ticks"] > 0 and s["dagger"]["expert_ticks"] > 0 for s in scenes)  # the mixture
    paths = prepare(str(out), record["version"], str(tmp_path / "dg_{split}.pkl"), splits=("train",), log=lambda *_: None)
    dg, _ = load_infos(paths["train"], str(out))
    assert len(dg) == 2 * 10 and all(info["fut_valid_flag"] for info in dg)
    from echop.data.infos import info_lidar_to_global

    differs = 0
    for info in dg:
        expert = np.array(next(s for s in scenes if s["name"] == info["scene_name"])["expert_futures"][str(info["timestamp"])])
        g2l = np.linalg.inv(info_lidar_to_global(info))
        want = expert @ g2l[:2, :2].T + g2l[:2, 3]  # the expert's positions in this sample's LiDAR frame
        assert np.cumsum(info["gt_ego_fut_trajs"], 0) == pytest.approx(want, abs=1e-3)
        nxt = next((i for i in dg if i["token"] == info["next"]), None)
        if nxt is not None:  # where the drive went 0.5 s later, against the label's first step
            logged = (g2l @ info_lidar_to_global(nxt)[:, 3])[:2]
            differs += bool(np.linalg.norm(logged - want[0]) > 0.05)
    assert differs > 0  # the learner did not drive as the expert would have
    both, _ = load_train_infos(f"{infos[2]['train']},{paths['train']}")
    assert len(both) == len(infos[0]) + len(dg)
    run = tmp_path / "run"
    cfg = load("tiny", None, [f"train_infos={infos[2]['train']},{paths['train']}", f"run_dir={run}", "max_steps=2"])
    assert train(cfg, log=lambda *_: None)["steps"] == 2
    with pytest.raises(InfoError, match="both hold sample"):
        load_train_infos(f"{paths['train']},{paths['train']}")


@pytest.mark.parametrize("args, message", [
    (["--beta", "1.5"], "--beta"), (["--takeover-m", "0.1"], "--takeover-m"), (["--pid-frame", "car"], "--pid-frame"),
    (["--first-scene", "12"], "--first-scene"), (["--max-scenes", "-1"], "--max-scenes")])
def test_dagger_refuses_bad_arguments_before_writing(tiny_dataset, checkpoint, tmp_path, capsys, args, message):
    root, _ = tiny_dataset
    out = tmp_path / "out"
    assert cli.main(["dagger", "--checkpoint", checkpoint, "--data", str(root), "--out", str(out), *args]) == 2
    assert message in capsys.readouterr().err and not out.exists()


def test_dagger_needs_a_dataset_of_echop_synth(checkpoint, tmp_path, capsys):
    (tmp_path / "data").mkdir()
    assert cli.main(["dagger", "--checkpoint", checkpoint, "--data", str(tmp_path / "data"), "--out", str(tmp_path / "o")]) == 2
    assert "echop_synth.json" in capsys.readouterr().err
    with pytest.raises(DaggerError, match="does not exist"):
        dagger(DaggerConfig(checkpoint=str(tmp_path / "none.pt"), data=str(tmp_path / "data"), out=str(tmp_path / "o")))

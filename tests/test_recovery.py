"""Recovery data: the expert disturbed off the lane centre drives back, and what it does while disturbed is no label."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from echop.data.infos import InfoError, SceneLabels, ego_future, lidar_to_global, load_infos, scene_labels, scene_splits
from echop.data.prepare import prepare
from echop.synth.expert import route_path
from echop.synth.generate import SynthConfig, generate
from echop.synth.scenarios import build_world
from echop.synth.simulate import Disturbance, disturbance_schedule, simulate


def test_a_disturbed_expert_leaves_the_lane_centre_and_drives_back():
    world = build_world("intersection", 3)
    log = simulate(world, 3, 9.0, (Disturbance(2.0, 4.0, 1.2),))
    path = route_path(log.geometry, world.route)
    r = np.array([path.project(p)[1] for p in log.ego_pos])  # [T] lateral offset from the route's centre line
    assert not log.ego_crashed
    assert np.abs(r[:20]).max() < 0.2  # centred before the disturbance
    assert r[20:41].max() > 0.7  # drifts towards the offset reference
    assert np.abs(r[75:]).max() < 0.3  # back on the centre line within 3.5 s of its end
    undisturbed = simulate(build_world("intersection", 3), 3, 9.0)
    assert np.allclose(undisturbed.ego_pos[:20], log.ego_pos[:20])


def test_the_schedule_spaces_disturbances_and_zero_means_none():
    rng = np.random.default_rng(0)
    ds = disturbance_schedule(rng, 60.0, 6.0)
    assert 6 <= len(ds) <= 12
    assert all(1.5 <= d.end - d.start <= 2.5 and 0.8 <= abs(d.offset) <= 1.5 for d in ds)
    assert all(b.start - a.end >= 4.5 for a, b in zip(ds, ds[1:]))
    assert disturbance_schedule(rng, 60.0, 0.0) == []


def test_a_step_that_a_disturbance_reaches_is_masked_as_past_the_scenes_end(nusc):
    scene = nusc.scene[0]
    samples = [nusc.get("sample", scene["first_sample_token"])]
    while samples[-1]["next"]:
        samples.append(nusc.get("sample", samples[-1]["next"]))
    ts = [s["timestamp"] for s in samples]
    disturbed = SceneLabels(((ts[1] + 1, ts[3] + 1),))  # starts after keyframe 1, ends after keyframe 3

    def future(k, d=SceneLabels()):
        return ego_future(nusc, samples[k], np.linalg.inv(lidar_to_global(nusc, samples[k])), d)

    traj, mask, cmd = future(0, disturbed)
    clean_traj, clean_mask, _ = future(0)
    assert mask.tolist() == [1, 0, 0, 0, 0, 0] and clean_mask.all()
    assert np.allclose(traj[0], clean_traj[0]) and np.allclose(traj[1:], 0)  # as VAD pads a scene's end
    assert not future(3, disturbed)[1].any()  # disturbed until after this keyframe: no step is a label
    for got, want in zip(future(4, disturbed), future(4)):  # after the disturbance: the recovery, unmasked
        assert np.array_equal(got, want)


def test_recovery_data_adds_disturbed_twins_of_the_training_scenes_and_prepare_masks_them(tmp_path):
    small = dict(scenes=2, seed=3, keyframes=8, width=160, height=90, workers=1)
    plain = generate(SynthConfig(out=str(tmp_path / "plain"), **small))
    rec = generate(SynthConfig(out=str(tmp_path / "rec"), recovery_every=3.0, **small))
    assert rec["scenes"][:2] == plain["scenes"] and plain["split"]["val"] == rec["split"]["val"]
    twin = rec["scenes"][2]
    assert len(rec["scenes"]) == 3 and twin["twin_of"] == plain["split"]["train"][0] and twin["disturbances"]
    assert rec["split"]["train"] == plain["split"]["train"] + [twin["name"]]
    assert not any(s["disturbances"] for s in plain["scenes"])
    for table in ("ego_pose", "sample", "sample_data"):  # the plain scenes' rows, byte for byte, then the twin's
        rows = json.loads((tmp_path / "rec" / rec["version"] / f"{table}.json").read_text())
        plain_rows = json.loads((tmp_path / "plain" / rec["version"] / f"{table}.json").read_text())
        assert rows[: len(plain_rows)] == plain_rows and len(rows) > len(plain_rows)
    paths = prepare(str(tmp_path / "rec"), rec["version"], str(tmp_path / "infos_{split}.pkl"), log=lambda *_: None)
    infos, _ = load_infos(paths["train"], str(tmp_path / "rec"))
    scene = [info for info in infos if info["scene_name"] == twin["name"]]
    masked_inside_the_scene = 0
    for i, info in enumerate(scene):
        future_ts = [f["timestamp"] for f in scene[i + 1: i + 7]]
        disturbed = [float(not any(info["timestamp"] < end and t > start for start, end, _ in twin["disturbances"]))
                     for t in future_ts]
        assert info["gt_ego_fut_masks"].tolist() == disturbed + [0.0] * (6 - len(future_ts)), i
        assert info["fut_valid_flag"] == (len(future_ts) == 6 and all(disturbed))
        masked_inside_the_scene += disturbed.count(0.0)
    assert masked_inside_the_scene > 0


@pytest.mark.parametrize("bad", ['{"scenes": [{"name": "scene-0001", "disturbances": [["x", 1, 0.5]]}]}',
                                 '{"scenes": [{"disturbances": []}]}', "not json",
                                 '{"scenes": [{"name": "scene-9000", "expert_futures": {"1": [[0.0, 1.0]]}}]}'])
def test_a_broken_generator_record_is_named(tmp_path, bad):
    (tmp_path / "echop_synth.json").write_text(bad)
    with pytest.raises(InfoError, match="echop_synth.json"):
        scene_labels(str(tmp_path))
    with pytest.raises(InfoError, match="echop_synth.json"):  # the split comes from the same record
        scene_splits(SimpleNamespace(scene=[]), str(tmp_path))
    assert scene_labels(str(tmp_path / "elsewhere")) == {}  # no record: real data, no disturbances

"""``echop drive``: routes, the simulator loop, the policies, resuming, failures and determinism."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from echop.closed_loop import agents
from echop.closed_loop.agents import ConstantVelocityPolicy, ExpertPolicy, ModelPolicy
from echop.closed_loop.drive import DriveConfig, drive, run_route
from echop.closed_loop.metrics import succeeded
from echop.closed_loop.routes import FAMILIES, SEED_BASE, V2_REPLACED, Route, RouteSetError, digest, load_route_set
from echop.closed_loop.sim import Episode
from echop.data.dataset import lidar2img
from echop.errors import InputError

SMALL = (320, 180)
HIGHWAY = Route("hw-test", "highway", SEED_BASE + 9001, traffic=1.0, max_length=60.0)


def _same(a: dict, b: dict) -> bool:
    return {k: v for k, v in a.items() if k != "wall_s"} == {k: v for k, v in b.items() if k != "wall_s"}


def test_route_sets_are_versioned_disjoint_from_training_seeds_and_validated(tmp_path):
    for version in ("v1", "v2"):
        name, routes = load_route_set(version)
        assert name == version and len(routes) == 48 and len({r.route_id for r in routes}) == 48
        assert all(sum(r.family == f for r in routes) == 12 for f in FAMILIES)
        assert min(r.seed for r in routes) >= SEED_BASE > (1 << 30) * 1000 + 8  # echop synth's largest scene seed
        assert sum(r.event == "lead_hard_brake" for r in routes) == 6
    v1, v2 = load_route_set("v1")[1], load_route_set("v2")[1]
    replaced = [(a, b) for a, b in zip(v1, v2) if a != b]
    assert {a.route_id: b.route_id for a, b in replaced} == V2_REPLACED
    assert all(a.family == b.family and a.traffic == b.traffic for a, b in replaced)
    assert not {r.seed for r in v1} & {b.seed for _, b in replaced}  # new scenarios, not renamed ones
    assert digest(v1) != digest(v2)
    # dev and demo: the first routes of each family of the default set (merge-12 in merge-00's place), then signal routes
    assert [r.route_id for r in load_route_set("dev")[1]] == [
        "intersection-00", "intersection-01", "roundabout-00", "roundabout-01", "highway-00", "highway-01", "merge-12",
        "merge-01", "intersection-lights-00", "intersection-stop-00"]
    assert [r.route_id for r in load_route_set("demo")[1]] == ["intersection-00", "roundabout-00", "highway-00", "merge-12",
                                                               "intersection-lights-00"]
    with pytest.raises(RouteSetError, match="unknown route set 'v9'"):
        load_route_set("v9")
    bad = tmp_path / "routes.json"
    bad.write_text(json.dumps([{"route_id": "a", "family": "desert", "seed": 1}]))
    with pytest.raises(RouteSetError, match="route 0: unknown family 'desert'"):
        load_route_set(str(bad))
    bad.write_text(json.dumps([{"route_id": "a", "family": "merge", "seed": 1, "speed": 3}]))
    with pytest.raises(RouteSetError, match="unknown field"):
        load_route_set(str(bad))


def test_the_expert_succeeds_on_v2s_replacement_routes():
    """Each route that v2 put in place of a v1 route the expert failed; the whole set: ``echop drive --routes v2
    --references expert`` (docs/closed_loop.md)."""
    cfg = DriveConfig(render_size=SMALL)
    for route in (r for r in load_route_set("v2")[1] if r.route_id in V2_REPLACED.values()):
        rec, _, _ = run_route(ExpertPolicy(), route, cfg)
        assert succeeded(rec), (route.route_id, rec["status"], {k: v for k, v in rec["infractions"].items() if v})


def test_the_expert_completes_a_route_and_the_run_is_deterministic():
    cfg = DriveConfig(render_size=SMALL)
    rec, _, info = run_route(ExpertPolicy(), HIGHWAY, cfg)
    assert rec["status"] == "Completed" and rec["scores"]["score_composed"] == 100.0
    assert rec["route_length"] == pytest.approx(60.0, abs=1.0) and len(rec["efficiency_checkpoints"]) == 20
    assert set(info["0"]) == {"acceleration", "angular_velocity", "forward_vector", "right_vector", "location", "rotation"}
    a, _, _ = run_route(ConstantVelocityPolicy(), HIGHWAY, cfg)
    b, _, _ = run_route(ConstantVelocityPolicy(), HIGHWAY, cfg)
    assert _same(a, b)


def test_a_stopped_lead_vehicle_is_hit_by_constant_velocity_and_the_ego_drives_on():
    route = Route("brake-test", "highway", SEED_BASE + 9002, traffic=2.5, max_length=120.0, event="lead_hard_brake",
                  event_time=0.5)
    cfg = DriveConfig(render_size=SMALL)
    cv, _, _ = run_route(ConstantVelocityPolicy(), route, cfg)
    assert cv["event_fired"]
    assert len(cv["infractions"]["collisions_vehicle"]) >= 1 and cv["scores"]["score_penalty"] <= 0.6
    assert cv["collisions"][0]["actor"] == 1  # actors are numbered per route (the same in any process)
    hit = cv["collisions"][0]["time"]
    assert cv["duration_s"] > hit + 1.0  # logged, then driven on (highway-env alone would freeze the ego)
    expert, _, _ = run_route(ExpertPolicy(), route, cfg)
    assert expert["infractions"]["collisions_vehicle"] == [] and expert["scores"]["score_composed"] > cv["scores"]["score_composed"]


def test_a_crash_inside_a_route_is_that_routes_failure_and_the_run_resumes_route_by_route(tmp_path, monkeypatch):
    routes = tmp_path / "two.json"
    routes.write_text(json.dumps([{"route_id": "r0", "family": "highway", "seed": SEED_BASE + 9003, "max_length": 40.0},
                                  {"route_id": "r1", "family": "highway", "seed": SEED_BASE + 9004, "max_length": 40.0}]))
    cfg = DriveConfig(routes=str(routes), out=str(tmp_path / "out"), references=("constant velocity",), workers=1,
                      render_size=SMALL, max_routes=1)
    drive(cfg, log=lambda *_: None)
    rec_path = tmp_path / "out" / "constant_velocity" / "records.jsonl"
    first = rec_path.read_text()
    real_plan = ConstantVelocityPolicy.plan

    def failing(self, ep, command):
        if ep.tick >= 10:
            raise RuntimeError("planner exploded")
        return real_plan(self, ep, command)

    monkeypatch.setattr(ConstantVelocityPolicy, "plan", failing)
    lines = []
    res = drive(DriveConfig(**{**cfg.__dict__, "max_routes": 0}), log=lines.append)
    assert any("1 routes already driven, 1 to go" in line for line in lines)
    records = [json.loads(x) for x in rec_path.read_text().splitlines()]
    assert rec_path.read_text().startswith(first) and [r["route_id"] for r in records] == ["r0", "r1"]
    assert records[1]["status"] == "Failed - Simulation crashed" and "planner exploded" in records[1]["error"]
    assert res["planners"]["constant velocity"]["routes"] == 2
    assert "| constant velocity |" in (tmp_path / "out" / "results.md").read_text()
    with pytest.raises(InputError, match="holds results of other settings"):
        drive(DriveConfig(**{**cfg.__dict__, "plan_every": 1}), log=lambda *_: None)


@pytest.fixture(scope="module")
def tiny_model():
    from echop.checkpoint import build_model
    from echop.config import load

    torch.manual_seed(0)
    cfg = load("tiny", None, [])
    return build_model(cfg).eval(), cfg


def test_the_model_sees_the_datasets_inputs_and_the_feature_cache_changes_nothing(tiny_model):
    model, cfg = tiny_model
    ep = Episode(HIGHWAY, SMALL)
    policy = ModelPolicy(model, cfg, "tiny")
    policy.reset(ep)
    info = policy.frame_info(ep, command=2)
    cam = info["cams"]["CAM_FRONT"]
    s2e = ep.rig["CAM_FRONT"].sensor_to_ego()
    l2e = ep.rig["LIDAR_TOP"].sensor_to_ego()
    expected = np.eye(4)
    expected[:3, :3] = ep.rig["CAM_FRONT"].intrinsic
    expected = expected @ np.linalg.inv(s2e) @ l2e  # LiDAR -> camera pixels, straight from the rig
    assert lidar2img(cam, (1.0, 1.0)) == pytest.approx(expected, abs=1e-9)
    v = ep.ego.speed
    # straight on, y forward (the LIDAR_TOP calibration is 0.1 deg off the axes, as on the real car)
    assert info["gt_ego_his_trajs"] == pytest.approx(np.array([[0.0, 0.5 * v]] * 2), abs=0.03)
    assert info["can_bus"][13] == pytest.approx(v) and info["gt_ego_fut_cmd"].tolist() == [0.0, 0.0, 1.0]
    uncached = ModelPolicy(*_fresh(model, cfg), "uncached")
    uncached.model.backbone.cache_trunk(size=0)  # no cache
    plans = {}
    for pol in (policy, uncached):
        ep = Episode(HIGHWAY, SMALL)
        pol.reset(ep)
        out = []
        for _ in range(16):  # four plans: the queue fills, frames are reused from the cache
            ep.step(pol.act(ep))
            out.append(pol.last_plan_lidar.copy())
        plans[pol.name] = np.array(out)
    assert np.array_equal(plans["tiny"], plans["uncached"])


def test_the_ego_status_mlp_plans_the_same_without_renders():
    from echop.checkpoint import build_model
    from echop.config import load

    torch.manual_seed(0)
    cfg = load("tiny", None, ["planner=ego_mlp"])
    model = build_model(cfg).eval()
    plans = []
    for reads_images in (False, True):
        policy = ModelPolicy(model, cfg, "mlp")
        policy.reads_images = reads_images  # True: six renders per frame, as a camera model gets
        ep = Episode(HIGHWAY, SMALL)
        policy.reset(ep)
        out = []
        for _ in range(11):
            ep.step(policy.act(ep))
            out.append(policy.last_plan_lidar.copy())
        plans.append(np.array(out))
    assert policy.blank is None and np.array_equal(*plans)


def _fresh(model, cfg):
    import copy

    m = copy.deepcopy(model)
    return m, cfg


def test_drive_cli_errors(tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, "-m", "echop.cli", "drive", *args], capture_output=True, text=True)

    r = run("--routes", "nope", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "unknown route set 'nope'" in r.stderr and "Traceback" not in r.stderr
    r = run("--routes", "demo", "--checkpoint", "model.pt", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "NAME=PATH" in r.stderr
    bad = tmp_path / "bad.pt"
    bad.write_text("not a checkpoint")
    r = run("--routes", "demo", "--checkpoint", f"x={bad}", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and str(bad) in r.stderr and "Traceback" not in r.stderr
    r = run("--routes", "demo", "--command", "north", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "--command" in r.stderr
    r = run("--routes", "demo", "--pid-frame", "north", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "--pid-frame" in r.stderr and "Traceback" not in r.stderr
    for workers in ("0", "-1"):
        r = run("--routes", "demo", "--workers", workers, "--out", str(tmp_path / "o"))
        assert r.returncode == 2 and "--workers" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


def test_control_mapping():
    a = agents.control_to_action(steer=0.5, throttle=0.75, brake=0.0, speed=10.0)
    assert a["steering"] == pytest.approx(0.5 * agents.STEER_MAX)
    assert a["acceleration"] == pytest.approx(0.75 * agents.THROTTLE_ACCEL - agents.ROLLING * 10.0)
    assert agents.control_to_action(0.0, 0.0, 1.0, 0.0)["acceleration"] == -agents.BRAKE_DECEL


def test_a_lateral_offset_starts_the_ego_beside_its_lane_centre_and_the_expert_drives_back():
    import benchmarks.recovery_test as rt

    route = next(r for r in load_route_set("demo")[1] if r.family == "highway")
    for offset in (1.0, -1.0):
        ep = Episode(route, SMALL, lateral_offset=offset)
        assert rt.lane_distance(ep) == pytest.approx(offset, abs=0.05)
        lane = rt.nearest_lane(ep)
        centre = lane.position(lane.local_coordinates(ep.ego.position)[0], 0.0)
        lidar = np.linalg.inv(ep.lidar_to_global(0)) @ np.array([*ep.tile.to_global(centre), 0.0, 1.0])
        assert lidar[0] == pytest.approx(offset, abs=0.05)  # moved left, the ego sees the centre to its right (lidar x)
    d = rt.drive_offset(ExpertPolicy(), route, 1.0, 5.0, SMALL)
    assert abs(d[-1]) < 0.2 < abs(d[0])


def test_the_vehicle_pid_frame_turns_the_plan_onto_the_heading_and_ends_the_rightward_drift():
    import benchmarks.recovery_test as rt

    route = next(r for r in load_route_set("demo")[1] if r.family == "highway")
    ep = Episode(route, SMALL)
    forward = np.linalg.inv(ep.rig["LIDAR_TOP"].sensor_to_ego()[:3, :3]) @ np.array([1.0, 0.0, 0.0])
    assert forward[0] > 1e-3  # the nuScenes LIDAR_TOP calibration: the heading lies right of the LiDAR's +y
    for frame, want in (("lidar", forward[:2]), ("vehicle", np.array([0.0, 1.0]))):
        policy = ConstantVelocityPolicy(pid_frame=frame)
        policy.reset(ep)
        assert np.allclose(policy.to_pid @ forward[:2] / np.linalg.norm(forward[:2]), want / np.linalg.norm(want),
                           atol=1e-9)
    drift = {frame: rt.drive_offset(ConstantVelocityPolicy(pid_frame=frame), route, 1.0, 4.0, SMALL)[-1] - 1.0
             for frame in ("lidar", "vehicle")}
    assert drift["lidar"] < -0.3 and abs(drift["vehicle"]) < 0.6 * abs(drift["lidar"])

"""Bench2Drive's controller, route planner and metrics on hand-built inputs with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from echop.closed_loop.metrics import (CollisionLog, RouteCompletion, aggregate, comfort, efficiency_checkpoints,
                                       route_scores, succeeded)
from echop.closed_loop.pid import PIDConfig, PIDController
from echop.closed_loop.route import GeoReference, RoutePlanner, downsample, junction_options, lateral_to_index
from echop.labels import RoadOption, roadoption_to_index


def straight(speed: float) -> np.ndarray:
    return np.stack([np.zeros(6), speed * 0.5 * np.arange(1, 7)], 1)  # x right, y forward


def test_pid_straight_plan_steers_zero_and_accelerates_below_the_plans_speed():
    steer, throttle, brake, meta = PIDController().control(straight(8.0), speed=5.0, target=np.array([0.0, 30.0]))
    assert meta["desired_speed"] == pytest.approx(8.0 * 5 / 5)  # pairs' mean speed, origin->wp0 excluded
    assert steer == 0.0 and brake == 0.0
    assert throttle == pytest.approx(0.75)  # 5.0 x clip(3, 0, 0.25) + I + D = 1.25 + ... -> clipped to 0.75


def test_pid_brakes_when_faster_than_the_plan_or_the_plan_stops():
    _, throttle, brake, _ = PIDController().control(straight(8.0), speed=9.0, target=np.array([0.0, 30.0]))
    assert (throttle, brake) == (0.0, 1.0)  # 9 / 8 > 1.1
    _, throttle, brake, _ = PIDController().control(np.zeros((6, 2)), speed=0.0, target=np.array([0.0, 30.0]))
    assert (throttle, brake) == (0.0, 1.0)  # desired speed 0 < 0.4


def test_pid_steers_right_towards_a_right_curve_and_the_uniad_cap():
    wp = np.stack([0.3 * np.arange(1, 7) ** 2, 2.0 * np.arange(1, 7)], 1)
    steer, *_ = PIDController().control(wp, speed=4.0, target=wp[-1])
    assert steer > 0.05
    # First call: the pair (wp0, wp1) has the midpoint norm closest to 4 m (3.09 m), so the aim is wp0;
    # error = (90 - atan2(y, x)) / 90; the window starts with 40 zeros, so I = e / 40 and D = e.
    aim = wp[0]
    e = (90 - np.degrees(np.arctan2(aim[1], aim[0]))) / 90
    assert steer == pytest.approx(0.75 * e + 0.75 * e / 40 + 0.3 * e)
    _, throttle, _, _ = PIDController(PIDConfig(speed_cap=5.0)).control(straight(8.0), 6.0, np.array([0.0, 30.0]))
    assert throttle == 0.0


def test_route_planner_pops_points_within_4m_and_returns_the_next():
    route = [(np.array([0.0, 0.0]), 4), (np.array([3.0, 0.0]), 4), (np.array([20.0, 0.0]), 1), (np.array([60.0, 0.0]), 4)]
    rp = RoutePlanner(route)
    p, c = rp.run_step(np.array([0.5, 0.0]))  # (3, 0) is within 4 m: popped up to it
    assert p.tolist() == [20.0, 0.0] and c == 1
    p, c = rp.run_step(np.array([17.0, 0.0]))
    assert p.tolist() == [60.0, 0.0] and c == 4
    p, _ = rp.run_step(np.array([59.0, 0.0]))  # never fewer than two points
    assert p.tolist() == [60.0, 0.0]


def test_geo_reference_round_trip_and_solve():
    geo = GeoReference(48.0, 11.0)
    xy = np.array([123.4, -56.7])
    assert geo.to_location(geo.to_gps(xy)) == pytest.approx(xy, abs=1e-6)
    solved = GeoReference.solve(geo.to_gps(xy), xy)
    assert solved.to_location(geo.to_gps([300.0, 40.0])) == pytest.approx([300.0, 40.0], abs=0.05)


def test_command_mappings():
    assert [roadoption_to_index(o) for o in (1, 2, 3, 4, 5, 6, -1)] == [1, 0, 2, 2, 1, 0, 2]
    with pytest.raises(ValueError):
        roadoption_to_index(7)
    assert [lateral_to_index(np.array([x, 10.0])) for x in (2.5, -2.5, 1.0)] == [0, 1, 2]
    heading = np.concatenate([np.zeros(10), np.linspace(0, np.pi / 2, 10), np.full(10, np.pi / 2)])  # clockwise: right
    junction = np.r_[np.zeros(10), np.ones(10), np.zeros(10)].astype(bool)
    opts = junction_options(heading, junction)
    assert opts[:10] == [RoadOption.LANEFOLLOW] * 10 and opts[10:20] == [RoadOption.RIGHT] * 10
    assert junction_options(-heading, junction)[15] == RoadOption.LEFT
    pts = np.stack([np.arange(120.0), np.zeros(120)], 1)
    keep = downsample(pts, [4] * 40 + [1] * 20 + [4] * 60)
    assert keep == [0, 39, 40, 59, 60, 110, 119]  # first, both sides of each change, every 50 m, last


def test_route_completion_window_and_the_99_percent_rule():
    pts = np.stack([np.arange(100.0), np.zeros(100)], 1)
    rc = RouteCompletion(pts)
    for x in np.arange(0.0, 50.5, 0.5):
        rc.update(np.array([x, 0.3]))
    assert rc.percentage == pytest.approx(50.0)
    rc.update(np.array([80.0, 0.0]))  # a jump: only the 3-point window can be passed
    assert rc.percentage == pytest.approx(53.0)
    long = np.stack([np.arange(200.0), np.zeros(200)], 1)
    rc = RouteCompletion(long)
    for x in np.arange(0.0, 198.6, 0.5):  # 199 of 200 points passed: 99.5 % > 99 % and within 10 m of the end
        rc.update(np.array([x, 0.0]))
    assert rc.percentage == 100.0
    rc = RouteCompletion(pts)
    for x in np.arange(0.0, 98.6, 0.5):  # 99 of 100: 99 % is not above 99 %
        rc.update(np.array([x, 0.0]))
    assert rc.percentage == pytest.approx(99.0)


def test_collisions_are_deduplicated_like_bench2drive():
    log = CollisionLog()
    assert log.add(1.0, 7, "vehicle", [0, 0], 5.0)
    assert not log.add(3.0, 7, "vehicle", [10, 0], 5.0)  # same actor within 5 s
    assert not log.add(4.0, 8, "vehicle", [3, 0], 5.0)  # within 5 m of the last counted one
    assert not log.add(20.0, 9, "vehicle", [50, 0], 0.05)  # a stopped ego
    assert log.add(30.0, 7, "layout", [80, 0], 3.0)
    inf = log.infractions()
    assert len(inf["collisions_vehicle"]) == 1 and len(inf["collisions_layout"]) == 1
    with pytest.raises(ValueError):
        log.add(31.0, 1, "tree", [0, 0], 3.0)


def test_scores_success_and_aggregate():
    inf = {"collisions_vehicle": ["a", "b"], "collisions_layout": [], "min_speed_infractions": ["80%"]}
    s = route_scores(100.0, inf, outside_fraction=0.1)
    assert s["score_penalty"] == pytest.approx(0.6 * 0.6 * 0.9) and s["score_composed"] == pytest.approx(32.4)
    ok = {"route_id": "a", "family": "x", "status": "Completed", "scores": route_scores(100.0, {}, 0.0),
          "infractions": {"min_speed_infractions": ["90%"], "collisions_vehicle": []}, "driven_m": 500.0,
          "route_length": 500.0, "outside_fraction": 0.0,
          "efficiency_checkpoints": [90.0, 2000.0], "comfort": 1.0, "comfort_physical": 1.0, "abilities": ["Merging"]}
    bad = {**ok, "route_id": "b", "family": "y", "status": "Failed - Agent got blocked", "scores": route_scores(40.0, {}, 0.0),
           "infractions": {"vehicle_blocked": ["x"]}, "efficiency_checkpoints": [50.0], "comfort": 0.5,
           "route_length": 400.0, "outside_fraction": 0.1,
           "abilities": ["Merging", "Overtaking"]}
    assert succeeded(ok) and not succeeded(bad)
    assert not succeeded({**ok, "infractions": {"collisions_layout": ["x"]}})
    agg = aggregate([ok, bad])
    assert agg["driving_score"] == pytest.approx(70.0) and agg["success_rate"] == 50.0
    assert agg["efficiency"] == pytest.approx(70.0)  # per route (90, values > 1000 dropped; 50), then the mean
    assert agg["comfort"] == pytest.approx(75.0)
    assert agg["abilities"]["Merging"]["success_rate"] == 50.0 and agg["abilities"]["Overtaking"]["success_rate"] == 0.0
    assert agg["infractions_per_km"]["vehicle_blocked"] == pytest.approx(1.0)
    assert set(agg["per_family"]) == {"x", "y"}
    # Outside the lanes: 10 % of route b's 400 m (40 m) in the 500 m it drove, none of route a's 500 m: the share
    # of the distance driven, not of the route's length.
    assert agg["outside_share"] == pytest.approx(40 / 1000) and agg["per_family"]["y"]["outside_share"] == pytest.approx(0.08)
    assert agg["per_family"]["x"]["outside_share"] == 0.0


def test_efficiency_checkpoints():
    progress = np.linspace(0, 100, 201)  # 100 m route
    ego = np.full(201, 10.0)
    traffic = np.full(201, 5.0)
    traffic[:50] = np.nan  # no NPC in the first 25 m: the checkpoints at 5..20 m have no value
    eff = efficiency_checkpoints(progress, ego, traffic, 100.0)
    assert len(eff) == 16 and eff == pytest.approx([200.0] * 16)
    traffic[:] = np.r_[np.full(101, 5.0), np.full(100, 20.0)]  # traffic faster on the second half
    eff = efficiency_checkpoints(progress, ego, traffic, 100.0)
    assert eff[0] == pytest.approx(200.0) and eff[-1] == pytest.approx(50.0)


def _motion(n, speed=10.0, accel=0.0, yaw_rate_deg=0.0):
    return {"acceleration": [[accel, 0.0, 0.0]] * n, "angular_velocity": [[0.0, 0.0, yaw_rate_deg]] * n,
            "forward_vector": [[1.0, 0.0, 0.0]] * n, "right_vector": [[0.0, 1.0, 0.0]] * n}


def test_comfort_bounds_and_the_degree_quirk():
    assert comfort(_motion(60)) == 1.0
    jerky = _motion(60)
    jerky["acceleration"] = [[(-6.0 if (i // 3) % 2 else 2.0), 0.0, 0.0] for i in range(60)]
    assert comfort(jerky) == 0.0
    turning = _motion(60, yaw_rate_deg=10.0)  # 10 deg/s = 0.17 rad/s: comfortable, but CARLA's deg/s fails 0.95
    assert comfort(turning) == 0.0 and comfort(turning, physical=True) == 1.0
    half = _motion(40)
    half["acceleration"] = [[0.0, 0.0, 0.0]] * 20 + [[(-6.0 if (i // 3) % 2 else 2.0), 0.0, 0.0] for i in range(20)]
    assert comfort(half) == 0.5  # one of two 20-step chunks

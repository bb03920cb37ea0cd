"""Traffic lights and stop signs: the cycle, who obeys them, how the closed loop scores them, and what the
sensors, the map and the dataset record of them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from echop.closed_loop import video
from echop.closed_loop.agents import ExpertPolicy
from echop.closed_loop.drive import DriveConfig, run_route
from echop.closed_loop.metrics import PENALTY, TrafficRuleMonitor, succeeded
from echop.closed_loop.routes import SEED_BASE, Route, RouteSetError, digest, load_route_set, validate_route
from echop.closed_loop.sim import Episode
from echop.synth import lidar, signals
from echop.synth.signals import LightCycle

TINY_IMAGE = (128, 64)  # the tiny preset's camera size


def _route(control: str, seed: int = 9100) -> Route:
    return Route(f"{control}-test", "intersection", SEED_BASE + seed, traffic=0.1, max_length=130.0, control=control)


def _mine(ep: Episode) -> signals.Signal:
    """The signal on the ego's approach."""
    return next(s for s in ep.world.controls.signals if s.lane in ep.world.route)


def _red_from_start(ep: Episode, seconds: float) -> None:
    """Re-time the lights so that the ego's approach is red from t = 0 for ``seconds``, then green."""
    group = _mine(ep).group
    cycle = LightCycle(green=10.0, offset=0.0)
    red = cycle.period - cycle.green - signals.AMBER_S  # red lasts the other group's phase and both all-reds
    assert seconds < red
    # group 0 turns red at u = green + amber; group 1 half a period later
    start = cycle.green + signals.AMBER_S + group * cycle.period / 2
    ep.world.controls.cycle = LightCycle(green=10.0, offset=start % cycle.period)
    assert all(ep.world.controls.state(_mine(ep), t)[0] == "red" for t in np.arange(0, seconds, 0.1))


def _front_gap(ep: Episode, s: signals.Signal) -> float:
    return float((s.centre - (ep.ego.position + ep.ego.LENGTH / 2 * np.array([np.cos(ep.ego.heading), np.sin(ep.ego.heading)])))
                 @ s.forward)


def _lamp_colour(ep: Episode, img: np.ndarray, s: signals.Signal, lamp: str) -> np.ndarray:
    """Mean BGR of the 3 x 3 pixels around the centre of a lamp of the light head across the junction."""
    xy, z, facing = signals.light_heads(s)[1]
    dz = {"red": signals.LAMP_STEP, "green": -signals.LAMP_STEP}[lamp]
    g = ep.tile.to_global(xy + facing * signals.HEAD_SIZE[0] / 2)
    cal = ep.rig["CAM_FRONT"]
    cam = np.linalg.inv(ep.ego_pose(ep.tick)[2] @ cal.sensor_to_ego()) @ np.array([g[0], g[1], z + dz, 1.0])
    u, v = (cal.intrinsic @ cam[:3])[:2] / cam[2]
    assert cam[2] > 0 and 1 <= u < img.shape[1] - 1 and 1 <= v < img.shape[0] - 1
    return img[int(v) - 1 : int(v) + 2, int(u) - 1 : int(u) + 2].reshape(-1, 3).mean(axis=0)


class HoldSpeed(ExpertPolicy):
    """The expert's steering at a constant speed: a driver who ignores lights and signs."""

    def __init__(self, speed: float):
        self.speed = speed

    def act(self, ep):
        a = super().act(ep)
        return {"steering": a["steering"], "acceleration": 2.0 * (self.speed - ep.ego.speed)}


def _drive(ep: Episode, policy, until=None) -> None:
    policy.reset(ep)
    while not ep.done and not (until and until(ep)):
        ep.step(policy.act(ep))


def test_the_phases_of_crossing_roads_never_overlap_and_cycle_green_amber_red():
    cycle = LightCycle(green=7.5, offset=3.2)
    seen = []
    for t in np.arange(0.0, 2 * cycle.period, 0.05):
        a, b = cycle.state(0, t)[0], cycle.state(1, t)[0]
        assert a == "red" or b == "red"  # never both allowed at once
        seen.append(a)
    changes = [x for i, x in enumerate(seen) if i == 0 or x != seen[i - 1]]
    order = ["green", "yellow", "red"]
    assert all(order[(order.index(x) + 1) % 3] == y for x, y in zip(changes, changes[1:]))
    durations = {s: sum(x == s for x in seen) * 0.05 / 2 for s in order}
    assert durations["green"] == pytest.approx(7.5, abs=0.1) and durations["yellow"] == pytest.approx(signals.AMBER_S, abs=0.1)


def test_running_a_red_gives_one_red_light_and_its_penalty():
    ep = Episode(_route("lights"), render_size=TINY_IMAGE)
    _red_from_start(ep, 16.0)
    _drive(ep, HoldSpeed(8.0))
    rec = ep.record()
    assert len(rec["infractions"]["red_light"]) == 1, rec["infractions"]
    assert rec["infractions"]["red_light"][0].startswith(f"light {_mine(ep).id} run at red")
    assert "Traffic_Signs" in rec["abilities"] and not succeeded(rec)
    others = [k for k, v in rec["infractions"].items() if v and k not in ("red_light", "min_speed_infractions")]
    assert not others and rec["scores"]["score_penalty"] == pytest.approx(PENALTY["red_light"])


def test_the_expert_waits_at_red_goes_on_green_and_the_cameras_and_lidar_show_the_light():
    ep = Episode(_route("lights"), render_size=TINY_IMAGE)
    _red_from_start(ep, 16.0)
    mine = _mine(ep)
    _drive(ep, ExpertPolicy(), until=lambda e: e.ego.speed < 0.05 and 0 < _front_gap(e, mine) < signals.STOP_ZONE)
    assert ep.world.controls.state(mine, ep.t)[0] == "red" and not ep.done
    # the light head across the junction, seen by the tiny preset's CAM_FRONT: the lamp of the state is lit
    t_green = next(t for t in np.arange(ep.t, ep.t + 40, 0.5) if ep.world.controls.state(mine, t)[0] == "green")
    for time_s, lit, dark in ((ep.t, "red", "green"), (t_green, "green", "red")):
        img = ep.renderer.render("CAM_FRONT", ep.ego_pose(ep.tick)[2], ep.boxes(), time_s)[0].astype(float)
        colour = {name: _lamp_colour(ep, img, mine, name) for name in ("red", "green")}
        channel = {"red": 2, "green": 1}  # BGR
        assert colour[lit][channel[lit]] > 150 and colour[lit][channel[lit]] > colour[lit].sum() - colour[lit][channel[lit]], colour
        assert colour[dark].max() < 110, colour
    # the GIF's BEV draws the stop line in the light's state (RGB, below the 22 px caption)
    bev_at = video._to_px(mine.centre, ep.ego.position, ep.ego.heading).round().astype(int)
    pixel = video.frame(ep, None, "test", None)[22 + bev_at[1], bev_at[0]].astype(int)
    assert pixel[0] > 200 and pixel[1] < 90, pixel
    # the LiDAR sees the poles and heads
    boxes = [p.box(ep.tile.to_global) for p in signals.parts(ep.world.controls, ep.t)]
    _, counts = lidar.scan(ep.lidar_to_global(ep.tick), boxes, np.random.default_rng(0), lidar.ray_directions())
    assert counts.sum() > 20
    _drive(ep, ExpertPolicy())
    rec = ep.record()
    assert rec["status"] == "Completed" and not rec["infractions"]["red_light"] and succeeded(rec), rec["infractions"]


def test_rolling_through_a_stop_sign_is_one_stop_infraction_and_a_full_stop_none():
    rolled = Episode(_route("stop"), render_size=TINY_IMAGE)
    _drive(rolled, HoldSpeed(6.0))
    rec = rolled.record()
    assert len(rec["infractions"]["stop_infraction"]) == 1 and not rec["infractions"]["red_light"], rec["infractions"]
    assert rec["scores"]["score_penalty"] == pytest.approx(PENALTY["stop_infraction"])
    stopped = Episode(_route("stop"), render_size=TINY_IMAGE)
    mine = _mine(stopped)
    speeds_at_line = []
    policy = ExpertPolicy()
    policy.reset(stopped)
    while not stopped.done:
        stopped.step(policy.act(stopped))
        if 0 <= _front_gap(stopped, mine) <= signals.STOP_ZONE:
            speeds_at_line.append(stopped.ego.speed)
    rec = stopped.record()
    assert min(speeds_at_line) < signals.STOPPED and succeeded(rec), rec["infractions"]


def test_the_traffic_stops_at_red_and_at_stop_signs():
    """highway-env's traffic, watched by the closed loop's own sign criteria: no NPC runs a red or a stop sign,
    and some of them do stop for one (the ego stays parked at its start)."""
    for control in ("lights", "stop"):
        ep = Episode(Route("npc", "intersection", SEED_BASE + 9200, traffic=2.5, max_length=130.0, blocked_s=1e9,
                           control=control), render_size=TINY_IMAGE)
        controls, monitors, waited = ep.world.controls, {}, 0
        for _ in range(300):
            before = {id(v): v.position.copy() for v in ep.road.vehicles[1:]}
            ep.step({"acceleration": -min(7.0, ep.ego.speed / 0.1), "steering": 0.0})
            for v in ep.road.vehicles[1:]:
                if id(v) in before:
                    monitors.setdefault(id(v), TrafficRuleMonitor(controls)).update(ep.t, before[id(v)], v.position,
                                                                                  v.heading, v.speed, v.LENGTH)
                s = controls.by_lane.get(getattr(v, "lane_index", None))
                if s is not None and v.speed < signals.STOPPED and controls.state(s, ep.t)[0] in ("red", "stop"):
                    gap = s.s_line - v.lane.local_coordinates(v.position)[0] - v.LENGTH / 2
                    waited += 0 <= gap <= signals.STOP_ZONE
        assert not [m.red_light + m.stop_infraction for m in monitors.values() if m.red_light or m.stop_infraction]
        assert waited >= 3, control  # ticks of an NPC stopped within 4 m of its line at a red or a stop sign


def test_the_expert_succeeds_on_two_of_v3s_signal_routes():
    """A fixed sample (one with lights, one with stop signs); all 60 routes: ``echop drive --references expert``."""
    routes = [r for r in load_route_set("v3")[1] if r.route_id in ("intersection-lights-02", "intersection-stop-01")]
    assert len(routes) == 2
    for route in routes:
        rec, _, _ = run_route(ExpertPolicy(), route, DriveConfig(render_size=TINY_IMAGE))
        assert succeeded(rec) and "Traffic_Signs" in rec["abilities"], (route.route_id, rec["status"], rec["infractions"])


def test_v3_adds_signal_routes_and_the_older_sets_keep_their_digests(tmp_path):
    v2, v3 = load_route_set("v2")[1], load_route_set("v3")[1]
    assert DriveConfig().routes == "v3"
    assert digest(v2) == "ca603f3a842eaa80" and digest(load_route_set("v1")[1]) == "4e34da4b2c553211"
    new = [r for r in v3 if r not in v2]
    assert [r for r in v3 if r in v2] == v2 and len(v3) == 60
    assert sorted(r.control for r in new) == ["lights"] * 6 + ["stop"] * 6
    assert all(r.family == "intersection" and "Traffic_Signs" in r.abilities() for r in new)
    assert not any("Traffic_Signs" in r.abilities() for r in v2)
    assert [r.route_id for r in load_route_set("dev")[1]][:2] == ["intersection-00", "intersection-01"]
    with pytest.raises(RouteSetError, match="control 'lights'"):
        validate_route({"route_id": "a", "family": "highway", "seed": 1, "control": "lights"}, "here")
    with pytest.raises(RouteSetError, match="control 'roundabout'"):
        validate_route({"route_id": "a", "family": "intersection", "seed": 1, "control": "roundabout"}, "here")
    path = tmp_path / "r.json"
    path.write_text(json.dumps([{"route_id": "a", "family": "intersection", "seed": 5, "control": "stop"}]))
    assert load_route_set(str(path))[1][0].control == "stop"


def test_a_dataset_with_signals_records_them_in_the_map_the_record_and_the_infos(tmp_path):
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.nuscenes import NuScenes

    from echop.data.infos import load_infos
    from echop.data.prepare import prepare
    from echop.synth.generate import SynthConfig, generate

    root = tmp_path / "data"
    summary = generate(SynthConfig(out=str(root), scenes=2, keyframes=16, width=64, height=32, families=("intersection",),
                                   signals=1.0, workers=1))
    scenes = {s["name"]: s for s in summary["scenes"]}
    assert sorted(s["signals"]["control"] for s in scenes.values()) == ["lights", "stop"]
    assert sorted(s["variant"] for s in scenes.values()) == ["intersection-lights", "intersection-stop"]
    nusc = NuScenes(summary["version"], str(root), verbose=False)
    m = NuScenesMap(str(root), "singapore-onenorth")
    assert {r["stop_line_type"] for r in m.stop_line} == {"TRAFFIC_LIGHT", "STOP_SIGN"}
    lights = [r for r in m.stop_line if r["stop_line_type"] == "TRAFFIC_LIGHT"]
    assert len(lights) == 4 and all(len(r["traffic_light_tokens"]) == 2 for r in lights)
    assert len([r for r in m.stop_line if r["stop_line_type"] == "STOP_SIGN"]) == 2  # the minor road only
    assert all(len(m.extract_line(t["line_token"]).coords) == 2 for t in m.traffic_light)
    assert all(m.extract_polygon(r["polygon_token"]).area > 0.5 for r in m.stop_line)
    stop_tokens = {r["token"] for r in m.stop_line}
    lit = next(s for s in scenes.values() if s["signals"]["control"] == "lights")
    states = lit["signals"]["states"]
    assert set(states) == {s["token"] for s in nusc.sample if s["scene_token"] == nusc.field2token("scene", "name", lit["name"])[0]}
    assert all(set(v) <= stop_tokens and set(v.values()) <= {"green", "yellow", "red"} for v in states.values())
    paths = prepare(str(root), summary["version"], str(tmp_path / "infos_{split}.pkl"), log=lambda *_: None)
    infos = [i for split in ("train", "val") for i in load_infos(paths[split], str(root))[0]]
    drawn = [(i["token"], v) for i in infos if i["scene_name"] == lit["name"] for v in i["map_vectors"]
             if v["cls_name"] == "stop_line"]
    assert drawn and all(v["state"] == states[tok][v["token"]] for tok, v in drawn)
    # the BEV figure draws a stop line in its light's colour
    import io

    import cv2

    from echop.viz import SIGNAL_COLOURS, bev_figure

    info = next(i for i in infos if any(v["cls_name"] == "stop_line" for v in i["map_vectors"]))
    state = next(v["state"] for v in info["map_vectors"] if v["cls_name"] == "stop_line")
    rgb = np.array([int(SIGNAL_COLOURS[state][k : k + 2], 16) for k in (1, 3, 5)])

    def coloured(i):
        buf = io.BytesIO()
        bev_figure(i, np.cumsum(i["gt_ego_fut_trajs"], axis=0), buf)
        img = cv2.imdecode(np.frombuffer(buf.getvalue(), np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(int)
        return int((np.abs(img - rgb).sum(axis=-1) < 30).sum())

    without = {**info, "map_vectors": [v for v in info["map_vectors"] if v["cls_name"] != "stop_line"]}
    assert coloured(info) > 20 + coloured(without)

"""The world engine and its expert: routes, junction behaviour, commands."""

from __future__ import annotations

import numpy as np
import pytest

from echop.labels import vad_command
from echop.synth.roadgeom import RoadGeometry
from echop.synth.scenarios import FAMILIES, build_world
from echop.synth.simulate import simulate


@pytest.mark.parametrize("family", FAMILIES)
def test_expert_drives_without_crashing(family):
    for seed in (101, 102):
        world = build_world(family, seed)
        log = simulate(world, seed, 12.0)
        assert not log.ego_crashed, (family, seed)
        assert log.offroad_steps == 0, (family, seed)
        assert log.route_progress > 30.0, (family, seed)
        assert (log.ego_speed >= 0).all() and log.ego_speed.max() < 32.0


def test_intersection_routes_turn_the_right_way():
    """Destination o1 is a left turn, o3 a right turn (world frame: heading change < 0 is a left turn)."""
    seen = {}
    for seed in range(40):
        world = build_world("intersection", seed)
        dest = world.route[-1][1]
        if dest in seen:
            continue
        log = simulate(world, seed, 20.0)
        seen[dest] = log.ego_heading[-1] - log.ego_heading[0]
        if len(seen) == 3:
            break
    assert seen["o1"] < -1.2 and seen["o3"] > 1.2 and abs(seen["o2"]) < 0.2


def test_roundabout_gaps_are_bridged():
    """highway-env's ring and exit lanes do not meet; connectors close the 5-8 m gaps."""
    geom = RoadGeometry(build_world("roundabout", 0).road.network)
    connectors = [g for g in geom.lanes.values() if g.is_connector]
    assert len(connectors) >= 8
    area = geom.drivable_area()
    for c in connectors:
        assert 4.0 < c.length < 12.0
        assert area.buffer(1e-6).contains(__import__("shapely").geometry.LineString(c.center))


def test_vad_command_rule():
    assert vad_command(np.array([2.0, 10.0])) == 0  # right (x >= 2 m)
    assert vad_command(np.array([-2.0, 10.0])) == 1  # left (x <= -2 m)
    assert vad_command(np.array([1.99, 10.0])) == 2 and vad_command(np.array([-1.99, 3.0])) == 2


@pytest.mark.parametrize("family", FAMILIES)
def test_traffic_multiplier_makes_denser_traffic_and_one_keeps_the_default(family):
    """--traffic scales each family's vehicle counts (2.5x: more vehicles at the start, where free-space checks
    allow, and clearly more after 8 s of spawning); 1.0 draws exactly the default world."""
    counts = {}
    for traffic in (1.0, 2.5):
        n0 = n8 = 0
        for seed in (11, 12, 13):
            world = build_world(family, seed, traffic)
            n0 += len(world.road.vehicles)
            log = simulate(world, seed, 8.0)
            n8 += len(world.road.vehicles)
            assert not log.ego_crashed or traffic > 1  # dense scenes may crash: the generator re-simulates those
        counts[traffic] = (n0, n8)
    assert counts[2.5][0] > counts[1.0][0] and counts[2.5][1] > 1.5 * counts[1.0][1], counts
    default = build_world(family, 11)
    assert [tuple(v.position) for v in default.road.vehicles] == [tuple(v.position) for v in build_world(family, 11, 1.0).road.vehicles]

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

"""Scenario families on highway-env road networks: road, traffic, the ego's start and its route.

Each family has a fixed road geometry per *variant* (e.g. the number of highway lanes), so that many
scenes share one map, as in real nuScenes; traffic density, speeds, vehicle types and the ego's route
vary with the seed. The ego is a plain kinematic ``Vehicle`` driven by ``expert.Expert`` directly
(``road.act(); road.step(dt)``), never through ``env.step``: highway-env's action, observation and reward
layers are bypassed, so the reward functions that crash on continuous actions (merge, roundabout;
spec closed_loop.md section 2.3) are never called.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.road.lane import LineType, SineLane, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle

from .expert import EgoVehicle
from .frames import EGO_LENGTH, EGO_WIDTH
from .signals import CONTROLS, junction_signals, make_controls

FAMILIES = ("intersection", "roundabout", "highway", "merge")
LOCATIONS = {  # one nuScenes location per family, so each location's map holds one family's variants
    "intersection": "singapore-onenorth",
    "roundabout": "singapore-queenstown",
    "highway": "boston-seaport",
    "merge": "singapore-hollandvillage",
}
HIGHWAY_VARIANTS = (3, 4)  # lanes
HIGHWAY_LENGTH = 1400.0  # [m]
JUNCTION_MAX_LENGTH = 7.5  # [m] longest NPC at the intersection and the roundabout
MERGE_ENDS = (150.0, 80.0, 80.0, 700.0)  # before, converging, merge, after [m]

# nuScenes category -> (probability, length, width, height sampler ranges [m])
CATEGORIES = {
    "vehicle.car": (0.76, (4.0, 5.0), (1.75, 2.0), (1.45, 1.75)),
    "vehicle.truck": (0.11, (6.5, 9.5), (2.3, 2.6), (2.8, 3.6)),
    "vehicle.bus.rigid": (0.05, (10.5, 12.0), (2.5, 2.7), (3.0, 3.4)),
    "vehicle.construction": (0.02, (5.5, 7.0), (2.4, 2.7), (2.8, 3.2)),
    "vehicle.motorcycle": (0.06, (1.9, 2.3), (0.7, 0.9), (1.3, 1.6)),
}


@dataclass
class World:
    """A ready-to-simulate scenario. Positions are in the highway-env ``world`` frame."""

    family: str
    variant: str  # map tile name, e.g. "highway-3"
    road: Road
    ego: Vehicle
    route: list[tuple]  # highway-env lane indices from the ego's start to its goal
    goal_distance: float  # [m] of route progress that counts as "route completed"
    desired_speed: float  # [m/s]
    lane_changes: bool  # whether the expert may change lanes (highway overtaking, merging)
    ped_crossings: list[np.ndarray] = field(default_factory=list)
    junction_edges: set = field(default_factory=set)  # (from, to) of lanes inside the junction
    maintain: callable = None  # maintain(t): spawn / remove traffic once per simulated second

    @property
    def controls(self):
        """The junction's ``signals.TrafficControls`` (None: highway-env's priority rules)."""
        return getattr(self.road, "traffic_controls", None)


def category_and_size(rng: np.random.Generator) -> tuple[str, tuple[float, float, float]]:
    names = list(CATEGORIES)
    probs = np.array([CATEGORIES[n][0] for n in names])
    name = names[int(rng.choice(len(names), p=probs / probs.sum()))]
    _, L, W, H = CATEGORIES[name]
    return name, (float(rng.uniform(*L)), float(rng.uniform(*W)), float(rng.uniform(*H)))


def dress(vehicle: Vehicle, rng: np.random.Generator, max_length: float = 13.0) -> None:
    """Give a new NPC its nuScenes category, size and paint (once). Junction families pass a
    ``max_length``: highway-env's 9 m turn radii are too tight for buses and long trucks."""
    if hasattr(vehicle, "category"):
        return
    vehicle.category, (L, W, H) = category_and_size(rng)
    while L > max_length:
        vehicle.category, (L, W, H) = category_and_size(rng)
    vehicle.LENGTH, vehicle.WIDTH, vehicle.height = L, W, H
    vehicle.paint = tuple(int(c) for c in rng.integers(20, 235, size=3))


def _free(road: Road, position: np.ndarray, radius: float) -> bool:
    return all(np.linalg.norm(v.position - position) > radius for v in road.vehicles)


def _make_ego(road: Road, lane_index: tuple, s: float, speed: float) -> Vehicle:
    lane = road.network.get_lane(lane_index)
    ego = EgoVehicle(road, lane.position(s, 0.0), lane.heading_at(s), speed)
    ego.LENGTH, ego.WIDTH = EGO_LENGTH, EGO_WIDTH
    ego.category = "ego"
    road.vehicles.insert(0, ego)
    for v in list(road.vehicles[1:]):  # no NPC spawned on top of or right behind the ego
        if np.linalg.norm(v.position - ego.position) < 25:
            road.vehicles.remove(v)
    return ego


def _idm(road: Road, lane_index: tuple, s: float, speed: float, destination: str | None, rng,
         max_length: float = 13.0, lane_changes: bool = True) -> IDMVehicle:
    v = IDMVehicle.make_on_lane(road, lane_index, longitudinal=s, speed=speed)
    v.enable_lane_change = lane_changes
    v.target_speed = speed
    if destination is not None:
        v.plan_route_to(destination)
    v.randomize_behavior()
    dress(v, rng, max_length)
    return v


# ---------------------------------------------------------------------------------------------- families
def intersection(rng: np.random.Generator, traffic: float = 1.0) -> World:
    """Four-way junction (highway-env's intersection road). The ego comes from the south, turns left,
    right or goes straight, and yields to the prioritised east-west traffic."""
    host = SimpleNamespace(np_random=rng, config={"show_trajectories": False,
                                                  "neighbour_vehicles_connected_lanes": True,
                                                  "other_vehicles_type": "highway_env.vehicle.behavior.IDMVehicle"})
    IntersectionEnv._make_road(host)
    road = host.road
    spawn_p = float(rng.uniform(0.35, 0.8))
    spawns = max(1, math.ceil(traffic))  # spawn attempts per second, each with probability spawn_p * traffic / spawns
    for s in np.linspace(0, 80, round(int(rng.integers(4, 12)) * traffic)):
        IntersectionEnv._spawn_vehicle(host, s)
    destination = rng.choice(["o1", "o2", "o3"], p=[0.45, 0.17, 0.38])  # left, straight, right
    ego = _make_ego(road, ("o0", "ir0", 0), float(rng.uniform(15, 45)), float(rng.uniform(5, 8.5)))
    host.controlled_vehicles = [ego]
    route = road.network.shortest_path("o0", destination)
    lanes = [(a, b, 0) for a, b in zip(route[:-1], route[1:])]
    for v in road.vehicles[1:]:
        dress(v, rng, JUNCTION_MAX_LENGTH)

    def maintain(t: float) -> None:
        IntersectionEnv._clear_vehicles(host)
        for _ in range(spawns):
            IntersectionEnv._spawn_vehicle(host, spawn_probability=min(1.0, spawn_p * traffic / spawns))
        for v in road.vehicles:
            dress(v, rng, JUNCTION_MAX_LENGTH)

    w, r = 4.0, 11.0  # lane width, distance of the junction box edge from the centre
    crossings = []
    for corner in range(4):  # a zebra crossing across both lanes of every arm, just outside the box
        a = np.radians(90 * corner)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        crossings.append((R @ np.array([[-w, r + 1.0], [w, r + 1.0], [w, r + 4.0], [-w, r + 4.0]]).T).T)
    ego_s = road.network.get_lane(("o0", "ir0", 0)).local_coordinates(ego.position)[0]
    goal = (100.0 - ego_s) + road.network.get_lane(lanes[1]).length + 25.0
    return World("intersection", "intersection", road, ego, lanes, goal, float(rng.uniform(8.0, 10.0)), False,
                 crossings, junction_edges("intersection", road.network), maintain)


ROUNDABOUT_EXITS = {"exr": "right", "nxr": "straight", "wxr": "left", "sxr": "u-turn"}
ROUNDABOUT_ENTRIES = (("ser", "ses"), ("eer", "ees"), ("ner", "nes"), ("wer", "wes"))


def roundabout(rng: np.random.Generator, traffic: float = 1.0) -> World:
    """Two-lane roundabout (highway-env's). The ego enters from the south and takes one of the exits."""
    host = SimpleNamespace(np_random=rng, config={"show_trajectories": False,
                                                  "neighbour_vehicles_connected_lanes": True})
    RoundaboutEnv._make_road(host)
    road = host.road
    exit_node = str(rng.choice(list(ROUNDABOUT_EXITS), p=[0.32, 0.2, 0.38, 0.1]))
    npc_speed = (float(rng.uniform(6.5, 8.0)), float(rng.uniform(8.5, 11.0)))
    exits = list(ROUNDABOUT_EXITS)
    ring = [("se", "ex"), ("ex", "ee"), ("ee", "nx"), ("nx", "ne"), ("ne", "wx"), ("wx", "we"), ("we", "sx"), ("sx", "se")]
    for _ in range(round(int(rng.integers(2, 7)) * traffic)):  # circulating traffic
        edge = ring[int(rng.integers(len(ring)))]
        lane = (edge[0], edge[1], 1)  # outer lane: highway-env's inner-lane exits cut across it
        s = float(rng.uniform(0, road.network.get_lane(lane).length))
        if _free(road, road.network.get_lane(lane).position(s, 0), 12):
            road.vehicles.append(_idm(road, lane, s, float(rng.uniform(*npc_speed)), str(rng.choice(exits)), rng, JUNCTION_MAX_LENGTH, lane_changes=False))
    start_s = float(rng.uniform(80, 110)) if exit_node in ("exr", "nxr") else float(rng.uniform(100, 122))
    ego = _make_ego(road, ("ser", "ses", 0), start_s, float(rng.uniform(5, 8)))
    route = road.network.shortest_path("ser", exit_node)
    # Circulate on the outer ring lane (id 1): entering and leaving then crosses no other lane.
    lanes = [(a, b, len(road.network.graph[a][b]) - 1) for a, b in zip(route[:-1], route[1:])]
    spawn_p = float(rng.uniform(0.3, 0.7))

    def maintain(t: float) -> None:
        road.vehicles[:] = [v for v in road.vehicles if v is ego or not _left_map(v)]
        for entry in ROUNDABOUT_ENTRIES:
            if rng.uniform() < min(1.0, spawn_p / 2 * traffic):
                lane = (entry[0], entry[1], 0)
                s = float(rng.uniform(0, 30))
                if _free(road, road.network.get_lane(lane).position(s, 0), 18):
                    road.vehicles.append(_idm(road, lane, s, float(rng.uniform(*npc_speed)),
                                              str(rng.choice(exits)), rng, JUNCTION_MAX_LENGTH, lane_changes=False))

    lengths = [road.network.get_lane(l).length for l in lanes]
    goal = lengths[0] - start_s + sum(lengths[1:-1])  # through the ring and out of the exit
    return World("roundabout", "roundabout", road, ego, lanes, goal, float(rng.uniform(8.0, 10.0)), False,
                 [], junction_edges("roundabout", road.network), maintain)


def _left_map(v: Vehicle) -> bool:
    """An NPC that reached the far end of its last lane (or has no lane any more)."""
    if v.lane is None:
        return True
    s = v.lane.local_coordinates(v.position)[0]
    last = not v.road.network.graph.get(v.lane_index[1])
    return last and s > v.lane.length - 8.0


def highway_road(lanes: int) -> RoadNetwork:
    return RoadNetwork.straight_road_network(lanes, length=HIGHWAY_LENGTH, speed_limit=30.0)


def highway(rng: np.random.Generator, traffic: float = 1.0) -> World:
    """Multi-lane motorway: the ego drives faster than the traffic, overtakes on the left and keeps right."""
    lanes = int(rng.choice(HIGHWAY_VARIANTS))
    road = Road(network=highway_road(lanes), np_random=rng, record_history=False)
    density = float(rng.uniform(0.5, 1.3)) * traffic
    base = float(rng.uniform(19.0, 25.0))
    ego_s = float(rng.uniform(150, 250))
    for lane_id in range(lanes):  # traffic from just behind the ego to where it can reach in 20 s
        s = ego_s - float(rng.uniform(40, 80))
        while s < ego_s + 380:
            speed = base + 1.2 * ((lanes - 1) / 2 - lane_id) + float(rng.uniform(-1.5, 1.5))
            road.vehicles.append(_idm(road, ("0", "1", lane_id), s, speed, None, rng))
            s += (12.0 + speed) / density * float(rng.uniform(0.7, 2.2))
    ego_lane = int(rng.integers(1, lanes))  # not the fast lane, so that both overtaking and keeping right happen
    ego = _make_ego(road, ("0", "1", ego_lane), ego_s, float(rng.uniform(19, 24)))

    def maintain(t: float) -> None:
        road.vehicles[:] = [v for v in road.vehicles
                            if v is ego or not (_left_map(v) or v.position[0] < ego.position[0] - 150)]

    return World("highway", f"highway-{lanes}", road, ego, [("0", "1", ego_lane)], 420.0,
                 float(rng.uniform(27.0, 31.0)), True, [], set(), maintain)


def merge_road() -> tuple[RoadNetwork, np.ndarray]:
    """highway-env's merge layout (2-lane main road, on-ramp, acceleration lane) with a longer exit
    section, so that a 20 s scene stays on the map. Returns the network and the merge lane's end."""
    before, converging, merge, after = MERGE_ENDS
    net = RoadNetwork()
    c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    y = [0.0, StraightLane.DEFAULT_WIDTH]
    line_type = [[c, s], [n, c]]
    line_type_merge = [[c, s], [n, s]]
    x1, x2, x3 = before + converging, before + converging + merge, before + converging + merge + after
    for i in range(2):
        net.add_lane("a", "b", StraightLane([0, y[i]], [x1, y[i]], line_types=line_type[i], speed_limit=30))
        net.add_lane("b", "c", StraightLane([x1, y[i]], [x2, y[i]], line_types=line_type_merge[i], speed_limit=30))
        net.add_lane("c", "d", StraightLane([x2, y[i]], [x3, y[i]], line_types=line_type[i], speed_limit=30))
    amplitude = 3.25
    ljk = StraightLane([0, 6.5 + 4 + 4], [before, 6.5 + 4 + 4], line_types=[c, c], forbidden=True, speed_limit=25)
    lkb = SineLane(ljk.position(before, -amplitude), ljk.position(before + converging, -amplitude), amplitude,
                   2 * np.pi / (2 * converging), np.pi / 2, line_types=[c, c], forbidden=True, speed_limit=25)
    lbc = StraightLane(lkb.position(converging, 0), lkb.position(converging, 0) + [merge, 0], line_types=[n, c],
                       forbidden=True, speed_limit=30)
    net.add_lane("j", "k", ljk)
    net.add_lane("k", "b", lkb)
    net.add_lane("b", "c", lbc)
    return net, lbc.position(merge, 0)


def merge(rng: np.random.Generator, traffic: float = 1.0) -> World:
    """On-ramp merge: the ego accelerates on the ramp and merges into a gap of the main-road traffic."""
    net, merge_end = merge_road()
    road = Road(network=net, np_random=rng, record_history=False)
    road.objects.append(Obstacle(road, merge_end))
    density = float(rng.uniform(0.5, 1.3)) * traffic
    base = float(rng.uniform(18.0, 24.0))
    for lane_id in range(2):
        s = float(rng.uniform(0, 20))
        while s < 700:
            speed = base + (1.5 if lane_id == 0 else 0.0) + float(rng.uniform(-1.5, 1.5))
            edge = ("a", "b") if s < 230 else ("c", "d") if s >= 310 else ("b", "c")
            offset = {"a": 0.0, "b": 230.0, "c": 310.0}[edge[0]]
            road.vehicles.append(_idm(road, (*edge, lane_id), s - offset, speed, "d", rng))
            s += (12.0 + speed) / density * float(rng.uniform(0.7, 2.0))
    ego = _make_ego(road, ("j", "k", 0), float(rng.uniform(40, 100)), float(rng.uniform(14, 19)))
    route = [("j", "k", 0), ("k", "b", 0), ("b", "c", 2), ("c", "d", 1)]

    def maintain(t: float) -> None:
        road.vehicles[:] = [v for v in road.vehicles if v is ego or not _left_map(v)]

    goal = 150 - ego.lane.local_coordinates(ego.position)[0] + 80 + 80 + 120.0
    return World("merge", "merge", road, ego, route, goal, float(rng.uniform(24.0, 29.0)), True, [], set(), maintain)


BUILDERS = {"intersection": intersection, "roundabout": roundabout, "highway": highway, "merge": merge}


def variant_networks() -> dict[str, tuple[str, RoadNetwork, list[np.ndarray], list]]:
    """Every map tile: variant -> (family, road network, ped crossings, ``signals.Signal`` list), built
    without traffic. The signalised and the stop-sign junction are tiles of their own, after the others,
    so that the older tiles keep their places."""
    rng = np.random.default_rng(0)
    out = {}
    for family in ("intersection", "roundabout"):
        world = BUILDERS[family](rng)
        out[world.variant] = (family, world.road.network, world.ped_crossings, [])
    for lanes in HIGHWAY_VARIANTS:
        out[f"highway-{lanes}"] = ("highway", highway_road(lanes), [], [])
    out["merge"] = ("merge", merge_road()[0], [], [])
    _, network, crossings, _ = out["intersection"]
    for control in CONTROLS[1:]:
        out[junction_variant(control)] = ("intersection", network, crossings, junction_signals(network, control))
    return out


def junction_variant(control: str) -> str:
    """The map tile of an intersection with ``control``."""
    return "intersection" if control == "priority" else f"intersection-{control}"


RING_NODES = {"se", "ex", "ee", "nx", "ne", "wx", "we", "sx"}


def junction_edges(family: str, network: RoadNetwork) -> set[tuple[str, str]]:
    """(from, to) of the lanes inside a junction: the intersection box and the roundabout ring."""
    edges = {(a, b) for a, tos in network.graph.items() for b in tos}
    if family == "intersection":
        return {(a, b) for a, b in edges if a.startswith("ir")}
    if family == "roundabout":
        return {(a, b) for a, b in edges if a in RING_NODES and b in RING_NODES}
    return set()


def build_world(family: str, seed: int, traffic: float = 1.0, control: str = "priority") -> World:
    """``traffic`` scales the family's traffic density (vehicle counts, spawn rates); 1 is the default mix.
    ``control`` (intersections only) adds traffic lights or stop signs (``signals``); their timing comes
    from a random stream of its own, so the road, the traffic and the route are those of ``priority``."""
    if family not in BUILDERS:
        raise ValueError(f"unknown scenario family {family!r}; choose from {', '.join(FAMILIES)}")
    if control not in CONTROLS or (control != "priority" and family != "intersection"):
        raise ValueError(f"junction control {control!r} needs the intersection family and one of {', '.join(CONTROLS)}")
    world = BUILDERS[family](np.random.default_rng(seed), traffic)
    if control != "priority":
        world.road.traffic_controls = make_controls(world.road.network, control, np.random.default_rng([seed, 17]))
        world.variant = junction_variant(control)
    return world


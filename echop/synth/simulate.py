"""Simulate one scene: the expert drives the ego through highway-env traffic; every state is logged.

Physics and control run at ``SIM_HZ`` (world frame). Crash handling (spec closed_loop.md section 2.6):
a crashed highway-env vehicle is frozen forever (zero steer, braking to a stop), so

* an ego crash ends the simulation and is reported (``SceneLog.ego_crashed``); the generator then
  rejects the attempt and re-simulates the scene with the next sub-seed, so no dataset contains one;
* crashed NPCs stay, as real wrecks would, for ``WRECK_TIME`` seconds and are then removed, so
  that a frozen wreck does not block a junction for the rest of the scene.

Recovery data (``Disturbance``): for a while the expert tracks a reference moved sideways off its path, so
the ego drifts off the lane centre; released, it drives back with its own controller. Logged as they
happen, these scenes show what to do when off the lane, which the expert's centred driving never shows
(ChauffeurNet's perturbations). What the ego does while disturbed is no label: the writer records each
disturbance and ``echop prepare`` masks the future steps it reaches (``infos.ego_future``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import Polygon
from shapely.prepared import prep

from .expert import Expert
from .signals import TrafficControls, regulate
from .roadgeom import RoadGeometry
from .scenarios import World

SIM_HZ = 10
WRECK_TIME = 1.5  # [s]


@dataclass
class AgentTrack:
    """One NPC's logged states at steps ``first_step .. first_step + len(pos) - 1`` (world frame)."""

    track_id: int
    category: str
    size: tuple[float, float, float]  # length, width, height [m]
    paint: tuple[int, int, int]
    first_step: int
    pos: list = field(default_factory=list)  # [2] per step
    heading: list = field(default_factory=list)
    speed: list = field(default_factory=list)


@dataclass
class SceneLog:
    """Everything the sensors and writers need about one simulated scene (world frame, ``dt = 1/SIM_HZ``)."""

    family: str
    variant: str
    seed: int
    dt: float
    ego_pos: np.ndarray  # [T, 2] box centre
    ego_heading: np.ndarray  # [T]
    ego_speed: np.ndarray  # [T]
    ego_accel: np.ndarray  # [T]
    ego_steer: np.ndarray  # [T] front-wheel angle [rad], > 0 turns right
    agents: dict[int, AgentTrack]
    route_progress: float  # [m] driven along the route
    goal_distance: float  # [m]
    ego_crashed: bool
    offroad_steps: int  # steps with > 5 % of the ego footprint off the drivable area
    geometry: RoadGeometry
    disturbances: tuple[Disturbance, ...] = ()
    # DAgger (``echop.closed_loop.dagger``): keyframe index -> [6, 3] the privileged expert's own drive from that
    # keyframe's state, box centre (world) and heading at +0.5 ... +3 s; the label in place of the logged future
    expert_futures: dict[int, np.ndarray] = field(default_factory=dict)
    controls: TrafficControls | None = None  # the junction's lights or stop signs (``signals``)

    @property
    def num_steps(self) -> int:
        return len(self.ego_pos)

    @property
    def route_completion(self) -> float:
        return float(min(1.0, self.route_progress / self.goal_distance))

    def ego_at(self, t: float) -> tuple[np.ndarray, float, float]:
        """Interpolated ego centre [2], heading and speed at time ``t`` [s]."""
        i, u = self._bracket(t)
        j = min(i + 1, self.num_steps - 1)
        return (_lerp(self.ego_pos[i], self.ego_pos[j], u), _lerp_angle(self.ego_heading[i], self.ego_heading[j], u),
                float(_lerp(self.ego_speed[i], self.ego_speed[j], u)))

    def agents_at(self, t: float) -> list[tuple[AgentTrack, np.ndarray, float, float]]:
        """(track, centre [2], heading, speed) of every NPC that exists at both bracketing steps."""
        i, u = self._bracket(t)
        out = []
        for a in self.agents.values():
            k = i - a.first_step
            if 0 <= k and k + 1 < len(a.pos):
                out.append((a, _lerp(np.asarray(a.pos[k]), np.asarray(a.pos[k + 1]), u),
                            _lerp_angle(a.heading[k], a.heading[k + 1], u), _lerp(a.speed[k], a.speed[k + 1], u)))
        return out

    def _bracket(self, t: float) -> tuple[int, float]:
        x = t / self.dt
        i = int(np.clip(np.floor(x), 0, self.num_steps - 1))
        return i, float(np.clip(x - i, 0.0, 1.0))


@dataclass(frozen=True)
class Disturbance:
    """The expert's lateral reference moved by ``offset`` [m] (sign: the path frame's lateral axis) from
    ``start`` to ``end`` [s, simulation time]."""

    start: float
    end: float
    offset: float


def disturbance_schedule(rng: np.random.Generator, duration: float, every: float) -> list[Disturbance]:
    """Disturbances of 1.5-2.5 s, offsets of 0.8-1.5 m either way, starting about ``every`` seconds apart (0: none)."""
    out: list[Disturbance] = []
    if every <= 0:
        return out
    t = rng.uniform(0.25, 1.0) * every
    while t < duration:
        length = float(rng.uniform(1.5, 2.5))
        offset = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.8, 1.5))
        out.append(Disturbance(float(t), float(t) + length, offset))
        t += length + rng.uniform(0.75, 1.25) * every
    return out


class AgentRecorder:
    """Logs every NPC's state step by step into ``agents`` (track id -> ``AgentTrack``)."""

    def __init__(self):
        self.agents: dict[int, AgentTrack] = {}
        self.ids: dict[int, int] = {}

    def record(self, road, ego, step: int) -> None:
        for v in road.vehicles:
            if v is ego:
                continue
            tid = self.ids.setdefault(id(v), len(self.ids))
            tr = self.agents.get(tid)
            if tr is None or tr.first_step + len(tr.pos) != step:  # new, or re-appearing object id
                if tr is not None:
                    tid = self.ids[id(v)] = len(self.ids) + 1000000
                tr = self.agents[tid] = AgentTrack(tid, v.category, (v.LENGTH, v.WIDTH, v.height), v.paint, step)
            tr.pos.append(v.position.copy()), tr.heading.append(float(v.heading)), tr.speed.append(float(v.speed))


def _lerp(a, b, u):
    return a + (b - a) * u


def _lerp_angle(a: float, b: float, u: float) -> float:
    d = (b - a + np.pi) % (2 * np.pi) - np.pi
    return float(a + d * u)


def remove_wrecks(road, wreck_since: dict[int, float], t: float) -> None:
    """Remove NPCs that have been crashed (frozen) for more than WRECK_TIME."""
    for v in list(road.vehicles[1:]):
        if v.crashed:
            since = wreck_since.setdefault(id(v), t)
            if t - since > WRECK_TIME:
                road.vehicles.remove(v)


def observe_yaw_rates(road, dt: float) -> None:
    """Each vehicle's observed turn rate, for the expert's constant-turn-rate prediction."""
    for v in road.vehicles:
        v.yaw_rate = (v.heading - getattr(v, "_last_heading", v.heading)) / dt
        v._last_heading = v.heading


def clamp_speeds(road) -> None:
    """highway-env's kinematics let IDM braking drive speeds negative (reversing): clamp at 0."""
    for v in road.vehicles:
        v.speed = max(v.speed, 0.0)


def off_road(ego, drivable, drivable_area) -> bool:
    """More than 5 % of the ego's footprint off the drivable area (``drivable`` is the area, prepared)."""
    footprint = Polygon(ego.polygon()[:4])
    return not drivable.contains(footprint) and footprint.difference(drivable_area).area > 0.05 * footprint.area


def simulate(world: World, seed: int, duration: float, disturbances: tuple[Disturbance, ...] = ()) -> SceneLog:
    """Run ``duration`` seconds of ``world`` with the expert, disturbed as listed; stops early if the ego crashes."""
    geometry = RoadGeometry(world.road.network, world.ped_crossings, world.junction_edges)
    drivable_area = geometry.drivable_area(margin=0.05)
    drivable = prep(drivable_area)
    road, ego = world.road, world.ego
    expert = Expert(ego, geometry, world.route, world.desired_speed, world.lane_changes)
    dt = 1.0 / SIM_HZ
    n_steps = int(round(duration * SIM_HZ)) + 1
    recorder = AgentRecorder()
    wreck_since: dict[int, float] = {}
    ego_log = {k: [] for k in ("pos", "heading", "speed", "accel", "steer")}
    progress, offroad, crashed = 0.0, 0, False
    last_pos = ego.position.copy()
    for step in range(n_steps):
        t = step * dt
        if step % SIM_HZ == 0 and world.maintain is not None:
            world.maintain(t)
        remove_wrecks(road, wreck_since, t)
        recorder.record(road, ego, step)  # the state at time t
        observe_yaw_rates(road, dt)
        road.act()
        regulate(road, t, ego)
        expert.offset = sum(d.offset for d in disturbances if d.start <= t < d.end)
        action = expert.act(t)
        ego.act(action)
        ego_log["pos"].append(ego.position.copy()), ego_log["heading"].append(float(ego.heading))
        ego_log["speed"].append(float(ego.speed)), ego_log["accel"].append(action["acceleration"])
        ego_log["steer"].append(action["steering"])
        if step == n_steps - 1:
            break
        road.step(dt)
        clamp_speeds(road)
        _, r, _ = expert.path.project(ego.position)
        if abs(r) < 3.0 or expert.lc_start is not None:
            progress += float(np.linalg.norm(ego.position - last_pos))
        last_pos = ego.position.copy()
        offroad += off_road(ego, drivable, drivable_area)
        if ego.crashed:
            crashed = True
            break
    return SceneLog(world.family, world.variant, seed, dt, np.array(ego_log["pos"]), np.unwrap(ego_log["heading"]),
                    np.array(ego_log["speed"]), np.array(ego_log["accel"]), np.array(ego_log["steer"]), recorder.agents,
                    progress, world.goal_distance, crashed, offroad, geometry, tuple(disturbances),
                    controls=world.controls)

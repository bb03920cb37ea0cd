"""One closed-loop route on the synthetic world's simulator (highway-env, driven directly at ``SIM_HZ``).

``Episode`` builds the route's world exactly as ``echop synth`` builds a scene (same scenario builders, road
geometry, traffic, renderer and camera rig), then steps it with a policy in the loop: every tick the policy
returns the ego's (acceleration, front-wheel angle); NPCs are highway-env's IDM/MOBIL vehicles and react to
the ego. Bench2Drive's criteria run every tick (``metrics``): route completion, collisions (logged, the ego
continues, as in CARLA), driving outside the drivable area, deviation, blocking and the time limit.

Frames: ``world`` is highway-env's (x right, y down, heading clockwise, the same handedness as CARLA), the
``global`` and ``lidar`` frames are the dataset's (``echop.synth.frames``).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from shapely.geometry import Point, Polygon
from shapely.prepared import prep

from ..synth.expert import route_path
from ..synth.frames import LIDAR_CHANNEL, Tile, ego_pose_from_center, make_rig, pose_matrix
from ..synth.render import BoxState, CameraRenderer, make_style
from ..synth.roadgeom import RoadGeometry
from ..synth.scenarios import build_world
from ..synth.signals import regulate
from ..synth.simulate import SIM_HZ, clamp_speeds, observe_yaw_rates, remove_wrecks
from .metrics import CollisionLog, RouteCompletion, TrafficRuleMonitor, comfort, efficiency_checkpoints, route_scores
from .route import RoutePlanner, downsample, junction_options
from .routes import Route

HARD_BRAKE = 6.0  # [m/s^2] the scripted lead vehicle's deceleration to a stop
HARD_BRAKE_HOLD = 4.0  # [s] it stays stopped this long, then drives on (Bench2Drive's HardBreakRoute)
TICK = 1.0 / SIM_HZ


@functools.lru_cache(maxsize=1)
def _placement():
    from ..synth.mapexport import layout

    return layout()[0]


class RouteBuildError(RuntimeError):
    """A route whose world cannot be built (names the route)."""


class Episode:
    """A route's world, its ego and the criteria; ``step(action)`` advances one tick."""

    def __init__(self, route: Route, render_size: tuple[int, int] = (640, 360), lateral_offset: float = 0.0):
        """``lateral_offset`` [m]: the ego starts this far to the left (> 0) of where the route puts it, its
        heading unchanged (``benchmarks/recovery_test.py``)."""
        self.route = route
        try:
            self.world = world = build_world(route.family, route.seed, route.traffic, route.control)
        except Exception as e:  # noqa: BLE001 - any failure of the scenario builder is this route's
            raise RouteBuildError(f"route {route.route_id} ({route.family}, seed {route.seed}) failed to build: {e}") from e
        self.road, self.ego = world.road, world.ego
        h = self.ego.heading  # world frame: highway-env's y points right of x, so the left normal is (sin, -cos)
        self.ego.position = self.ego.position + lateral_offset * np.array([math.sin(h), -math.cos(h)])
        self.geometry = RoadGeometry(world.road.network, world.ped_crossings, world.junction_edges)
        self.path = route_path(self.geometry, world.route)  # the expert's 1 m centre line of the route
        self.ego.path = self.path  # NPCs predict the ego along it (RegulatedRoad)
        s0 = self.path.project(self.ego.position)[0]
        self.length = float(min(route.max_length, world.goal_distance, self.path.length - s0 - 1.0))
        if self.length < 10.0:
            raise RouteBuildError(f"route {route.route_id}: only {self.length:.1f} m of route ahead of the ego")
        sel = (self.path.s >= s0) & (self.path.s <= s0 + self.length)
        self.s0 = s0
        self.dense = self.path.points[sel]  # [K, 2] world, 1 m apart
        options = junction_options(self.path.heading[sel], self.path.junction[sel])
        keep = downsample(self.dense, options)
        self.sparse = [(self.dense[i], options[i]) for i in keep]
        self.route_planner = RoutePlanner(self.sparse)
        turns = {o for o in options if o in (1, 2)}
        self.turn = "left" if 1 in turns else "right" if 2 in turns else None
        placed = _placement()[world.variant]
        self.tile, self.location = placed.tile, placed.location
        rng = np.random.default_rng([route.seed, 7])
        self.rig = make_rig(*render_size, rng, jitter_deg=0.4, jitter_m=0.01)
        self.renderer = CameraRenderer(self.geometry, self.tile.to_global, self.rig, make_style(rng), world.controls)
        self.drivable_area = self.geometry.drivable_area(margin=0.05)
        self.drivable = prep(self.drivable_area)
        self.rc = RouteCompletion(self.dense)
        self.collisions = CollisionLog()
        self.signs = TrafficRuleMonitor(world.controls)
        self.tick, self.wreck_since, self.actors = 0, {}, 0
        self.time_limit = route.time_limit(self.length)
        self.log = {k: [] for k in ("pos", "heading", "speed", "accel", "steer", "progress", "traffic_speed")}
        self.metric_info: dict[int, dict] = {}
        self.outside_m, self.driven_m, self.stopped_since = 0.0, 0.0, None
        self.event_vehicle, self.event_fired, self.event_resume, self.event_leader = None, False, (0.0, None), False
        self.status, self.infractions = None, {"route_dev": [], "vehicle_blocked": [], "route_timeout": []}
        self._record_state(0.0, 0.0)

    # ------------------------------------------------------------------------------------------ frames
    @property
    def t(self) -> float:
        return self.tick * TICK

    def ego_state(self, tick: int) -> tuple[np.ndarray, float, float]:
        """World box centre [2], heading and speed at ``tick``; before the start, extrapolated backwards at the
        initial speed along the initial heading (what the vehicle did before the route began)."""
        if tick >= 0:
            i = min(tick, len(self.log["pos"]) - 1)
            return self.log["pos"][i], self.log["heading"][i], self.log["speed"][i]
        p, h, v = self.log["pos"][0], self.log["heading"][0], self.log["speed"][0]
        return p + tick * TICK * v * np.array([math.cos(h), math.sin(h)]), h, v

    def ego_pose(self, tick: int) -> tuple[np.ndarray, float, np.ndarray]:
        """Rear-axle global xy, global yaw and the [4, 4] ego -> global matrix at ``tick``."""
        c, h, _ = self.ego_state(tick)
        yaw = Tile.yaw(h)
        xy = ego_pose_from_center(self.tile.to_global(c), yaw)
        return xy, yaw, pose_matrix(xy, yaw)

    def lidar_to_global(self, tick: int) -> np.ndarray:
        return self.ego_pose(tick)[2] @ self.rig[LIDAR_CHANNEL].sensor_to_ego()

    def world_to_lidar(self, points_world: np.ndarray, tick: int | None = None) -> np.ndarray:
        """[..., 2] world points -> the LiDAR frame (x right, y forward) of ``tick`` (default now)."""
        g = self.tile.to_global(points_world)
        T = np.linalg.inv(self.lidar_to_global(self.tick if tick is None else tick))
        return g @ T[:2, :2].T + T[:2, 3]

    def boxes(self) -> list[BoxState]:
        """The NPC vehicles to render (global frame), as ``echop synth`` draws them."""
        out = []
        for i, v in enumerate(self.road.vehicles[1:]):
            if np.linalg.norm(v.position - self.ego.position) < 120.0:
                c = self.tile.to_global(v.position)
                out.append(BoxState(np.array([c[0], c[1], v.height / 2]), Tile.yaw(v.heading),
                                    (v.LENGTH, v.WIDTH, v.height), v.paint, i + 1))
        return out

    def render(self) -> dict[str, bytes]:
        """The six cameras now: JPEG bytes, with the renderer's noise and JPEG quality, as in the dataset."""
        ego2g = self.ego_pose(self.tick)[2]
        boxes = self.boxes()
        out = {}
        for k, ch in enumerate(self.renderer.rig):
            img, _ = self.renderer.render(ch, ego2g, boxes, self.t)
            out[ch] = self.renderer.finish(img, int(self.route.seed * 100003 + self.tick * 7 + k) % (1 << 31))
        return out

    # ------------------------------------------------------------------------------------------ route
    def route_s(self) -> float:
        """Arc length of the ego along the route (metres from the route's start)."""
        done = self.rc.index
        s, _, _ = self.path.project(self.ego.position, window=(self.s0 + done - 10, self.s0 + done + 40))
        return s - self.s0

    def route_offset(self) -> float:
        """[m] the ego centre's signed lateral distance from the route's centre line (``Path.project``), searched
        near the route's completed length."""
        done = self.rc.index
        return self.path.project(self.ego.position, window=(self.s0 + done - 10, self.s0 + done + 40))[1]

    def horizon_point(self, seconds: float = 3.0, minimum: float = 3.0) -> np.ndarray:
        """The world point of the route that the ego reaches in ``seconds`` at its current speed."""
        s = self.s0 + self.route_s() + max(self.ego.speed * seconds, minimum)
        return self.path.points[self.path.index(s)]

    # ------------------------------------------------------------------------------------------ stepping
    def step(self, action: dict[str, float]) -> None:
        """Apply the ego's action for one tick, then update traffic, events and the criteria."""
        road, ego, t = self.road, self.ego, self.t
        if self.tick % SIM_HZ == 0 and self.world.maintain is not None:
            self.world.maintain(t)
        remove_wrecks(road, self.wreck_since, t)
        observe_yaw_rates(road, TICK)
        road.act()
        regulate(road, t, ego)
        self._event(t)
        ego.act({"acceleration": float(action["acceleration"]), "steering": float(action["steering"])})
        before = ego.position.copy()
        road.step(TICK)
        clamp_speeds(road)
        self.tick += 1
        self._collisions()
        self.signs.update(self.t, before, ego.position, ego.heading, ego.speed, ego.LENGTH)
        moved = float(np.linalg.norm(ego.position - before))
        self.driven_m += moved
        if not self.drivable.contains(Point(*ego.position)):
            self.outside_m += moved
        self.rc.update(ego.position)
        self._record_state(float(action["acceleration"]), float(action["steering"]))
        self._terminate()

    def _event(self, t: float) -> None:
        if self.route.event != "lead_hard_brake":
            return
        if not self.event_fired and t >= self.route.event_time:
            self.event_fired = True
            self.event_vehicle = self._leader()
            self.event_leader = self.event_vehicle is not None
            if self.event_vehicle is not None:
                self.event_resume = (self.event_vehicle.target_speed, None)
        v = self.event_vehicle
        if v is None or v not in self.road.vehicles:
            return
        speed, stopped_at = self.event_resume
        if stopped_at is not None and t - stopped_at >= HARD_BRAKE_HOLD:
            v.target_speed, self.event_vehicle = speed, None  # IDM drives it on
            return
        v.action = {"acceleration": -HARD_BRAKE if v.speed > 0 else 0.0, "steering": v.action.get("steering", 0.0)}
        if v.speed <= 0.0 and stopped_at is None:
            self.event_resume = (speed, t)

    def _leader(self):
        """The nearest NPC 8..60 m ahead of the ego within 2 m of its line of travel."""
        ego = self.ego
        f = np.array([math.cos(ego.heading), math.sin(ego.heading)])
        best, best_d = None, 60.0
        for v in self.road.vehicles[1:]:
            d = v.position - ego.position
            along, lateral = float(d @ f), float(abs(d[0] * f[1] - d[1] * f[0]))
            if 8.0 <= along < best_d and lateral < 2.0:
                best, best_d = v, along
        return best

    def _actor_id(self, thing) -> int:
        """A stable id per vehicle or object of this route, in order of first contact (Python ids are not)."""
        if not hasattr(thing, "echop_actor_id"):
            self.actors += 1
            thing.echop_actor_id = self.actors
        return thing.echop_actor_id

    def _collisions(self) -> None:
        ego = self.ego
        mine = Polygon(ego.polygon()[:4])
        for v in self.road.vehicles[1:]:
            if np.linalg.norm(v.position - ego.position) < 15.0 and mine.intersects(Polygon(v.polygon()[:4])):
                self.collisions.add(self.t, self._actor_id(v), "vehicle", ego.position, ego.speed)
        for o in self.road.objects:
            if getattr(o, "solid", True) and np.linalg.norm(o.position - ego.position) < 15.0 and mine.intersects(Polygon(o.polygon()[:4])):
                self.collisions.add(self.t, self._actor_id(o), "layout", ego.position, ego.speed)
        ego.crashed = False  # Bench2Drive logs a collision and drives on; highway-env would freeze the ego

    def _record_state(self, accel: float, steer: float) -> None:
        ego, log = self.ego, self.log
        log["pos"].append(ego.position.copy()), log["heading"].append(float(ego.heading))
        log["speed"].append(float(ego.speed)), log["accel"].append(accel), log["steer"].append(steer)
        log["progress"].append(float(self.rc.index))
        npc = [v.speed for v in self.road.vehicles[1:]]
        log["traffic_speed"].append(float(np.mean(npc)) if npc else float("nan"))
        # Bench2Drive's per-step metric_info (CARLA's frame: x, y as the world here, z up; deg and deg/s).
        h = ego.heading
        yaw_rate = (log["heading"][-1] - log["heading"][-2]) / TICK if len(log["heading"]) > 1 else 0.0
        fwd, right = [math.cos(h), math.sin(h), 0.0], [-math.sin(h), math.cos(h), 0.0]
        lat = ego.speed * yaw_rate
        acc = [accel * fwd[0] + lat * right[0], accel * fwd[1] + lat * right[1], 0.0]
        self.metric_info[self.tick] = {"acceleration": acc, "angular_velocity": [0.0, 0.0, math.degrees(yaw_rate)],
                                       "forward_vector": fwd, "right_vector": right,
                                       "location": [float(ego.position[0]), float(ego.position[1]), 0.0],
                                       "rotation": [0.0, math.degrees(h), 0.0]}

    def _terminate(self) -> None:
        ego, t = self.ego, self.t
        if self.rc.percentage >= 100.0:
            self.status = "Completed"
            return
        r = self.route_offset()
        if abs(r) > self.route.deviation_m:
            self.status = "Failed - Agent deviated from the route"
            self.infractions["route_dev"].append(f"{abs(r):.1f} m from the route at t={t:.1f} s")
            return
        if ego.speed < 0.1:
            self.stopped_since = t if self.stopped_since is None else self.stopped_since
            if t - self.stopped_since >= self.route.blocked_s:
                self.status = "Failed - Agent got blocked"
                self.infractions["vehicle_blocked"].append(f"stopped from t={self.stopped_since:.1f} s")
                return
        else:
            self.stopped_since = None
        if t >= self.time_limit:
            self.status = "Failed - Agent timed out"
            self.infractions["route_timeout"].append(f"time limit {self.time_limit:.0f} s reached")

    @property
    def done(self) -> bool:
        return self.status is not None

    # ------------------------------------------------------------------------------------------ result
    def record(self) -> dict:
        """The route's result, Bench2Drive's record layout plus echop's details."""
        infractions = {**self.collisions.infractions(), **self.infractions, "outside_route_lanes": [],
                       "red_light": list(self.signs.red_light), "stop_infraction": list(self.signs.stop_infraction),
                       "scenario_timeouts": [],
                       "yield_emergency_vehicle_infractions": [], "min_speed_infractions": []}
        outside = self.outside_m / self.length
        if self.outside_m > 0:
            infractions["outside_route_lanes"].append(f"{100 * outside:.2f} % of the route driven off the drivable area")
        rc = self.rc.percentage
        eff = efficiency_checkpoints(np.array(self.log["progress"]), np.array(self.log["speed"]),
                                     np.array(self.log["traffic_speed"]), float(len(self.dense)))
        infractions["min_speed_infractions"] = [f"Average speed is {v:.2f}% of the surrounding traffic's" for v in eff]
        info = [self.metric_info[k] for k in sorted(self.metric_info)]
        arrays = {k: [m[k] for m in info] for k in ("acceleration", "angular_velocity", "forward_vector", "right_vector")}
        return {"route_id": self.route.route_id, "family": self.route.family, "seed": self.route.seed,
                "traffic": self.route.traffic, "control": self.route.control, "event": self.route.event, "event_fired": self.event_leader,
                "turn": self.turn, "abilities": self.route.abilities(self.turn), "status": self.status or "Failed - Simulation crashed",
                "route_length": self.length, "driven_m": self.driven_m, "duration_s": self.t,
                "infractions": infractions, "scores": route_scores(rc, infractions, outside), "outside_fraction": outside,
                "efficiency_checkpoints": eff, "comfort": comfort(arrays), "comfort_physical": comfort(arrays, physical=True),
                "collisions": self.collisions.events}

"""Bench2Drive's closed-loop metrics (spec closed_loop.md section 1.7), on recorded episodes.

Per route: route completion RC (%), the infraction penalty IP (a product of coefficients), the driving score
DS = RC x IP, success (RC = 100 and no infraction at all), driving efficiency (ego speed against traffic
speed at 20 checkpoints) and comfort (Savitzky-Golay-smoothed motion within nuPlan's bounds, per 20-step
chunk). The benchmark averages over routes; abilities are success rates over the routes tagged with them.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import savgol_filter
from shapely.geometry import LineString

from ..synth.signals import CONTROLS, STOP_ZONE, STOPPED, TAIL

PENALTY = {"collisions_pedestrian": 0.50, "collisions_vehicle": 0.60, "collisions_layout": 0.65,
           "red_light": 0.70, "stop_infraction": 0.80, "scenario_timeouts": 0.70, "yield_emergency_vehicle_infractions": 0.70}
INFRACTIONS = (*PENALTY, "outside_route_lanes", "route_dev", "route_timeout", "vehicle_blocked", "min_speed_infractions")
COLLISION_SAME_ACTOR_S = 5.0  # [s] a second contact with the same actor within this counts once
COLLISION_SAME_PLACE_M = 5.0  # [m] a contact this close to the previous counted one counts once
COLLISION_MIN_SPEED = 0.1  # [m/s] contacts of a (nearly) stopped ego do not count
EFFICIENCY_CHECKPOINTS = 20
EFFICIENCY_MAX = 1000.0  # [%] larger checkpoint values are dropped
ABILITIES = ("Overtaking", "Merging", "Emergency_Brake", "Give_Way", "Traffic_Signs")
# nuPlan's comfort bounds as Bench2Drive applies them
COMFORT_BOUNDS = {"lon_acc": (-4.05, 2.40), "lat_acc": (-4.89, 4.89), "jerk": (-8.37, 8.37), "lon_jerk": (-4.13, 4.13),
                  "yaw_acc": (-1.93, 1.93), "yaw_rate": (-0.95, 0.95)}


class RouteCompletion:
    """``RouteCompletionTest``: a dense route point is passed once the ego is beyond it along its direction,
    tested over a window of the next ``window`` points; RC = 100 x passed / points, set to 100 above 99 %
    when the ego ends within 10 m of the route's end."""

    def __init__(self, points: np.ndarray, window: int = 3):
        self.points = np.asarray(points, np.float64)
        d = np.diff(self.points, axis=0)
        d = np.concatenate([d, d[-1:]]) if len(d) else np.array([[1.0, 0.0]])
        self.forward = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        self.window, self.index, self.last = window, 0, None

    def update(self, position: np.ndarray) -> float:
        p = np.asarray(position, np.float64)[:2]
        self.last = p
        for i in range(self.index, min(self.index + self.window, len(self.points))):
            if float((p - self.points[i]) @ self.forward[i]) > 0:
                self.index = i + 1
        return self.percentage

    @property
    def percentage(self) -> float:
        pct = 100.0 * self.index / len(self.points)
        if pct > 99.0 and self.last is not None and np.linalg.norm(self.last - self.points[-1]) < 10.0:
            pct = 100.0
        return pct


class TrafficRuleMonitor:
    """Bench2Drive's two sign criteria on one ego at a junction's controls (``echop.synth.signals``), world frame.

    * ``red_light`` (``RunningRedLightTest``): a point near the ego's rear (``signals.TAIL`` x its length
      behind the front; CARLA: 0.8 x the half length behind the centre) crosses the stop line of its approach,
      heading along it, while that light is red.
    * ``stop_infraction`` (``RunningStopTest``): the front crosses a stop sign's line without the ego having
      been below 0.1 m/s with its front within 4 m before the line (and within the lane).

    Each counts once per light or sign."""

    def __init__(self, controls):
        self.controls = controls
        self.stopped: set[int] = set()
        self.counted: set[int] = set()
        self.red_light: list[str] = []
        self.stop_infraction: list[str] = []

    def update(self, t: float, before: np.ndarray, after: np.ndarray, heading: float, speed: float, length: float) -> None:
        """One tick: the ego's box centre moved from ``before`` to ``after`` [2] (world) and now has ``heading``
        and ``speed``; ``t`` [s] is the time of the tick's end."""
        if self.controls is None:
            return
        fwd = np.array([np.cos(heading), np.sin(heading)])
        for s in self.controls.signals:
            if s.id in self.counted or float(fwd @ s.forward) <= 0.0:
                continue
            front_before, front_after = before + fwd * length / 2, after + fwd * length / 2
            half = float(np.linalg.norm(s.line[1] - s.line[0])) / 2
            if s.kind == "stop_sign":
                gap = float((s.centre - front_after) @ s.forward)
                if speed < STOPPED and 0.0 <= gap <= STOP_ZONE and abs(float((front_after - s.centre) @ s.right)) <= half:
                    self.stopped.add(s.id)
                if s.id not in self.stopped and LineString([front_before, front_after]).intersects(LineString(s.line)):
                    self.counted.add(s.id)
                    self.stop_infraction.append(f"stop sign {s.id} passed without a stop at t={t:.1f} s")
            else:
                rear = fwd * (length / 2 - TAIL * length)
                if self.controls.state(s, t)[0] == "red" and LineString([before + rear, after + rear]).intersects(LineString(s.line)):
                    self.counted.add(s.id)
                    self.red_light.append(f"light {s.id} run at red at t={t:.1f} s, {speed:.1f} m/s")


class CollisionLog:
    """Collisions as Bench2Drive counts them: per actor once within 5 s, once per 5 m, not while stopped."""

    def __init__(self):
        self.events: list[dict] = []
        self.last_by_actor: dict = {}

    def add(self, time: float, actor: int, kind: str, position: np.ndarray, ego_speed: float) -> bool:
        """Record a contact; returns whether it counts. ``kind`` is ``vehicle`` or ``layout``."""
        if kind not in ("vehicle", "layout", "pedestrian"):
            raise ValueError(f"unknown collision kind {kind!r}")
        if ego_speed < COLLISION_MIN_SPEED:
            return False
        prev = self.last_by_actor.get(actor)
        self.last_by_actor[actor] = time
        if prev is not None and time - prev < COLLISION_SAME_ACTOR_S:
            return False
        p = np.asarray(position, np.float64)[:2]
        if self.events and np.linalg.norm(p - np.asarray(self.events[-1]["position"])) < COLLISION_SAME_PLACE_M:
            return False
        self.events.append({"time": float(time), "actor": actor, "kind": kind, "position": p.tolist(),
                            "ego_speed": float(ego_speed)})
        return True

    def infractions(self) -> dict[str, list[str]]:
        out = {"collisions_vehicle": [], "collisions_layout": [], "collisions_pedestrian": []}
        for e in self.events:
            out[f"collisions_{e['kind']}"].append(
                f"collision with {e['kind']} {e['actor']} at t={e['time']:.1f} s, ego speed {e['ego_speed']:.1f} m/s")
        return out


def efficiency_checkpoints(route_progress: np.ndarray, ego_speed: np.ndarray, traffic_speed: np.ndarray,
                           route_length: float) -> list[float]:
    """``MinimumSpeedRouteTest``: at each 1/20 of the route, 100 x the mean ego speed since the previous
    checkpoint over the mean traffic speed (mean over frames of the mean NPC speed) in the same frames.
    ``route_progress`` [T] metres along the route, the speeds [T] per frame (NaN: no NPC in that frame)."""
    out, start = [], 0
    marks = route_length * np.arange(1, EFFICIENCY_CHECKPOINTS + 1) / EFFICIENCY_CHECKPOINTS
    k = 0
    for t in range(len(route_progress)):
        while k < len(marks) and route_progress[t] >= marks[k] - 1e-9:
            ego, traffic = ego_speed[start : t + 1], traffic_speed[start : t + 1]
            traffic = traffic[np.isfinite(traffic)]
            if len(ego) and len(traffic) and traffic.mean() > 0:
                out.append(float(100.0 * ego.mean() / traffic.mean()))
            start, k = t + 1, k + 1
    return out


def phase_unwrap(headings: np.ndarray) -> np.ndarray:
    """Bench2Drive's ``_phase_unwrap``: remove 2 pi jumps between successive values."""
    adjustments = np.zeros_like(headings)
    adjustments[1:] = np.cumsum(np.round(np.diff(headings) / (2 * np.pi)))
    return headings - 2 * np.pi * adjustments


def _within(x: np.ndarray, bounds: tuple[float, float]) -> bool:
    return bool(np.all((x > bounds[0]) & (x < bounds[1])))


def comfortable(acceleration: np.ndarray, angular_velocity: np.ndarray, forward: np.ndarray, right: np.ndarray,
                dt: float = 0.1, window: int = 7, order: int = 2) -> bool:
    """``compute_comfort_metric`` on one chunk: [T, 3] acceleration, angular velocity and the forward / right
    unit vectors. Kept quirks: the yaw rate is read as given (CARLA: deg/s against rad/s bounds) and its
    "acceleration" is the smoothed yaw rate itself."""
    window = min(window, len(acceleration))
    if order >= window:
        raise ValueError(f"a comfort chunk needs more than {order} steps (got {len(acceleration)})")
    acc = np.asarray(acceleration, np.float64)[:, :2]
    yaw_rate = phase_unwrap(np.asarray(angular_velocity, np.float64)[:, 2])
    lon = np.einsum("ij,ij->i", acc, np.asarray(forward, np.float64)[:, :2])
    lat = np.einsum("ij,ij->i", acc, np.asarray(right, np.float64)[:, :2])
    mag = np.hypot(acc[:, 0], acc[:, 1])

    def smooth(x, deriv=0):
        return savgol_filter(x, window_length=window, polyorder=order, deriv=deriv, delta=dt)

    yaw_acc = smooth(yaw_rate)
    yaw_rate, lon, lat, mag = smooth(yaw_rate), smooth(lon), smooth(lat), smooth(mag)
    jerk, lon_jerk = smooth(mag, 1), smooth(lon, 1)
    b = COMFORT_BOUNDS
    return (_within(lon, b["lon_acc"]) and _within(lat, b["lat_acc"]) and _within(jerk, b["jerk"])
            and _within(lon_jerk, b["lon_jerk"]) and _within(yaw_acc, b["yaw_acc"]) and _within(yaw_rate, b["yaw_rate"]))


def comfort(metric_info: dict, chunk: int = 20, physical: bool = False, dt: float = 0.1) -> float | None:
    """``seg_compute_comfort_metric``: the fraction of complete ``chunk``-step chunks that are comfortable (a
    route no longer than one chunk is scored whole). ``metric_info`` holds [T, 3] arrays ``acceleration``,
    ``angular_velocity`` (deg/s, as CARLA logs it), ``forward_vector`` and ``right_vector``. ``physical``
    converts the angular velocity to rad/s first (the bounds' unit)."""
    keys = ("acceleration", "angular_velocity", "forward_vector", "right_vector")
    arrays = [np.asarray(metric_info[k], np.float64).reshape(-1, 3) for k in keys]
    if physical:
        arrays[1] = np.radians(arrays[1])
    n = len(arrays[0])
    if n < 3:
        return None
    if n <= chunk:
        return float(comfortable(*arrays, dt=dt))
    res = [comfortable(*(a[i : i + chunk] for a in arrays), dt=dt) for i in range(0, n - chunk + 1, chunk)]
    return float(np.mean(res))


def route_scores(rc: float, infractions: dict[str, list], outside_fraction: float) -> dict:
    """IP and DS of one route from its RC (%), infraction lists and the fraction of the route driven outside
    the lanes (0..1)."""
    ip = 1.0
    for name, coef in PENALTY.items():
        ip *= coef ** len(infractions.get(name, []))
    ip *= 1.0 - min(max(outside_fraction, 0.0), 1.0)
    return {"score_route": rc, "score_penalty": ip, "score_composed": max(rc * ip, 0.0)}


def succeeded(record: dict) -> bool:
    """``merge_route_json.py``: completed (RC = 100) with no infraction entry except ``min_speed_infractions``."""
    if record["scores"]["score_route"] < 100.0 - 1e-9 or not record["status"].startswith("Completed"):
        return False
    return all(not v for k, v in record["infractions"].items() if k != "min_speed_infractions")


def route_efficiency(record: dict) -> float | None:
    vals = [v for v in record.get("efficiency_checkpoints", []) if v <= EFFICIENCY_MAX]
    return float(np.mean(vals)) if vals else None


def outside_share(records: list[dict]) -> float | None:
    """The share (0..1) of the distance the ego drove with its centre outside the drivable area (the route's
    lanes and junction connectors) over ``records``: the distance outside over the distance driven. (The
    penalty's ``outside_fraction`` divides by the route's length instead.)"""
    driven = sum(r["driven_m"] for r in records)
    return sum(r["outside_fraction"] * r["route_length"] for r in records) / driven if driven > 0 else None


def aggregate(records: list[dict]) -> dict:
    """The benchmark over routes: DS, SR, efficiency, comfort (both variants), mean RC and IP, infractions per
    km, the share of the distance driven outside the lanes, wall time, plus the same per family and the
    success rate per ability."""
    if not records:
        return {"routes": 0}

    def mean(vals):
        vals = [v for v in vals if v is not None]
        return float(np.mean(vals)) if vals else None

    km = sum(r["driven_m"] for r in records) / 1000.0
    counts = {k: sum(len(r["infractions"].get(k, [])) for r in records) for k in INFRACTIONS if k != "min_speed_infractions"}
    out = {
        "routes": len(records),
        "driving_score": mean([r["scores"]["score_composed"] for r in records]),
        "success_rate": 100.0 * float(np.mean([succeeded(r) for r in records])),
        "efficiency": mean([route_efficiency(r) for r in records]),
        "comfort": None if mean([r["comfort"] for r in records]) is None else 100.0 * mean([r["comfort"] for r in records]),
        "comfort_physical": None if mean([r["comfort_physical"] for r in records]) is None
        else 100.0 * mean([r["comfort_physical"] for r in records]),
        "route_completion": mean([r["scores"]["score_route"] for r in records]),
        "infraction_penalty": mean([r["scores"]["score_penalty"] for r in records]),
        "driven_km": km,
        "outside_share": outside_share(records),
        "infractions_per_km": {k: (v / km if km > 0 else None) for k, v in counts.items()},
        "infraction_counts": counts,
        "status": {s: sum(r["status"] == s for r in records) for s in sorted({r["status"] for r in records})},
        "wall_s": float(sum(r.get("wall_s", 0.0) for r in records)),
    }
    abilities = {}
    for a in ABILITIES:
        sel = [r for r in records if a in r.get("abilities", [])]
        if sel:
            abilities[a] = {"routes": len(sel), "success_rate": 100.0 * float(np.mean([succeeded(r) for r in sel]))}
    out["abilities"] = abilities
    if abilities:
        out["abilities_mean"] = float(np.mean([v["success_rate"] for v in abilities.values()]))
    controls = [c for c in CONTROLS if any(r.get("control", "priority") == c for r in records)]
    if controls != ["priority"]:  # junctions with traffic lights or stop signs
        out["per_control"] = {}
        for c in controls:
            sel = [r for r in records if r.get("control", "priority") == c]
            out["per_control"][c] = {
                "routes": len(sel), "driving_score": float(np.mean([r["scores"]["score_composed"] for r in sel])),
                "success_rate": 100.0 * float(np.mean([succeeded(r) for r in sel])),
                **{k: sum(len(r["infractions"].get(k, [])) for r in sel) for k in ("red_light", "stop_infraction")}}
    families = sorted({r["family"] for r in records})
    if len(families) > 1:
        out["per_family"] = {f: {k: v for k, v in aggregate([r for r in records if r["family"] == f]).items()
                                 if k in ("routes", "driving_score", "success_rate", "efficiency", "comfort", "route_completion",
                                          "outside_share")}
                             for f in families}
    return out

"""A privileged expert that drives the synthetic ego (``world`` frame, y down, steer > 0 turns right).

It sees the true state of every vehicle and the planned routes of the IDM traffic. Per 0.1 s step:

* **Lateral**: track the route's centre line (with cubic connectors across lane gaps) using curvature
  feed-forward plus heading and cross-track feedback. A lane change shifts the reference by a smooth
  cubic lateral profile over ``max(25 m, 2.2 s)`` instead of jumping.
* **Longitudinal**: the minimum of a free-road term, a curvature speed limit (lateral acceleration
  <= 2.5 m/s^2, looked ahead over the braking distance), IDM car following on the route (lead vehicles
  and static obstacles), and a conflict check: candidate accelerations are rolled out for 4 s along
  the route and tested against every crossing or merging vehicle's predicted route motion, with a
  +-0.5 s time buffer. The highest conflict-free acceleration wins; when none is, the one whose first
  conflict comes latest (clearing a junction beats stopping inside it). This is how the expert yields at
  the intersection, at the roundabout and when merging.
* **Signals** (``signals``): at a junction with traffic lights or stop signs, the acceleration is capped by
  the rule every road user follows there (``TrafficControls.obey``): it stops
  for red and for an amber it would not clear, and makes a full stop at a stop sign before the conflict
  check lets it go.
* **Lane changes** (highway, merge): MOBIL-style safety (the new follower must not brake harder than
  2 m/s^2 and both gaps must be large enough); overtake on the left when the leader is slow, return
  right when the right lane is free, and merge from the on-ramp's acceleration lane at the first gap.
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from .roadgeom import RoadGeometry, wrap

A_MAX = 2.0  # comfortable acceleration [m/s^2]
B_COMF = 3.0  # comfortable braking [m/s^2]
B_MAX = 7.0  # emergency braking [m/s^2]
A_LAT = 2.5  # lateral acceleration limit in curves [m/s^2]
TIME_GAP = 1.2  # IDM time headway [s]
MIN_GAP = 2.5  # IDM jam distance [m]
HORIZON = np.arange(0.25, 6.01, 0.25)  # conflict rollout times [s]
TIME_BUFFER = 0.5  # [s] a conflict counts if the other is there within +-TIME_BUFFER
MARGIN = 0.6  # [m] clearance added to the circle radii
MERGE_LANES = (("k", "b", 0), ("b", "c", 2))  # the on-ramp's converging and acceleration lanes
CANDIDATES = np.array([2.0, 1.0, 0.0, -1.0, -2.0, -3.5, -5.0, -7.0])


class Path:
    """A route centre line resampled every metre: points [K, 2], headings [K], curvature [K], s [K]."""

    def __init__(self, points: np.ndarray, headings: np.ndarray, speed_limits: np.ndarray, junction: np.ndarray):
        seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-6])
        points, headings, speed_limits = points[keep], np.unwrap(headings[keep]), speed_limits[keep]
        junction = junction[keep]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        self.s = np.arange(0.0, s[-1], 1.0)
        self.points = np.stack([np.interp(self.s, s, points[:, 0]), np.interp(self.s, s, points[:, 1])], axis=1)
        self.heading = np.interp(self.s, s, headings)
        self.speed_limit = np.interp(self.s, s, speed_limits)
        self.junction = np.interp(self.s, s, junction.astype(float)) > 0.5  # inside an intersection / ring
        kappa = np.gradient(self.heading, self.s) if len(self.s) > 2 else np.zeros_like(self.s)
        self.kappa = np.convolve(kappa, np.ones(5) / 5, mode="same")

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def project(self, p: np.ndarray, window: tuple[float, float] | None = None) -> tuple[float, float, int]:
        """Arc length s, signed lateral offset r (> 0 right of travel) and nearest index of a point,
        optionally searching only arc lengths in ``window`` (a route can pass a place twice)."""
        lo, hi = (0, len(self.s)) if window is None else (int(max(window[0], 0)), int(max(window[1], 1)) + 1)
        d = np.linalg.norm(self.points[lo:hi] - p, axis=1)
        if len(d) == 0:
            lo, d = 0, np.linalg.norm(self.points - p, axis=1)
        i = lo + int(np.argmin(d))
        h = self.heading[i]
        delta = p - self.points[i]
        along = delta[0] * np.cos(h) + delta[1] * np.sin(h)
        r = -delta[0] * np.sin(h) + delta[1] * np.cos(h)
        return float(self.s[i] + along), float(r), i

    def index(self, s: float | np.ndarray):
        return np.clip(np.round(s).astype(int), 0, len(self.s) - 1)


def route_path(geometry: RoadGeometry, lanes: list[tuple]) -> Path:
    """Concatenate route lanes, inserting the gap connector wherever one joins consecutive lanes."""
    pts, hdg, lim, junc = [], [], [], []
    for k, key in enumerate(lanes):
        g = geometry.lanes[key]
        pieces = [(g, key[:2] in geometry.junction_edges)]
        if k + 1 < len(lanes):
            pieces += [(geometry.lanes[c], True) for c in g.successors
                       if geometry.lanes[c].is_connector and geometry.lanes[c].successors == [lanes[k + 1]]]
        for piece, in_junction in pieces:
            pts.append(piece.center), hdg.append(piece.heading)
            lim.append(np.full(len(piece.center), piece.speed_limit)), junc.append(np.full(len(piece.center), in_junction))
    return Path(np.concatenate(pts), np.unwrap(np.concatenate(hdg)), np.concatenate(lim), np.concatenate(junc))


def _circles(center: np.ndarray, heading: np.ndarray, length: float, width: float) -> tuple[np.ndarray, float]:
    """Cover a box with n circles along its length: centres [..., n, 2] and their radius."""
    n = max(1, int(np.ceil(length / width)))
    offsets = (np.arange(n) + 0.5) / n * length - length / 2
    d = np.stack([np.cos(heading), np.sin(heading)], axis=-1)[..., None, :]
    radius = float(np.hypot(length / (2 * n), width / 2))
    return center[..., None, :] + offsets[:, None] * d, radius


class EgoVehicle(Vehicle):
    """The ego: a plain kinematic ``Vehicle`` (an ``MDPVehicle`` would overwrite its own actions) driven
    by ``Expert``. highway-env's ``RegulatedRoad`` predicts it along the expert's route at constant speed,
    instead of deep-copying the whole road for a straight-line guess."""

    path: Path | None = None

    def predict_trajectory_constant_speed(self, times: np.ndarray) -> tuple[list, list]:
        if self.path is None:
            return super().predict_trajectory_constant_speed(times)
        s0, _, _ = self.path.project(self.position)
        idx = self.path.index(s0 + self.speed * np.asarray(times))
        return list(self.path.points[idx]), list(self.path.heading[idx])


class Expert:
    """Drives ``ego`` along ``lanes`` (highway-env lane indices) at up to ``desired_speed``."""

    def __init__(self, ego: Vehicle, geometry: RoadGeometry, lanes: list[tuple], desired_speed: float,
                 lane_changes: bool):
        self.ego = ego
        self.geometry = geometry
        self.network = geometry.network
        self.plan = list(lanes)
        self.desired_speed = desired_speed
        self.lane_changes = lane_changes
        self.path = route_path(geometry, self.plan)
        self.old_path: Path | None = None  # during a lane change: the lane being left, and its plan
        self.old_plan: list[tuple] = []
        self.lc_start: tuple[float, float, float] | None = None  # (s0, r0, length) of the lateral blend
        self.last_lane_change = -1e9
        self.accel = 0.0
        self.offset = 0.0  # [m] lateral reference off the path (a recovery-data disturbance, simulate.py); 0: centred
        self.stops_done: set[int] = set()  # the stop signs at which the ego has made its full stop
        self.line_s: dict[int, float] = {}  # arc length of each stop line on the route

    @property
    def path(self) -> Path:
        return self._path

    @path.setter
    def path(self, path: Path) -> None:
        self._path = path
        if isinstance(self.ego, EgoVehicle):
            self.ego.path = path

    # ------------------------------------------------------------------------------------- control
    def act(self, t: float) -> dict[str, float]:
        ego = self.ego
        if self.lane_changes and self.lc_start is not None:
            self._maybe_abort_lane_change()
        elif self.lane_changes and t - self.last_lane_change > 5.0:
            self._consider_lane_change(t)
        steering = self._steering()
        accel = min(self._acceleration(), self._signal_limit(t))
        # Jerk limit for comfort (braking may always come in fast).
        accel = min(accel, self.accel + 0.4) if accel > self.accel else max(accel, self.accel - 3.0)
        if ego.speed + accel * 0.1 < 0:
            accel = -ego.speed / 0.1
        self.accel = accel
        return {"acceleration": float(accel), "steering": float(steering)}

    def _steering(self) -> float:
        ego = self.ego
        s, r, i = self.path.project(ego.position)
        r_ref, slope = 0.0, 0.0
        if self.lc_start is not None:
            s0, r0, dist = self.lc_start
            u = np.clip((s - s0) / dist, 0.0, 1.0)
            r_ref = r0 * (1 - (3 * u**2 - 2 * u**3))
            slope = r0 * (-6 * u + 6 * u**2) / dist
            if u >= 1.0:
                self.lc_start, self.old_path = None, None
        heading_ref = self.path.heading[i] + np.arctan(slope)
        e_psi = float(wrap(ego.heading - heading_ref))
        e_r = r - r_ref - self.offset
        v = max(ego.speed, 0.5)
        delta = np.arctan(ego.LENGTH * self.path.kappa[i]) - 0.8 * e_psi - np.arctan(1.0 * e_r / (v + 2.0))
        return float(np.clip(delta, -0.6, 0.6))

    def _acceleration(self) -> float:
        ego = self.ego
        v = ego.speed
        s, _, _ = self.path.project(ego.position)
        a = A_MAX * (1 - (v / max(self.desired_speed, 0.1)) ** 4)
        # Curvature and lane speed limits over the braking distance.
        ahead = np.arange(s, s + v**2 / (2 * 1.5) + 25.0, 1.0)
        idx = self.path.index(ahead)
        v_lim = np.minimum(np.sqrt(A_LAT / np.maximum(np.abs(self.path.kappa[idx]), 1e-4)),
                           self.path.speed_limit[idx])
        dist = np.maximum(ahead - s - 2.0, 0.5)
        a = min(a, float(np.min((v_lim**2 - v**2) / (2 * dist))))
        # Car following.
        for path in [p for p in (self.path, self.old_path) if p is not None]:
            gap, v_lead = self._leader(path)
            if gap is not None:
                a = min(a, idm(v, self.desired_speed, gap, v_lead))
        if self.plan[self._current_edge()] in MERGE_LANES and self.lc_start is None:
            a = min(a, self._merge_gap_seeking())
        a = float(np.clip(a, -B_MAX, A_MAX))
        return self._conflict_free(a)

    def _signal_limit(self, t: float) -> float:
        """The acceleration cap of the junction's lights and stop signs on the route (``signals``; inf if none)."""
        controls = getattr(self.ego.road, "traffic_controls", None)
        if controls is None:
            return float("inf")
        ego = self.ego
        s, _, _ = self.path.project(ego.position)
        a = float("inf")
        for sig in controls.signals:
            if sig.lane not in self.plan:
                continue
            if sig.id not in self.line_s:
                self.line_s[sig.id] = self.path.project(sig.centre)[0]
            gap = self.line_s[sig.id] - s - ego.LENGTH / 2  # [m] front bumper to the line
            a = min(a, controls.obey(sig, t, gap, ego.speed, ego.LENGTH, self.stops_done, A_MAX))
        return a

    def _merge_gap_seeking(self) -> float:
        """On the on-ramp: slot in behind the main-road vehicle beside or just ahead of the ego (unless
        the ego is already faster and nearly past it), so that a gap opens before the lane ends."""
        ego = self.ego
        target = route_path(self.geometry, [("b", "c", 1)])
        s_e, _, _ = target.project(ego.position)
        best = None
        for o in self._others(50.0):
            if _is_static(o):
                continue
            s_o, r_o, _ = target.project(o.position)
            if abs(r_o) > 2.0 or not -6.0 < s_o - s_e < 25.0:
                continue
            if o.speed < ego.speed - 1.0 and s_o - s_e < ego.LENGTH:
                continue  # we are faster and nearly past it: merge ahead of it instead
            if best is None or s_o < best[0]:
                best = (s_o, o)
        if best is None:
            return A_MAX
        s_o, o = best
        return idm(ego.speed, self.desired_speed, max(s_o - s_e - (ego.LENGTH + o.LENGTH) / 2, 1.0), o.speed)

    # ------------------------------------------------------------------------------------- perception
    def _others(self, radius: float = 70.0) -> list:
        ego = self.ego
        objs = [v for v in ego.road.vehicles if v is not ego] + list(ego.road.objects)
        return [o for o in objs if np.linalg.norm(o.position - ego.position) < radius]

    def _leader(self, path: Path, lane_width_margin: float = 0.3) -> tuple[float | None, float]:
        """Gap to and speed of the nearest vehicle or obstacle on ``path`` ahead of the ego."""
        ego = self.ego
        s_e, _, _ = path.project(ego.position)
        best, v_best = None, 0.0
        for o in self._others():
            s_o, r_o, i = path.project(o.position, (s_e - 30.0, s_e + 85.0))
            if s_o <= s_e or s_o > s_e + 80 or abs(r_o) > (ego.WIDTH + o.WIDTH) / 2 + lane_width_margin:
                continue
            if s_o >= path.length - 0.5 and not _is_static(o):
                continue  # beyond the end of the path
            aligned = abs(float(wrap(o.heading - path.heading[i]))) < np.radians(60)
            if not aligned and not _is_static(o):
                continue  # crossing or oncoming traffic: handled by the conflict check
            gap = s_o - s_e - (ego.LENGTH + o.LENGTH) / 2
            if best is None or gap < best:
                best, v_best = gap, (o.speed if aligned else 0.0)
        return best, v_best

    def _is_follower_or_leader(self, o) -> bool:
        """Obstacles and vehicles in the ego's own lane are car-following business; everything else
        (crossing, merging, oncoming) goes through the conflict check. Near a junction a vehicle behind
        the ego may be one about to merge into its lane, so only leaders are exempt there."""
        ego = self.ego
        if _is_static(o):
            return True
        s_e, _, i_e = self.path.project(ego.position)
        s_o, r_o, i = self.path.project(o.position, (s_e - 30.0, s_e + 80.0))
        aligned = abs(float(wrap(o.heading - self.path.heading[i]))) < np.radians(30)
        in_lane = abs(r_o) < (ego.WIDTH + o.WIDTH) / 2 + 0.3 and 0.0 < s_o < min(self.path.length - 0.5, s_e + 80.0)
        near_junction = self.path.junction[self.path.index(np.arange(s_e - 10.0, s_e + 20.0, 2.0))].any()
        return aligned and in_lane and (s_o > s_e or not near_junction)

    def _conflict_free(self, a_base: float) -> float:
        """Highest candidate acceleration <= a_base whose 4 s rollout avoids all crossing traffic."""
        ego = self.ego
        heading = np.array([np.cos(ego.heading), np.sin(ego.heading)])
        others = [o for o in self._others(90.0) if not self._is_follower_or_leader(o)
                  # a (nearly) stopped vehicle behind our front cannot run into us: it waits for us
                  and not (o.speed < 0.5 and np.dot(o.position - ego.position, heading) < 0.0)]
        if not others:
            return a_base
        cands = np.concatenate([[a_base], CANDIDATES[CANDIDATES < a_base]])
        # Ego rollouts along the path: [C, T] arc lengths.
        v0 = ego.speed
        v_t = np.clip(v0 + cands[:, None] * HORIZON[None, :], 0.0, max(self.desired_speed, v0))  # [C, T]
        v_prev = np.concatenate([np.full((len(cands), 1), v0), v_t[:, :-1]], axis=1)
        s_t = np.cumsum((v_prev + v_t) / 2 * np.diff(HORIZON, prepend=0.0), axis=1)  # [C, T] metres travelled
        s0, _, _ = self.path.project(ego.position)
        idx = self.path.index(s0 + s_t)
        e_c, e_r = _circles(self.path.points[idx], self.path.heading[idx], ego.LENGTH, ego.WIDTH)  # [C, T, n, 2]
        grid = np.arange(0.0, HORIZON[-1] + TIME_BUFFER + 1e-6, 0.25)  # prediction times of the others
        first_conflict = np.full(len(cands), np.inf)
        for o, (pos, hdg) in [(o, hyp) for o in others for hyp in predict(o, grid)]:
            o_c, o_r = _circles(pos, hdg, o.LENGTH, o.WIDTH)  # [G, m, 2]
            # For each ego time k compare with the other's states within +-TIME_BUFFER.
            lo = np.searchsorted(grid, HORIZON - TIME_BUFFER - 1e-9)
            hi = np.searchsorted(grid, HORIZON + TIME_BUFFER + 1e-9)
            for k in range(len(HORIZON)):
                win = o_c[lo[k] : hi[k]]  # [w, m, 2]
                d = np.linalg.norm(e_c[:, k, :, None, :] - win.reshape(-1, 2)[None, None], axis=-1)  # [C, n, w*m]
                hit = (d < e_r + o_r + MARGIN).any(axis=(1, 2))
                first_conflict = np.where(hit & np.isinf(first_conflict), HORIZON[k], first_conflict)
        # Never plan to come to a stop inside a junction: that blocks the crossing traffic.
        end = idx[:, -1]
        first_conflict = np.where(self.path.junction[end] & (v_t[:, -1] < 1.0), np.minimum(first_conflict, HORIZON[-1]),
                                  first_conflict)
        free = np.isinf(first_conflict)
        if free.any():
            return float(cands[int(np.argmax(free))])
        return float(cands[int(np.argmax(first_conflict))])

    # ------------------------------------------------------------------------------------- lane changes
    def _current_edge(self) -> int | None:
        """Position in ``self.plan`` of the lane the ego is on (by projection on the plan's lanes)."""
        ego = self.ego
        best, best_d = None, np.inf
        for k, key in enumerate(self.plan):
            g = self.geometry.lanes[key]
            d = np.min(np.linalg.norm(g.center - ego.position, axis=1)) if len(g.center) > 2 else _seg_dist(g.center, ego.position)
            if d < best_d:
                best, best_d = k, d
        return best

    def _maybe_abort_lane_change(self) -> None:
        """Early in a lane change, go back if someone has moved in beside us in the target lane."""
        ego = self.ego
        s0, _, dist = self.lc_start
        s, _, _ = self.path.project(ego.position)
        if (s - s0) / dist < 0.4 and self.old_path is not None and not self._lane_change_safe(self.path, strict=False):
            s0, r0, _ = self.old_path.project(ego.position)
            self.path, self.old_path = self.old_path, self.path
            self.plan, self.old_plan = self.old_plan, self.plan
            self.lc_start = (s0, r0, max(20.0, 1.5 * ego.speed))

    def _consider_lane_change(self, t: float) -> None:
        ego = self.ego
        k = self._current_edge()
        key = self.plan[k]
        n_lanes = len(self.network.graph[key[0]][key[1]])
        options = []
        if key == ("b", "c", 2):  # on-ramp acceleration lane: merge as soon as safe
            options = [1]
        elif key[0:2] == ("0", "1"):
            gap, v_lead = self._leader(self.path)
            slow_leader = gap is not None and gap < 50 and v_lead < self.desired_speed - 2.0
            if slow_leader and key[2] > 0:
                options.append(key[2] - 1)  # overtake on the left
            if key[2] < n_lanes - 1:
                options.append(key[2] + 1)  # keep right when it is free
        for lane_id in options:
            plan = [(a, b, lane_id if lane_id < len(self.network.graph[a][b]) else i) if j >= k else (a, b, i)
                    for j, (a, b, i) in enumerate(self.plan)]
            if key == ("b", "c", 2):
                plan = self.plan[:k] + [("b", "c", 1), ("c", "d", 1)]
            path = route_path(self.geometry, plan)
            if not self._lane_change_safe(path):
                continue
            if lane_id > key[2] and key[0:2] == ("0", "1"):  # moving right only if that lane is not slower
                gap, v_lead = self._leader(path)
                if gap is not None and gap < 2.5 * ego.speed and v_lead < self.desired_speed - 1.0:
                    continue
            elif lane_id < key[2] and key[0:2] == ("0", "1"):
                gap_new, v_new = self._leader(path)
                gap_cur, v_cur = self._leader(self.path)
                if gap_new is not None and gap_new < 60 and v_new <= v_cur + 1.0:
                    continue
            s0, r0, _ = path.project(ego.position)
            self.old_path, self.path, self.old_plan, self.plan = self.path, path, self.plan, plan
            self.lc_start = (s0, r0, max(25.0, 2.2 * ego.speed))
            self.last_lane_change = t
            return

    def _lane_change_safe(self, path: Path, strict: bool = True) -> bool:
        """Gaps in the lane of ``path``; ``strict=False`` only rejects a vehicle (nearly) alongside."""
        ego = self.ego
        s_e, _, _ = path.project(ego.position)
        b_follower = 2.0
        if self.plan[self._current_edge()] == ("b", "c", 2):
            lane = self.network.get_lane(("b", "c", 2))
            b_follower = 2.0 if lane.length - lane.local_coordinates(ego.position)[0] > 40 else 3.0
        for o in self._others(80.0):
            s_o, r_o, i = path.project(o.position)
            if abs(r_o) > (ego.WIDTH + o.WIDTH) / 2 + 0.5:
                # A vehicle one lane further over, beside us, could move into the same gap at the same time.
                if strict and abs(r_o) < 6.0 and abs(s_o - s_e) < (ego.LENGTH + o.LENGTH) / 2 + 8.0:
                    return False
                continue
            if _is_static(o):
                if 0 < s_o - s_e < 30:
                    return False
                continue
            if abs(float(wrap(o.heading - path.heading[i]))) > np.radians(60):
                continue
            gap = abs(s_o - s_e) - (ego.LENGTH + o.LENGTH) / 2
            if not strict:
                if gap < 2.0:
                    return False
                continue
            if s_o >= s_e:  # new leader
                if gap < 0.6 * ego.speed + 5.0 or (o.speed < ego.speed and gap / (ego.speed - o.speed + 1e-6) < 4.0):
                    return False
            else:  # new follower must not brake harder than 2 m/s^2 (3 m/s^2 when a merge lane runs out)
                if gap < 5.0 + 0.3 * o.speed or idm(o.speed, max(o.speed, 1.0), gap, ego.speed) < -b_follower:
                    return False
        return True


def _is_static(o) -> bool:
    """Obstacles and landmarks (highway-env's ``Vehicle`` is itself a ``RoadObject``, so test for that)."""
    return not isinstance(o, Vehicle)


def _seg_dist(line: np.ndarray, p: np.ndarray) -> float:
    a, b = line[0], line[-1]
    ab = b - a
    u = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-9), 0.0, 1.0)
    return float(np.linalg.norm(a + u * ab - p))


def idm(v: float, v0: float, gap: float, v_lead: float) -> float:
    """Intelligent Driver Model acceleration for speed v behind a leader at distance ``gap``."""
    s_star = MIN_GAP + max(0.0, v * TIME_GAP + v * (v - v_lead) / (2 * np.sqrt(A_MAX * B_COMF)))
    return A_MAX * (1 - (v / max(v0, 0.1)) ** 4 - (s_star / max(gap, 0.1)) ** 2)


def predict(o, times: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Constant-speed predictions of another road user: a list of hypotheses (positions [G, 2], headings [G]).

    IDM vehicles follow their planned route (re-implemented here: highway-env's own prediction keeps the
    lane id of a 2-lane ring on a 1-lane exit and fails); one that is changing lanes is also predicted in
    its target lane. Every moving vehicle also gets a constant turn-rate hypothesis for the first 2 s,
    which covers highway-env's loose tracking of tight turns."""
    d = np.array([np.cos(o.heading), np.sin(o.heading)])
    if not isinstance(o, ControlledVehicle) or o.lane is None or o.speed < 0.05:
        return [(o.position[None, :] + (o.speed * times)[:, None] * d, np.full(len(times), o.heading))]
    out = [_along_route(o, o.lane_index, times)]
    if o.target_lane_index is not None and o.target_lane_index != o.lane_index:
        out.append(_along_route(o, o.target_lane_index, times))
    yaw_rate = getattr(o, "yaw_rate", 0.0)
    if abs(yaw_rate) > 0.05:
        tt = np.minimum(times, 2.0)
        h = o.heading + yaw_rate * tt
        # integrate the arc, then continue straight after 2 s
        xs = o.position[0] + np.where(abs(yaw_rate) > 1e-6, o.speed / yaw_rate * (np.sin(h) - np.sin(o.heading)), 0)
        ys = o.position[1] + np.where(abs(yaw_rate) > 1e-6, -o.speed / yaw_rate * (np.cos(h) - np.cos(o.heading)), 0)
        rest = (times - tt)[:, None] * o.speed * np.stack([np.cos(h), np.sin(h)], axis=1)
        out.append((np.stack([xs, ys], axis=1) + rest, h))
    return out


def _along_route(o, lane_index: tuple, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    net = o.road.network
    lanes = [lane_index]
    for a, b, i in o.route or []:
        if (a, b) == lane_index[:2] or a not in net.graph or b not in net.graph[a]:
            continue
        n = len(net.graph[a][b])
        lanes.append((a, b, min(lane_index[2], n - 1) if i is None else min(i, n - 1)))
    s = net.get_lane(lane_index).local_coordinates(o.position)[0] + o.speed * times
    pos, hdg = np.zeros((len(times), 2)), np.zeros(len(times))
    for k, sk in enumerate(s):
        j = 0
        while j + 1 < len(lanes) and sk > net.get_lane(lanes[j]).length:
            sk -= net.get_lane(lanes[j]).length
            j += 1
        lane = net.get_lane(lanes[j])
        pos[k], hdg[k] = lane.position(sk, 0.0), lane.heading_at(sk)
    return pos, hdg

"""Traffic lights and stop signs at the four-way junction (``world`` frame, y down, heading clockwise).

A junction's *control* is one of

* ``priority``: highway-env's own rules (the east-west road has the right of way), as before;
* ``lights``: a light at every approach. The north-south approaches (0 and 2) form phase group 0, the
  east-west ones (1 and 3) group 1; the groups cycle green, amber, all-red in turn, so crossing roads
  are never both allowed at once;
* ``stop``: a two-way stop. The minor north-south road (approaches 0 and 2) has a stop sign at each
  approach; the east-west road keeps the right of way.

Each approach's stop line crosses its incoming lane ``STOP_LINE_BEFORE_END`` metres before the lane ends
(just before the zebra crossing). Everyone obeys the same rule (``must_stop``): stop for red; for amber,
stop unless the rear would clear the line before red or the stop would need more than ``B_AMBER``; at a
stop sign, come to a full stop within ``STOP_ZONE`` metres of the line, then go when the junction rules
allow. ``TrafficControls.regulate`` applies it to highway-env's IDM traffic each tick; the privileged
expert (``expert.Expert``) applies it to itself. The controls hang on the road (``road.traffic_controls``),
so a deep copy of the road (DAgger's expert branch) carries them, and they hold no state of their own:
the light state is a function of time, and a vehicle's completed stops are kept on the vehicle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CONTROLS = ("priority", "lights", "stop")
STOP_LINE_BEFORE_END = 5.0  # [m] stop line before the end of the incoming lane (the zebra is 1-4 m before it)
STOP_ZONE = 4.0  # [m] a full stop counts with the front this close to the line (RunningStopTest)
STOPPED = 0.1  # [m/s] below this a vehicle has stopped (RunningStopTest's SPEED_THRESHOLD)
STOP_MARGIN = 1.0  # [m] where vehicles aim to stop: this far before the line
B_AMBER = 4.0  # [m/s^2] braking beyond this for an amber light: go on instead
B_STOP = 7.0  # [m/s^2] the hardest braking any rule asks for
B_START = 1.5  # [m/s^2] braking for a line starts when this much is needed
TAIL = 0.9  # rear point of the red-light test: TAIL x length behind the front (CARLA: 0.8 x half length behind the centre)
AMBER_S = 3.0  # [s]
ALL_RED_S = 2.0  # [s]
GREEN_S = (6.0, 10.0)  # [s] range of a group's green; red lasts green + amber + 2 all-reds <= 17 s, below the 20 s blocked test


@dataclass(frozen=True)
class Signal:
    """One approach's light or stop sign. ``line``: [2, 2] world end points of the stop line (left, right
    of travel); ``heading``: the approach's direction of travel (world)."""

    id: int
    kind: str  # "traffic_light" | "stop_sign"
    lane: tuple  # highway-env index of the incoming lane it governs
    s_line: float  # [m] the stop line's arc length on that lane
    group: int  # phase group of a light
    line: np.ndarray
    heading: float

    @property
    def forward(self) -> np.ndarray:
        return np.array([np.cos(self.heading), np.sin(self.heading)])

    @property
    def right(self) -> np.ndarray:
        """Unit vector to the right of travel (world, y down)."""
        return np.array([-np.sin(self.heading), np.cos(self.heading)])

    @property
    def centre(self) -> np.ndarray:
        return self.line.mean(axis=0)


@dataclass(frozen=True)
class LightCycle:
    """The phase plan: group 0 green, amber, all-red, then group 1 the same; ``offset`` [s] shifts it."""

    green: float
    offset: float

    @property
    def period(self) -> float:
        return 2 * (self.green + AMBER_S + ALL_RED_S)

    def state(self, group: int, t: float) -> tuple[str, float]:
        """The light of ``group`` at time ``t`` [s] and the seconds it stays so."""
        half = self.green + AMBER_S + ALL_RED_S
        u = (t + self.offset) % self.period - group * half
        u %= self.period
        if u < self.green:
            return "green", self.green - u
        if u < self.green + AMBER_S:
            return "yellow", self.green + AMBER_S - u
        return "red", self.period - u


class TrafficControls:
    """The lights or stop signs of one junction, and the rules that go with them."""

    def __init__(self, kind: str, signals: list[Signal], cycle: LightCycle | None):
        self.kind, self.signals, self.cycle = kind, signals, cycle
        self.by_lane = {s.lane: s for s in signals}

    def state(self, signal: Signal, t: float) -> tuple[str, float]:
        """("green" | "yellow" | "red", seconds left) for a light; ("stop", inf) for a stop sign."""
        if signal.kind == "stop_sign":
            return "stop", float("inf")
        return self.cycle.state(signal.group, t)

    def must_stop(self, signal: Signal, t: float, gap: float, speed: float, length: float, stopped: bool) -> bool:
        """Whether a vehicle whose front is ``gap`` [m] before the line (< 0: past it) must stop there.
        ``stopped``: it has made its full stop at this stop sign."""
        state, left = self.state(signal, t)
        if state == "green":
            return False
        if state == "stop":
            return not stopped and gap > -0.5
        tail_gap = gap + TAIL * length  # [m] before the rear point crosses the line
        if tail_gap <= 0:
            return False  # through already
        if state == "yellow":
            clears = tail_gap < speed * (left - 0.2)  # through before red at the speed it has now
            if clears or (gap > 0 and speed ** 2 / (2 * max(gap - STOP_MARGIN, 0.1)) > B_AMBER):
                return False  # committed: going on beats braking hard
        return speed ** 2 / (2 * B_STOP) < tail_gap  # red, or an amber it would not clear: stop while the rear can stay back

    @staticmethod
    def stop_acceleration(gap: float, speed: float, free: float) -> float:
        """Acceleration [m/s^2] that brings a vehicle to rest ``STOP_MARGIN`` before the line: ``free`` (the
        vehicle's own choice) until braking at ``B_START`` is needed, then the constant deceleration that
        stops it there; crawling up to the line when (nearly) stopped short of it."""
        d = gap - STOP_MARGIN
        if d <= 0.3:
            return -min(B_STOP, speed / 0.1)
        need = speed ** 2 / (2 * d)
        if need < B_START:
            return min(free, 0.5 * (d - 0.3)) if speed < 0.5 else free
        return float(max(-need, -B_STOP))

    def obey(self, signal: Signal, t: float, gap: float, speed: float, length: float, stops_done: set[int],
             free: float) -> float:
        """The acceleration a vehicle whose front is ``gap`` [m] before ``signal``'s line may take: ``free`` (its
        own choice) unless it must stop there. A full stop at a stop sign is added to ``stops_done``, the ids of
        the signs where this vehicle has stopped."""
        if signal.kind == "stop_sign" and speed < STOPPED and 0 <= gap <= STOP_ZONE:
            stops_done.add(signal.id)
        if self.must_stop(signal, t, gap, speed, length, signal.id in stops_done):
            return self.stop_acceleration(gap, speed, free)
        return free

    def regulate(self, road, t: float, ego=None) -> None:
        """Apply the controls to highway-env's traffic after ``road.act()``: every NPC that must stop for its
        approach's light or sign brakes for the line. With lights, highway-env's right of way (``RegulatedRoad``,
        by lane priority) becomes: a vehicle inside the junction clears it first (left turns yield to the
        others there), then the approaches with green; an approach's priority never changes under a vehicle
        already in the junction, which would leave two of them yielding to each other for good."""
        if self.kind == "lights":
            green = {g for g in (0, 1) if self.cycle.state(g, t)[0] != "red"}
            for (a, b, i), lane in _junction_lanes(road.network):
                base = getattr(lane, "base_priority", None)
                if base is None:
                    base = lane.base_priority = lane.priority  # highway-env's: odd straight / right, even left turns
                lane.priority = (4 if base % 2 else 3) if a.startswith("ir") else (2 if int(a[1:]) % 2 in green else 0)
        for v in road.vehicles:
            if v is ego or getattr(v, "lane_index", None) not in self.by_lane:
                continue
            signal = self.by_lane[v.lane_index]
            gap = signal.s_line - v.lane.local_coordinates(v.position)[0] - v.LENGTH / 2
            if not hasattr(v, "stops_done"):
                v.stops_done = set()
            v.action = {**v.action, "acceleration": self.obey(signal, t, gap, v.speed, v.LENGTH, v.stops_done,
                                                              v.action["acceleration"])}


def _junction_lanes(network):
    """Incoming (``o<k>`` -> ``ir<k>``) and turning (``ir<k>`` -> ``il<j>``) lanes of the four-way junction:
    ((from, to, id), lane)."""
    for a, tos in network.graph.items():
        for b, lanes in tos.items():
            if a.startswith("ir") or (a.startswith("o") and b.startswith("ir")):
                for i, lane in enumerate(lanes):
                    yield (a, b, i), lane


def junction_signals(network, kind: str) -> list[Signal]:
    """The signals of ``kind`` ("lights" or "stop") at highway-env's four-way junction: one per incoming
    lane ``("o<k>", "ir<k>", 0)``; stop signs only on the minor road (approaches 0 and 2)."""
    out = []
    for corner in range(4):
        if kind == "stop" and corner % 2:
            continue
        key = (f"o{corner}", f"ir{corner}", 0)
        lane = network.get_lane(key)
        s = lane.length - STOP_LINE_BEFORE_END
        heading = float(lane.heading_at(s))
        w = lane.width_at(s) / 2
        right = np.array([-np.sin(heading), np.cos(heading)])
        c = lane.position(s, 0.0)
        out.append(Signal(len(out), "traffic_light" if kind == "lights" else "stop_sign", key, float(s), corner % 2,
                          np.array([c - w * right, c + w * right]), heading))
    return out


def make_controls(network, kind: str, rng: np.random.Generator) -> TrafficControls | None:
    """The junction's controls (None for ``priority``); the light timing is drawn from ``rng``."""
    if kind not in CONTROLS:
        raise ValueError(f"unknown junction control {kind!r}; choose from {', '.join(CONTROLS)}")
    if kind == "priority":
        return None
    green = float(rng.uniform(*GREEN_S))
    cycle = LightCycle(green, float(rng.uniform(0, 2 * (green + AMBER_S + ALL_RED_S)))) if kind == "lights" else None
    return TrafficControls(kind, junction_signals(network, kind), cycle)


# ---------------------------------------------------------------------------------------------- physical parts
HEAD_SIZE = (0.5, 1.5, 4.0)  # [m] depth, width, height of a light head (about 3x life size: readable at 128 x 64)
HEAD_Z = 5.2  # [m] height of a head's centre
LAMP = 1.2  # [m] side of a lamp
LAMP_STEP = 1.3  # [m] between the lamps' centres: red on top, amber, green at the bottom
LAMP_COLOURS = {"red": (40, 40, 255), "yellow": (20, 200, 255), "green": (90, 255, 60)}  # BGR, lit
LAMP_OFF = (45, 45, 45)
HOUSING = (30, 30, 30)
POLE = (0.25, 0.25)  # [m] cross-section
POLE_COLOUR = (110, 110, 110)
SIGN_Z = 2.4  # [m] centre of a stop sign's plate
SIGN_WIDTH = 1.1  # [m] across the octagon (a real one is 0.75-0.9)
SIGN_RED, SIGN_WHITE = (35, 30, 200), (235, 235, 235)
KERB_OFFSET = 1.4  # [m] poles stand this far right of the lane's edge
FAR_SIDE = 31.0  # [m] the far head stands this far beyond the stop line, across the junction


def light_heads(s: Signal) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """A light's two heads: (world xy [2], centre height, facing [2]); one at the stop line beside the lane,
    one across the junction, both facing the approaching traffic."""
    w = float(np.linalg.norm(s.line[1] - s.line[0])) / 2
    kerb = s.centre + s.right * (w + KERB_OFFSET)
    return [(kerb, HEAD_Z, -s.forward), (kerb + s.forward * FAR_SIDE + s.right * 0.5, HEAD_Z, -s.forward)]


def sign_position(s: Signal) -> np.ndarray:
    w = float(np.linalg.norm(s.line[1] - s.line[0])) / 2
    return s.centre + s.right * (w + KERB_OFFSET)


@dataclass(frozen=True)
class Part:
    """A solid cuboid of a signal: world xy centre [2], its bottom and top heights, yaw along ``facing``,
    (depth, width) and colour; ``lamps``: (lamp centre height, BGR) on the face towards ``facing``."""

    xy: np.ndarray
    z0: float
    z1: float
    facing: np.ndarray
    size: tuple[float, float]
    colour: tuple
    lamps: tuple = ()
    octagon: bool = False  # a stop sign's plate: a red octagon with a white rim on the facing side

    def box(self, to_global) -> tuple[np.ndarray, float, tuple[float, float, float]]:
        """The cuboid in the ``global`` frame: centre [3], yaw (its x axis along ``facing``), (depth, width, height)."""
        xy = to_global(self.xy)
        yaw = float(np.arctan2(-self.facing[1], self.facing[0]))  # world (y down) -> global direction
        return np.array([xy[0], xy[1], (self.z0 + self.z1) / 2]), yaw, (*self.size, self.z1 - self.z0)


def parts(controls: TrafficControls | None, t: float) -> list[Part]:
    """Everything a camera or the LiDAR sees of the controls at time ``t``: poles, heads, sign plates."""
    if controls is None:
        return []
    out = []
    for s in controls.signals:
        if s.kind == "traffic_light":
            state = controls.state(s, t)[0]
            for xy, z, facing in light_heads(s):
                lamps = tuple((z + dz, LAMP_COLOURS[name] if name == state else LAMP_OFF)
                              for name, dz in (("red", LAMP_STEP), ("yellow", 0.0), ("green", -LAMP_STEP)))
                out.append(Part(xy - facing * 0.4, 0.0, z - HEAD_SIZE[2] / 2, facing, POLE, POLE_COLOUR))
                out.append(Part(xy, z - HEAD_SIZE[2] / 2, z + HEAD_SIZE[2] / 2, facing, HEAD_SIZE[:2], HOUSING, lamps))
        else:
            xy, facing = sign_position(s), -s.forward
            out.append(Part(xy - facing * 0.1, 0.0, SIGN_Z - SIGN_WIDTH / 2, facing, POLE, POLE_COLOUR))
            out.append(Part(xy, SIGN_Z - SIGN_WIDTH / 2, SIGN_Z + SIGN_WIDTH / 2, facing, (0.05, SIGN_WIDTH), SIGN_RED,
                            octagon=True))
    return out


def stop_line_polygons(controls: TrafficControls | None, width: float = 0.4) -> list[np.ndarray]:
    """The painted stop lines, [4, 2] world polygons."""
    if controls is None:
        return []
    out = []
    for s in controls.signals:
        f = s.forward * width / 2
        out.append(np.array([s.line[0] - f, s.line[1] - f, s.line[1] + f, s.line[0] + f]))
    return out


def regulate(road, t: float, ego=None) -> None:
    """``TrafficControls.regulate`` for a road with controls (``road.traffic_controls``); nothing otherwise."""
    controls = getattr(road, "traffic_controls", None)
    if controls is not None:
        controls.regulate(road, t, ego)

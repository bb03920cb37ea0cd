"""The versioned route sets of ``echop drive``.

A route is a scenario of the synthetic world (``echop.synth.scenarios``: family, seed, traffic) plus what
makes it a closed-loop test: a length along the expert's route, a time limit, an optional scripted event
and the Bench2Drive abilities it exercises. Seeds start at ``SEED_BASE``, above every seed ``echop synth``
can use (scene seeds are below 2^30 x 1000 + 8), so no route is a training scene.

* ``v3`` (the default): ``v2`` plus 12 intersection routes with a junction control (``echop.synth.signals``),
  6 with traffic lights and 6 with a two-way stop on the ego's road, which carry Bench2Drive's Traffic_Signs
  ability (``signal_route``; candidates on which the expert fails are listed in ``V3_SKIPPED`` and left out).
  The expert succeeds on all 60 (``tests/test_signals.py`` drives two of the new ones).
* ``v2``: ``v1`` with the three routes on which the privileged expert fails replaced (``V2_REPLACED``),
  each by a new seed of its family and traffic on which the expert completes without an infraction: the expert
  succeeds on all 48 (``tests/test_closed_loop_drive.py`` drives the replacements, ``echop drive --routes v2
  --references expert`` all of them).
* ``v1``: 48 routes, 12 per family; half of the highway routes have a lead vehicle that brakes hard. The expert
  fails 3: highway-env's traffic jams the junction for good in ``intersection-03`` and ``intersection-06`` (the
  expert is blocked), and in ``merge-00`` an NPC in the lane beside the ego changes lanes into it.
* ``dev``: the first 2 routes of each family of the default set, then ``intersection-lights-00`` and
  ``intersection-stop-00`` (10 routes).
* ``demo``: the first route of each family of the default set, then ``intersection-lights-00`` (5 routes).

A JSON file with a list of route objects (the fields of ``Route``) is a route set too.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from ..errors import InputError
from ..synth.scenarios import FAMILIES
from ..synth.signals import CONTROLS

VERSION = "v3"  # the default route set
SEED_BASE = 10**13  # > any echop synth scene seed (< 2^30 * 1000 + MAX_ATTEMPTS)
PER_FAMILY = 12
MAX_LENGTH = {"intersection": 130.0, "roundabout": 160.0, "highway": 160.0, "merge": 160.0}  # [m]
# Traffic (echop synth's density multiplier) of the even / odd routes. highway-env's roundabout NPCs do not
# yield at the entries, so above ~1.2 its ring jams for good within a minute.
TRAFFIC = {"intersection": (1.5, 2.5), "roundabout": (0.8, 1.2), "highway": (1.5, 2.5), "merge": (1.5, 2.5)}
EVENTS = ("none", "lead_hard_brake")
ABILITY_OF_FAMILY = {"intersection": ["Merging"], "roundabout": ["Merging"], "highway": ["Overtaking"], "merge": ["Merging"]}


class RouteSetError(InputError):
    """An unknown route set or a malformed route; the message names it."""


@dataclass(frozen=True)
class Route:
    route_id: str
    family: str
    seed: int
    traffic: float = 2.0
    max_length: float = 150.0  # [m] of the expert's route, from the ego's start (shorter if the map ends)
    event: str = "none"
    event_time: float = 4.0  # [s]
    blocked_s: float = 20.0  # [s] stopped this long ends the route (Bench2Drive: 60 s on longer routes)
    deviation_m: float = 30.0  # [m] this far from the route ends it
    control: str = "priority"  # an intersection's traffic lights or stop signs (``echop.synth.signals``)

    def time_limit(self, length: float) -> float:
        """[s] 20 s plus the route at 3 m/s (Bench2Drive: 4000 ticks = 200 s for ~100 m routes)."""
        return 20.0 + length / 3.0

    def abilities(self, turn: str | None = None) -> list[str]:
        out = list(ABILITY_OF_FAMILY[self.family])
        if self.event == "lead_hard_brake":
            out.append("Emergency_Brake")
        if turn == "left" and self.family == "intersection":
            out.append("Give_Way")  # an unprotected left turn yields to oncoming traffic
        if self.control != "priority":
            out.append("Traffic_Signs")
        return out


def _route(family: str, k: int) -> Route:
    """Route k of a family: its seed, the traffic of its parity and, on odd highway routes, the hard-braking lead."""
    event = "lead_hard_brake" if family == "highway" and k % 2 == 1 else "none"
    return Route(f"{family}-{k:02d}", family, SEED_BASE + 1000 * FAMILIES.index(family) + k, traffic=TRAFFIC[family][k % 2],
                 max_length=MAX_LENGTH[family], event=event)


def _v1() -> list[Route]:
    return [_route(family, k) for family in FAMILIES for k in range(PER_FAMILY)]


# v1 route -> its v2 replacement: the next unused route number of the same family and traffic (parity) on which the
# expert succeeds (intersection-12 and -13, merge-12: each the first one tried)
V2_REPLACED = {"intersection-03": "intersection-13", "intersection-06": "intersection-12", "merge-00": "merge-12"}


def _v2() -> list[Route]:
    def replaced(r: Route) -> Route:
        new = V2_REPLACED.get(r.route_id)
        return r if new is None else _route(r.family, int(new.rsplit("-", 1)[1]))

    return [replaced(r) for r in _v1()]


SIGNAL_ROUTES = 6  # v3's routes per junction control (lights, stop signs)
# Their traffic, even / odd candidates: at 2.5 the queues at a red and the oncoming traffic of a left turn keep the
# expert stopped beyond the 20 s blocked test on most lit candidates (3 of the first 6 tried)
SIGNAL_TRAFFIC = (1.0, 1.5)
# v3 candidates on which the privileged expert does not succeed, left out (each the next number is taken instead)
# (lights-01: blocked behind a stopped queue; stop-05: an NPC of the priority road hits the ego crossing slowly)
V3_SKIPPED: dict[str, tuple[int, ...]] = {"lights": (1,), "stop": (5,)}


def signal_route(control: str, k: int) -> Route:
    """Candidate k of the intersection routes with ``control`` (lights or stop signs): seeds of their own,
    ``SIGNAL_TRAFFIC`` of k's parity."""
    c = CONTROLS.index(control)  # 1, 2: above the four families' seed blocks
    return Route(f"intersection-{control}-{k:02d}", "intersection", SEED_BASE + 1000 * (len(FAMILIES) - 1 + c) + k,
                 traffic=SIGNAL_TRAFFIC[k % 2], max_length=MAX_LENGTH["intersection"], control=control)


def _v3() -> list[Route]:
    """v2 and, per control, the first ``SIGNAL_ROUTES`` candidates not in ``V3_SKIPPED``; the signal routes
    follow v2's intersection routes, so that ``dev`` and ``demo`` (the first routes of each family) stay as they were."""
    extra = {c: [k for k in range(SIGNAL_ROUTES + len(V3_SKIPPED[c])) if k not in V3_SKIPPED[c]] for c in CONTROLS[1:]}
    routes = _v2()
    last = max(i for i, r in enumerate(routes) if r.family == "intersection")
    signal = [signal_route(c, k) for c in CONTROLS[1:] for k in extra[c]]
    return routes[: last + 1] + signal + routes[last + 1 :]


def _first(n: int, controls: tuple[str, ...] = ()) -> list[Route]:
    """The first n routes of each family of the default set (junctions under the priority rules), then the
    first route of each junction control in ``controls``."""
    routes = BUILTIN[VERSION]()
    plain = [r for family in FAMILIES for r in [q for q in routes if q.family == family and q.control == "priority"][:n]]
    return plain + [next(r for r in routes if r.control == c) for c in controls]


BUILTIN = {"v3": _v3, "v2": _v2, "v1": _v1, "dev": lambda: _first(2, ("lights", "stop")),
           "demo": lambda: _first(1, ("lights",))}


def validate_route(r: dict, where: str) -> Route:
    names = {f.name for f in fields(Route)}
    unknown = set(r) - names
    if unknown:
        raise RouteSetError(f"{where}: unknown field(s) {', '.join(sorted(unknown))}; a route has {', '.join(sorted(names))}")
    for key in ("route_id", "family", "seed"):
        if key not in r:
            raise RouteSetError(f"{where}: missing field {key!r}")
    if r["family"] not in FAMILIES:
        raise RouteSetError(f"{where}: unknown family {r['family']!r}; choose from {', '.join(FAMILIES)}")
    if r.get("event", "none") not in EVENTS:
        raise RouteSetError(f"{where}: unknown event {r['event']!r}; choose from {', '.join(EVENTS)}")
    control = r.get("control", "priority")
    if control not in CONTROLS or (control != "priority" and r["family"] != "intersection"):
        raise RouteSetError(f"{where}: control {control!r} is not one of {', '.join(CONTROLS)}, or not on an intersection route")
    if not isinstance(r["seed"], int) or r["seed"] < 0:
        raise RouteSetError(f"{where}: seed must be a non-negative integer (got {r['seed']!r})")
    for key, lo in (("traffic", 0.1), ("max_length", 20.0), ("blocked_s", 1.0), ("deviation_m", 1.0)):
        if key in r and not (isinstance(r[key], (int, float)) and r[key] >= lo):
            raise RouteSetError(f"{where}: {key} must be a number >= {lo} (got {r[key]!r})")
    return Route(**r)


def load_route_set(name: str) -> tuple[str, list[Route]]:
    """A built-in set by name or a JSON file; returns (name, routes)."""
    if name in BUILTIN:
        return name, BUILTIN[name]()
    path = Path(name)
    if not path.suffix == ".json":
        raise RouteSetError(f"unknown route set {name!r}; choose from {', '.join(BUILTIN)} or pass a .json file")
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise RouteSetError(f"route set file {path} does not exist") from None
    except (OSError, ValueError) as e:
        raise RouteSetError(f"route set file {path} is not readable JSON ({e})") from None
    if not isinstance(data, list) or not data or not all(isinstance(r, dict) for r in data):
        raise RouteSetError(f"route set file {path} must hold a non-empty JSON list of route objects")
    routes = [validate_route(r, f"{path} route {i}") for i, r in enumerate(data)]
    ids = [r.route_id for r in routes]
    if len(set(ids)) != len(ids):
        raise RouteSetError(f"route set file {path}: route_id values must be unique")
    return path.stem, routes


def digest(routes: list[Route]) -> str:
    """A hash of the route definitions, recorded with every result. ``control`` joined the fields after ``v2``;
    it enters the hash only where it is not the default, so the older sets keep their digests."""
    def fields_of(r: Route) -> dict:
        d = asdict(r)
        if d["control"] == "priority":
            del d["control"]
        return d

    return hashlib.sha256(json.dumps([fields_of(r) for r in routes], sort_keys=True).encode()).hexdigest()[:16]

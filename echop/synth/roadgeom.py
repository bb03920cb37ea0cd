"""Road-network geometry shared by the map writer, the renderer and the expert (``world`` frame).

highway-env describes lanes analytically (straight, circular and sine lanes). Here they become
polylines: centre lines, left/right boundaries, painted markings and the drivable surface. Where a lane's
end does not meet its successor's start (the roundabout's ring <-> exit junctions leave gaps of
5-8 m, spec closed_loop.md section 2.6) a *connector* lane is added: a cubic Hermite curve between the two
end poses, so that asphalt, the drivable area and the expert's route have no holes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import RoadNetwork
from shapely.geometry import LineString, Polygon
from shapely.ops import substring

LaneKey = tuple  # (from, to, id) for highway-env lanes, ("connector", n) for connectors

MARKING_WIDTH = 0.15  # [m]
DASH_LENGTH = 3.0  # [m]
DASH_PERIOD = 9.0  # [m]
MAX_CONNECTOR_GAP = 10.0  # [m]
MIN_CONNECTOR_GAP = 0.3  # [m]


@dataclass
class LaneGeom:
    """A lane as polylines in the world frame. ``center``/``left``/``right``: [K, 2]; ``heading``: [K]."""

    key: LaneKey
    center: np.ndarray
    heading: np.ndarray
    width: np.ndarray
    line_types: tuple[int, int]
    speed_limit: float
    successors: list[LaneKey] = field(default_factory=list)
    predecessors: list[LaneKey] = field(default_factory=list)

    @property
    def is_connector(self) -> bool:
        return self.key[0] == "connector"

    @property
    def left(self) -> np.ndarray:
        return self.center + _normal(self.heading) * (-self.width[:, None] / 2)

    @property
    def right(self) -> np.ndarray:
        return self.center + _normal(self.heading) * (self.width[:, None] / 2)

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.center, axis=0), axis=1).sum())

    def polygon(self) -> Polygon:
        return Polygon(np.concatenate([self.left, self.right[::-1]])).buffer(0)


def _normal(heading: np.ndarray) -> np.ndarray:
    """Unit vector to the right of travel in the y-down world frame: [K, 2]."""
    return np.stack([-np.sin(heading), np.cos(heading)], axis=-1)


def sample_lane(lane, step: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc-length samples of a highway-env lane: centre [K, 2], heading [K], width [K]."""
    if type(lane) is StraightLane:  # SineLane subclasses StraightLane but is curved
        s = np.array([0.0, lane.length])
    else:
        s = np.linspace(0.0, lane.length, max(2, int(np.ceil(lane.length / step)) + 1))
    center = np.array([lane.position(si, 0.0) for si in s])
    heading = np.array([lane.heading_at(si) for si in s])
    width = np.array([lane.width_at(si) for si in s])
    return center, np.unwrap(heading), width


def hermite(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float, n: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Hermite curve between two poses: points [n, 2] and headings [n]."""
    d = float(np.linalg.norm(p1 - p0))
    m0 = d * np.array([np.cos(h0), np.sin(h0)])
    m1 = d * np.array([np.cos(h1), np.sin(h1)])
    t = np.linspace(0.0, 1.0, n)[:, None]
    pts = (2 * t**3 - 3 * t**2 + 1) * p0 + (t**3 - 2 * t**2 + t) * m0 + (-2 * t**3 + 3 * t**2) * p1 + (t**3 - t**2) * m1
    der = (6 * t**2 - 6 * t) * p0 + (3 * t**2 - 4 * t + 1) * m0 + (-6 * t**2 + 6 * t) * p1 + (3 * t**2 - 2 * t) * m1
    return pts, np.unwrap(np.arctan2(der[:, 1], der[:, 0]))


def wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


class RoadGeometry:
    """All lanes (plus gap connectors) of a highway-env ``RoadNetwork`` as polylines, world frame."""

    def __init__(self, network: RoadNetwork, ped_crossings: list[np.ndarray] | None = None,
                 junction_edges: set[tuple[str, str]] = frozenset()):
        self.network = network
        self.junction_edges = set(junction_edges)  # (from, to) of lanes inside intersections / rings
        self.lanes: dict[LaneKey, LaneGeom] = {}
        for _from, tos in network.graph.items():
            for _to, lanes in tos.items():
                for i, lane in enumerate(lanes):
                    center, heading, width = sample_lane(lane)
                    self.lanes[(_from, _to, i)] = LaneGeom((_from, _to, i), center, heading, width,
                                                           tuple(lane.line_types), float(lane.speed_limit or 30.0))
        self.ped_crossings = [np.asarray(p, dtype=np.float64) for p in (ped_crossings or [])]
        self._link()

    def _link(self) -> None:
        """Successor lists; a connector is inserted wherever a successor starts off the lane's end."""
        n_conn = 0
        for key, geom in list(self.lanes.items()):
            _from, _to, _ = key
            for nxt_to, nxt_lanes in self.network.graph.get(_to, {}).items():
                for j in range(len(nxt_lanes)):
                    nkey = (_to, nxt_to, j)
                    nxt = self.lanes[nkey]
                    gap = float(np.linalg.norm(nxt.center[0] - geom.center[-1]))
                    dh = abs(float(wrap(nxt.heading[0] - geom.heading[-1])))
                    if dh > np.radians(60):
                        continue
                    if gap <= MIN_CONNECTOR_GAP:
                        geom.successors.append(nkey)
                        nxt.predecessors.append(key)
                    elif gap < MAX_CONNECTOR_GAP:
                        ahead = np.dot(nxt.center[0] - geom.center[-1],
                                       [np.cos(geom.heading[-1]), np.sin(geom.heading[-1])])
                        if ahead < 0.7 * gap:  # a successor beside the end (merge lanes), not after it
                            continue
                        pts, hdg = hermite(geom.center[-1], geom.heading[-1], nxt.center[0], nxt.heading[0])
                        ckey = ("connector", n_conn)
                        n_conn += 1
                        width = np.linspace(geom.width[-1], nxt.width[0], len(pts))
                        self.lanes[ckey] = LaneGeom(ckey, pts, hdg, width, (LineType.NONE, LineType.NONE),
                                                    min(geom.speed_limit, nxt.speed_limit), [nkey], [key])
                        geom.successors.append(ckey)
                        nxt.predecessors.append(ckey)

    # ------------------------------------------------------------------ surfaces
    def drivable_area(self, margin: float = 0.0):
        """Union of all lane and connector polygons (shapely, world frame), optionally grown by ``margin``."""
        union = shapely.union_all([g.polygon() for g in self.lanes.values()])
        return union.buffer(margin) if margin else union

    def bounds(self) -> tuple[float, float, float, float]:
        pts = np.concatenate([np.concatenate([g.left, g.right]) for g in self.lanes.values()])
        return float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max())

    # ------------------------------------------------------------------ painted lines
    def boundary_lines(self) -> list[tuple[np.ndarray, int, LaneKey, str]]:
        """Unique painted boundaries: (polyline [K, 2], line type, lane key, side 'left'|'right')."""
        seen: set = set()
        out = []
        for key, g in self.lanes.items():
            for side, line_type in zip(("left", "right"), g.line_types):
                if line_type == LineType.NONE:
                    continue
                line = g.left if side == "left" else g.right
                sig = tuple(sorted([tuple(np.round(line[0], 0)), tuple(np.round(line[-1], 0))])) + (
                    tuple(np.round(line[len(line) // 2], 0)),)
                if sig in seen:
                    continue
                seen.add(sig)
                out.append((line, int(line_type), key, side))
        return out

    def marking_polygons(self) -> list[np.ndarray]:
        """Painted lane markings as thin polygons [K, 2]: dashed for STRIPED lines, solid otherwise."""
        polys = []
        for line, line_type, _, _ in self.boundary_lines():
            ls = LineString(line)
            if line_type == LineType.STRIPED:
                starts = np.arange(0.0, max(ls.length - DASH_LENGTH, 0.0) + 1e-6, DASH_PERIOD)
                pieces = [substring(ls, s, s + DASH_LENGTH) for s in starts]
            else:
                pieces = [ls]
            for piece in pieces:
                if piece.length < 0.2:
                    continue
                poly = piece.buffer(MARKING_WIDTH / 2, cap_style="flat")
                if isinstance(poly, Polygon) and not poly.is_empty:
                    polys.append(np.asarray(poly.exterior.coords)[:-1])
        for crossing in self.ped_crossings:
            polys.extend(zebra_stripes(crossing))
        return polys

    def divider_kind(self, key: LaneKey, side: str) -> str:
        """'road_divider' when the lane across this boundary runs the other way, else 'lane_divider'."""
        g = self.lanes[key]
        line = LineString(g.left if side == "left" else g.right)
        mid = np.asarray(line.interpolate(0.5, normalized=True).coords[0])
        j = int(np.argmin(np.linalg.norm(g.center - mid, axis=1)))
        seg = np.asarray(line.interpolate(0.5, normalized=True).coords[0]) - np.asarray(line.interpolate(0.49, normalized=True).coords[0])
        heading = float(np.arctan2(seg[1], seg[0])) if np.linalg.norm(seg) > 1e-9 else float(g.heading[j])
        n = _normal(np.array([heading]))[0] * (-1.0 if side == "left" else 1.0)
        probe = shapely.Point(mid + 1.0 * n)
        for other in self.lanes.values():
            if other.key == key or other.is_connector:
                continue
            if other.polygon().contains(probe):
                k = int(np.argmin(np.linalg.norm(other.center - mid, axis=1)))
                if abs(float(wrap(other.heading[k] - heading))) > np.radians(120):
                    return "road_divider"
                return "lane_divider"
        return "road_edge"


def zebra_stripes(crossing: np.ndarray, stripe: float = 0.5) -> list[np.ndarray]:
    """Zebra stripes inside a rectangular crossing polygon [4, 2] whose first edge spans the road."""
    a, b, c, _ = crossing
    across = b - a
    along = c - b
    n = int(np.linalg.norm(across) // (2 * stripe))
    u = across / np.linalg.norm(across)
    stripes = []
    for k in range(n):
        p0 = a + u * (2 * k + 0.5) * stripe
        p1 = p0 + u * stripe
        stripes.append(np.array([p0, p1, p1 + along, p0 + along]))
    return stripes

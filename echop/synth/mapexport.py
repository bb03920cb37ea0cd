"""The nuScenes map expansion (version "1.3") and semantic-prior masks, built from highway-env networks.

Each location holds one family's road variants side by side (``Tile`` offsets), all in the ``global``
frame, so every scene of that family drives on the same map, as in real nuScenes. Layers written:
node/line/polygon, drivable_area, road_segment (junctions flagged ``is_intersection``), lane (+ its
arcline paths and connectivity), lane_connector (the gap connectors), lane_divider / road_divider
(classified by the direction of the lane across the line), ped_crossing, and at the junctions with
lights or stop signs (``signals``) stop_line (``stop_line_type`` TRAFFIC_LIGHT or STOP_SIGN) and
traffic_light (its line runs from the light head in the direction it faces, as the devkit draws it). The
remaining layers of the 17 the devkit loads are present and empty.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon

from .frames import Tile
from .roadgeom import RoadGeometry, wrap
from .scenarios import LOCATIONS, junction_edges, variant_networks
from .writer import token

# The devkit's BitMap hard-codes these semantic-prior file names per location.
PRIOR_MASKS = {
    "singapore-onenorth": "53992ee3023e5494b90c316c183be829",
    "singapore-hollandvillage": "37819e65e09e5547b8a3ceaefba56bb2",
    "singapore-queenstown": "93406b464a165eaba6d9de76ca09f5da",
    "boston-seaport": "36092f0b03a857c6a3403e25b4b7aab3",
}
MASK_RESOLUTION = 0.1  # [m/px], fixed by nuscenes.utils.map_mask.MapMask
MARGIN = 60.0  # [m] empty border around each tile
EMPTY_LAYERS = ("road_block", "walkway", "carpark_area")


@dataclass
class Placed:
    """One road variant placed in its location's canvas."""

    location: str
    variant: str
    family: str
    geometry: RoadGeometry
    tile: Tile
    signals: list = field(default_factory=list)  # signals.Signal of the tile's junction


@functools.lru_cache(maxsize=1)
def layout() -> tuple[dict[str, Placed], dict[str, tuple[float, float]]]:
    """Place every variant: variant -> Placed, and location -> canvas_edge (width, height) in metres."""
    placed: dict[str, Placed] = {}
    cursor = {loc: MARGIN for loc in PRIOR_MASKS}
    width = {loc: 2 * MARGIN for loc in PRIOR_MASKS}
    for variant, (family, network, crossings, signals) in variant_networks().items():
        geom = RoadGeometry(network, crossings, junction_edges(family, network))
        minx, miny, maxx, maxy = geom.bounds()
        loc = LOCATIONS[family]
        tile = Tile(ox=MARGIN - minx, oy=cursor[loc] + maxy)  # Y = oy - y spans [cursor, cursor + height]
        cursor[loc] += (maxy - miny) + 2 * MARGIN
        width[loc] = max(width[loc], maxx - minx + 2 * MARGIN)
        placed[variant] = Placed(loc, variant, family, geom, tile, signals)
    canvas = {loc: (float(np.ceil(width[loc])), float(np.ceil(max(cursor[loc], 2 * MARGIN)))) for loc in PRIOR_MASKS}
    return placed, canvas


class _Layers:
    """Accumulates the JSON layers of one location."""

    def __init__(self, location: str):
        self.loc = location
        self.d = {k: [] for k in ("node", "line", "polygon", "drivable_area", "road_segment", "lane", "ped_crossing",
                                  "lane_connector", "road_divider", "lane_divider", "stop_line", "traffic_light",
                                  *EMPTY_LAYERS)}
        self.d["arcline_path_3"] = {}
        self.d["connectivity"] = {}
        self.n_nodes = 0

    def nodes(self, pts: np.ndarray) -> list[str]:
        toks = []
        for x, y in pts:
            t = token(self.loc, "node", self.n_nodes)
            self.n_nodes += 1
            self.d["node"].append({"token": t, "x": round(float(x), 3), "y": round(float(y), 3)})
            toks.append(t)
        return toks

    def polygon(self, poly: Polygon, name: str) -> str:
        t = token(self.loc, "polygon", name)
        holes = [{"node_tokens": self.nodes(np.asarray(r.coords)[:-1])} for r in poly.interiors]
        self.d["polygon"].append({"token": t, "exterior_node_tokens": self.nodes(np.asarray(poly.exterior.coords)[:-1]),
                                  "holes": holes})
        return t

    def line(self, pts: np.ndarray, name: str) -> tuple[str, list[str]]:
        t = token(self.loc, "line", name)
        nodes = self.nodes(pts)
        self.d["line"].append({"token": t, "node_tokens": nodes})
        return t, nodes


def _polys(geom) -> list[Polygon]:
    geom = geom.buffer(0)
    return [g for g in (geom.geoms if isinstance(geom, MultiPolygon) else [geom]) if not g.is_empty]


def arcline_pieces(xy: np.ndarray, yaw: np.ndarray, max_len: float = 10.0) -> list[dict]:
    """Approximate a centre line (global) by constant-curvature arcline pieces, as in the devkit format."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    cuts = [0]
    for i in range(1, len(s)):
        if s[i] - s[cuts[-1]] >= max_len or i == len(s) - 1:
            cuts.append(i)
    pieces = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        length = float(s[b] - s[a])
        if length < 1e-3:
            continue
        kappa = float(wrap(yaw[b] - yaw[a])) / length
        start = [round(float(xy[a, 0]), 3), round(float(xy[a, 1]), 3), round(float(wrap(yaw[a])), 5)]
        end = [round(float(xy[b, 0]), 3), round(float(xy[b, 1]), 3), round(float(wrap(yaw[b])), 5)]
        if abs(kappa) < 1e-4:
            pieces.append({"start_pose": start, "end_pose": end, "shape": "LSR", "radius": 999.999,
                           "segment_length": [0.0, round(length, 4), 0.0]})
        else:
            pieces.append({"start_pose": start, "end_pose": end, "shape": "LSL" if kappa > 0 else "RSR",
                           "radius": round(1.0 / abs(kappa), 4), "segment_length": [round(length, 4), 0.0, 0.0]})
    return pieces


def map_expansion(location: str, placed: dict[str, Placed], canvas: tuple[float, float]) -> dict:
    """The map-expansion JSON of one location."""
    L = _Layers(location)
    for p in (p for p in placed.values() if p.location == location):
        g, tile = p.geometry, p.tile
        to_g = tile.to_global
        lane_tok = {key: token(location, p.variant, "lane", *key) for key in g.lanes}
        area = shapely.union_all([Polygon(to_g(np.asarray(q.exterior.coords))) for q in _polys(g.drivable_area())])
        da_tok = token(location, p.variant, "drivable_area")
        L.d["drivable_area"].append({"token": da_tok, "polygon_tokens": [
            L.polygon(q, f"{p.variant}/da/{i}") for i, q in enumerate(_polys(area))]})
        edges: dict[tuple, list] = {}
        for key, lane in g.lanes.items():
            if not lane.is_connector:
                edges.setdefault(key[:2], []).append(lane)
        seg_tok = {}
        for edge, lanes in edges.items():
            union = shapely.union_all([Polygon(to_g(np.concatenate([l.left, l.right[::-1]]))) for l in lanes])
            for i, q in enumerate(_polys(union)):
                t = token(location, p.variant, "road_segment", *edge, i)
                seg_tok.setdefault(edge, t)
                L.d["road_segment"].append({"token": t, "polygon_token": L.polygon(q, f"{p.variant}/seg/{edge}/{i}"),
                                            "is_intersection": edge in g.junction_edges, "drivable_area_token": da_tok})
        for key, lane in g.lanes.items():
            xy = to_g(lane.center)
            poly = _polys(Polygon(to_g(np.concatenate([lane.left, lane.right[::-1]]))))[0]
            ptok = L.polygon(poly, f"{p.variant}/lane/{key}")
            if lane.is_connector:
                L.d["lane_connector"].append({"token": lane_tok[key], "polygon_token": ptok})
            else:
                L.d["lane"].append({"token": lane_tok[key], "polygon_token": ptok, "lane_type": "CAR",
                                    "from_edge_line_token": None, "to_edge_line_token": None,
                                    "left_lane_divider_segments": [], "right_lane_divider_segments": []})
            L.d["arcline_path_3"][lane_tok[key]] = arcline_pieces(xy, -lane.heading)
            L.d["connectivity"][lane_tok[key]] = {"incoming": [lane_tok[k] for k in lane.predecessors],
                                                  "outgoing": [lane_tok[k] for k in lane.successors]}
        for i, (line, line_type, key, side) in enumerate(g.boundary_lines()):
            kind = g.divider_kind(key, side)
            if kind == "road_edge":
                continue
            ltok, nodes = L.line(to_g(line), f"{p.variant}/divider/{i}")
            t = token(location, p.variant, kind, i)
            if kind == "road_divider":
                L.d["road_divider"].append({"token": t, "line_token": ltok, "road_segment_token": seg_tok.get(key[:2], "")})
            else:
                stype = "DOUBLE_DASHED_WHITE" if line_type == 1 else "SINGLE_SOLID_WHITE"
                L.d["lane_divider"].append({"token": t, "line_token": ltok,
                                            "lane_divider_segments": [{"node_token": n, "segment_type": stype} for n in nodes]})
        for i, crossing in enumerate(g.ped_crossings):
            q = Polygon(to_g(crossing))
            L.d["ped_crossing"].append({"token": token(location, p.variant, "ped_crossing", i),
                                        "polygon_token": L.polygon(q, f"{p.variant}/ped/{i}"), "road_segment_token": ""})
        _signal_layers(L, p, seg_tok)
    return {"version": "1.3", "canvas_edge": list(canvas), **L.d}


def _signal_layers(L: _Layers, p: Placed, seg_tok: dict) -> None:
    """``stop_line`` and ``traffic_light`` records of a tile's signals (global frame)."""
    from .signals import LAMP_STEP, light_heads

    to_g = p.tile.to_global
    for s in p.signals:
        light_tokens = []
        if s.kind == "traffic_light":
            for h, (xy, z, facing) in enumerate(light_heads(s)):
                t = token(L.loc, p.variant, "traffic_light", s.id, h)
                a, b = to_g(np.array([xy, xy + 2.0 * facing]))
                ltok, _ = L.line(np.array([a, b]), f"{p.variant}/traffic_light/{s.id}/{h}")
                yaw = float(np.arctan2(b[1] - a[1], b[0] - a[0]))
                items = [{"color": colour, "shape": "CIRCLE", "to_road_block_tokens": [],
                          "rel_pos": {"tx": 0.0, "ty": 0.0, "tz": round(dz, 3), "rx": 0.0, "ry": 0.0, "rz": 0.0}}
                         for colour, dz in (("RED", LAMP_STEP), ("YELLOW", 0.0), ("GREEN", -LAMP_STEP))]
                L.d["traffic_light"].append({"token": t, "line_token": ltok, "traffic_light_type": "VERTICAL",
                                             "from_road_block_token": "", "items": items,
                                             "pose": {"tx": round(float(a[0]), 3), "ty": round(float(a[1]), 3),
                                                      "tz": round(z, 3), "rx": 0.0, "ry": 0.0, "rz": round(yaw, 5)}})
                light_tokens.append(t)
        fwd = s.forward * 0.2
        q = Polygon(to_g(np.array([s.line[0] - fwd, s.line[1] - fwd, s.line[1] + fwd, s.line[0] + fwd])))
        L.d["stop_line"].append({"token": token(L.loc, p.variant, "stop_line", s.id),
                                 "polygon_token": L.polygon(q, f"{p.variant}/stop_line/{s.id}"),
                                 "stop_line_type": "TRAFFIC_LIGHT" if s.kind == "traffic_light" else "STOP_SIGN",
                                 "ped_crossing_tokens": [], "traffic_light_tokens": light_tokens,
                                 "road_block_token": "", "road_segment_token": seg_tok.get(s.lane[:2], "")})


def write_maps(root: Path) -> dict[str, Placed]:
    """Write ``maps/expansion/<location>.json`` and ``maps/<hash>.png`` for all four locations."""
    placed, canvas = layout()
    (root / "maps" / "expansion").mkdir(parents=True, exist_ok=True)
    for location, mask_name in PRIOR_MASKS.items():
        with open(root / "maps" / "expansion" / f"{location}.json", "w") as f:
            json.dump(map_expansion(location, placed, canvas[location]), f, separators=(",", ":"))
        w_px, h_px = (int(np.ceil(c / MASK_RESOLUTION)) for c in canvas[location])
        mask = np.zeros((h_px, w_px), np.uint8)
        for p in (p for p in placed.values() if p.location == location):
            for q in _polys(p.geometry.drivable_area()):
                for ring, value in [(q.exterior, 255)] + [(r, 0) for r in q.interiors]:
                    xy = p.tile.to_global(np.asarray(ring.coords))
                    px = np.stack([xy[:, 0] / MASK_RESOLUTION, h_px - xy[:, 1] / MASK_RESOLUTION], axis=1)
                    cv2.fillPoly(mask, [np.round(px).astype(np.int32)], value)
        cv2.imwrite(str(root / "maps" / f"{mask_name}.png"), mask, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return placed


def map_records(log_tokens_by_location: dict[str, list[str]]) -> list[dict]:
    """The 4 ``map.json`` records (semantic priors), each listing its logs."""
    return [{"token": mask, "log_tokens": log_tokens_by_location.get(loc, []), "category": "semantic_prior",
             "filename": f"maps/{mask}.png"} for loc, mask in PRIOR_MASKS.items()]

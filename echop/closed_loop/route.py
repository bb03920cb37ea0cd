"""Routes and navigation commands, as Bench2Drive's agents see them (spec closed_loop.md sections 1.4, 2.7).

* ``downsample``: the leaderboard's sparse global plan (first and last point, every option change, else a
  point every 50 m).
* ``RoutePlanner``: the Zoo agents' ``RoutePlanner(4, 50)``: pops the points within 4 m, returns the next
  sparse point (``near_node``, ``near_command``); its position is the PID's target point.
* ``GeoReference``: CARLA's GPS <-> metric conversion and the Zoo's geo-reference solve.
* ``command_index``: the 6 -> 3 mapping into [right, left, straight] (the paper does not say which one
  EchoP used; spec 1.4 open question):

  ``roadoption`` (a, Bench2Drive agent default): LEFT / CHANGELANELEFT -> left, RIGHT / CHANGELANERIGHT ->
  right, the rest -> straight.
  ``target`` (b): the lateral offset of the route target point in the LiDAR frame, thresholded at +-2 m.
  ``horizon`` (``echop drive`` default): the route point that the ego reaches in 3 s at its current speed
  (at least 3 m ahead), thresholded at +-2 m. This is the training label's own definition (VAD: the final
  GT waypoint at 3 s, spec nuscenes_format.md 3.2) with the route in place of the future.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from ..labels import RoadOption, vad_command

EARTH_RADIUS_EQUA = 6378137.0
COMMAND_MAPPINGS = ("roadoption", "target", "horizon")


def lateral_to_index(point_lidar: np.ndarray) -> int:
    """Mappings (b) and ``horizon``: a point in the LiDAR frame (x right) -> the command index."""
    return vad_command(np.asarray(point_lidar, np.float64))


def downsample(points: np.ndarray, options: list[int], distance: float = 50.0) -> list[int]:
    """Indices of the leaderboard's sparse plan (``route_manipulation.downsample_route``): the first and
    last point, every point where the option changes (both sides of the change), else one every ``distance`` m."""
    keep, last = [0], points[0]
    for i in range(1, len(points) - 1):
        change = options[i] != options[i - 1] or options[i] != options[i + 1]
        if change or np.linalg.norm(points[i] - last) >= distance:
            keep.append(i)
            last = points[i]
    keep.append(len(points) - 1)
    return keep


class RoutePlanner:
    """The Zoo's ``RoutePlanner(min_distance=4, max_distance=50)`` on metric (x, y) route points."""

    def __init__(self, route: list[tuple[np.ndarray, int]], min_distance: float = 4.0, max_distance: float = 50.0):
        if len(route) < 1:
            raise ValueError("a route needs at least one point")
        self.route = deque((np.asarray(p, np.float64)[:2], int(c)) for p, c in route)
        self.min_distance, self.max_distance = min_distance, max_distance

    def run_step(self, position: np.ndarray) -> tuple[np.ndarray, int]:
        """Pop the points within ``min_distance`` of ``position``; return the next point and its option."""
        if len(self.route) == 1:
            return self.route[0]
        to_pop, farthest, cumulative = 0, -np.inf, 0.0
        for i in range(1, len(self.route)):
            if cumulative > self.max_distance:
                break
            cumulative += float(np.linalg.norm(self.route[i][0] - self.route[i - 1][0]))
            d = float(np.linalg.norm(self.route[i][0] - position[:2]))
            if d <= self.min_distance and d > farthest:
                farthest, to_pop = d, i
        for _ in range(to_pop):
            if len(self.route) > 2:
                self.route.popleft()
        return self.route[1]


class GeoReference:
    """CARLA's GPS <-> location conversion (Mercator, y down) around ``(lat_ref, lon_ref)``."""

    def __init__(self, lat_ref: float = 0.0, lon_ref: float = 0.0):
        self.lat_ref, self.lon_ref = lat_ref, lon_ref

    def to_location(self, gps) -> np.ndarray:
        lat, lon = float(gps[0]), float(gps[1])
        scale = math.cos(self.lat_ref * math.pi / 180.0)
        my = math.log(math.tan((lat + 90.0) * math.pi / 360.0)) * (EARTH_RADIUS_EQUA * scale)
        mx = lon * (math.pi * EARTH_RADIUS_EQUA * scale) / 180.0
        y = scale * EARTH_RADIUS_EQUA * math.log(math.tan((90.0 + self.lat_ref) * math.pi / 360.0)) - my
        x = mx - scale * self.lon_ref * math.pi * EARTH_RADIUS_EQUA / 180.0
        return np.array([x, y])

    def to_gps(self, xy) -> np.ndarray:
        """Inverse of ``to_location``: [lat, lon, 0]."""
        scale = math.cos(self.lat_ref * math.pi / 180.0)
        mx = float(xy[0]) + scale * self.lon_ref * math.pi * EARTH_RADIUS_EQUA / 180.0
        my = scale * EARTH_RADIUS_EQUA * math.log(math.tan((90.0 + self.lat_ref) * math.pi / 360.0)) - float(xy[1])
        lon = mx * 180.0 / (math.pi * EARTH_RADIUS_EQUA * scale)
        lat = math.atan(math.exp(my / (EARTH_RADIUS_EQUA * scale))) * 360.0 / math.pi - 90.0
        return np.array([lat, lon, 0.0])

    @staticmethod
    def solve(gps, location) -> "GeoReference":
        """The Zoo agents' ``_init``: the reference for which ``gps`` maps onto ``location`` (scipy fsolve)."""
        from scipy.optimize import fsolve

        def residual(ref):
            return GeoReference(*ref).to_location(gps) - np.asarray(location, np.float64)[:2]

        (lat_ref, lon_ref), *_ = fsolve(residual, [0.0, 0.0], full_output=True)  # the Zoo's initial guess
        geo = GeoReference(float(lat_ref), float(lon_ref))
        if np.linalg.norm(residual((geo.lat_ref, geo.lon_ref))) > 0.01:
            raise ValueError(f"no geo-reference maps GPS {list(gps)[:2]} onto location {list(location)[:2]}")
        return geo


def junction_options(heading: np.ndarray, junction: np.ndarray, threshold_deg: float = 30.0) -> list[int]:
    """RoadOptions of dense route points (spec 2.7): LANEFOLLOW outside junctions; each maximal junction span
    is RIGHT / LEFT / STRAIGHT by its heading change (``heading`` clockwise, as CARLA's and highway-env's)."""
    options = [int(RoadOption.LANEFOLLOW)] * len(heading)
    i = 0
    while i < len(heading):
        if not junction[i]:
            i += 1
            continue
        j = i
        while j + 1 < len(heading) and junction[j + 1]:
            j += 1
        turn = math.degrees(float(heading[j] - heading[i]))  # unwrapped headings
        option = RoadOption.RIGHT if turn > threshold_deg else RoadOption.LEFT if turn < -threshold_deg else RoadOption.STRAIGHT
        options[i : j + 1] = [int(option)] * (j + 1 - i)
        i = j + 1
    return options


"""Six-camera renderer: a perspective-correct polygon rasteriser (numpy + OpenCV), ``global`` frame in.

Every surface is a planar polygon in the global frame: the asphalt of each lane, painted markings, zebra
crossings, vehicle shadows, and the five visible-side faces of each vehicle cuboid (plus windows and
lights). A polygon is transformed with exactly the camera calibration written to
``calibrated_sensor.json``, clipped against the near plane (Sutherland-Hodgman), projected with the
pinhole intrinsics and filled. Straight edges stay straight under a pinhole projection, so the result is
exact for planar polygons. Occlusion is painter's order: sky and off-road ground, then road surfaces,
then vehicles and the poles, light heads and stop signs of a junction's controls (``signals.parts``) far
to near (convex, non-intersecting boxes on flat ground, so this ordering is exact up to degenerate
overlaps). A light head shows its current state: the lit lamp bright, the others dark. A parallel instance-id buffer yields each box's visible fraction (nuScenes'
``visibility``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
from shapely.geometry import Polygon, box

from . import signals
from .frames import Calibration
from .roadgeom import RoadGeometry

NEAR = 0.3  # [m] near clipping plane
FAR_CULL = 160.0  # [m] road polygons farther than this from the camera are skipped


@dataclass(frozen=True)
class Style:
    """Per-scene appearance (colours are BGR, 0-255)."""

    sky_top: tuple
    sky_horizon: tuple
    ground: tuple
    asphalt: tuple
    marking: tuple
    tint: tuple  # per-channel multiplier: colour temperature of the light
    sun: tuple  # unit vector towards the sun, global frame
    ambient: float
    noise_sigma: float
    haze: float  # [m] fog distance
    jpeg_quality: int


def make_style(rng: np.random.Generator) -> Style:
    """Random but plausible weather, time of day and road wear for one scene."""
    elev, azim = np.radians(rng.uniform(15, 70)), rng.uniform(0, 2 * np.pi)
    grey = rng.uniform(70, 110)
    return Style(
        sky_top=tuple(float(c) for c in (rng.uniform(150, 230), rng.uniform(110, 170), rng.uniform(60, 120))),
        sky_horizon=tuple(float(c) for c in rng.uniform(190, 245, size=3)),
        ground=tuple(float(c) for c in (rng.uniform(40, 90), rng.uniform(90, 140), rng.uniform(60, 110))),
        asphalt=tuple(float(grey + rng.uniform(-6, 6)) for _ in range(3)),
        marking=tuple(float(c) for c in rng.uniform(215, 250, size=3)),
        tint=tuple(float(c) for c in rng.uniform(0.85, 1.15, size=3)),
        sun=(float(np.cos(elev) * np.cos(azim)), float(np.cos(elev) * np.sin(azim)), float(np.sin(elev))),
        ambient=float(rng.uniform(0.35, 0.55)),
        noise_sigma=float(rng.uniform(1.5, 5.0)),
        haze=float(rng.uniform(250, 700)),
        jpeg_quality=int(rng.integers(82, 95)),
    )


@dataclass
class BoxState:
    """A vehicle to draw: global centre [3] (z = half height), yaw, (length, width, height), paint BGR, id."""

    center: np.ndarray
    yaw: float
    size: tuple[float, float, float]
    paint: tuple[int, int, int]
    instance: int


class Prop(NamedTuple):
    """A signal part to draw (``signals.Part`` in the global frame): its cuboid, whether it is a stop sign's
    plate (drawn as its octagons only), and the details just off its front and back faces: (polygon [K, 3]
    global, BGR), the lamps or the octagons."""

    box: BoxState
    plate: bool
    front: list
    back: list


def box_corners(center: np.ndarray, yaw: float, size: tuple[float, float, float]) -> np.ndarray:
    """[8, 3] corners: bottom face (front-left, front-right, rear-right, rear-left), then the top face."""
    l, w, h = size
    x = np.array([1, 1, -1, -1]) * l / 2
    y = np.array([1, -1, -1, 1]) * w / 2
    c, s = np.cos(yaw), np.sin(yaw)
    xy = np.stack([c * x - s * y, s * x + c * y], axis=1) + center[:2]
    z0 = center[2] - h / 2
    bottom = np.concatenate([xy, np.full((4, 1), z0)], axis=1)
    top = np.concatenate([xy, np.full((4, 1), z0 + h)], axis=1)
    return np.concatenate([bottom, top])


# Faces of a cuboid as corner indices, counter-clockwise seen from outside (so that the cross product of the
# first two edges is the outward normal), and their names. The side faces run (bottom a, bottom b, top b, top a).
FACES = {"front": (1, 0, 4, 5), "right": (2, 1, 5, 6), "rear": (3, 2, 6, 7), "left": (0, 3, 7, 4), "top": (4, 7, 6, 5)}


def clip_near(poly: np.ndarray, near: float = NEAR) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon [K, 3] to z >= near."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if len(out) >= 3 else np.zeros((0, 3))


class CameraRenderer:
    """Renders one scene's cameras. Static road polygons are prepared once per scene."""

    def __init__(self, geometry: RoadGeometry, to_global, rig: dict[str, Calibration], style: Style,
                 controls: signals.TrafficControls | None = None):
        self.rig = {k: v for k, v in rig.items() if v.intrinsic is not None}
        self.style = style
        self.to_global, self.controls = to_global, controls
        self._props: dict[tuple, list[Prop]] = {}  # the signal parts per combination of light states
        tint = np.array(style.tint)
        self.tint = tint
        polys, colours = [], []
        for g in geometry.lanes.values():
            polys.append(to_global(np.concatenate([g.left, g.right[::-1]])))
            colours.append(style.asphalt)
        for p in geometry.marking_polygons() + signals.stop_line_polygons(controls):
            polys.append(to_global(p))
            colours.append(style.marking)
        # Split long polygons (a 1.4 km straight lane) so culling and clipping work on local pieces.
        self.polys, self.colours = [], []
        for p, c in zip(polys, colours):
            for piece in _split(p, 40.0):
                self.polys.append(np.concatenate([piece, np.zeros((len(piece), 1))], axis=1))
                self.colours.append(np.array(c) * tint)
        self.offsets = np.cumsum([0] + [len(p) for p in self.polys])
        self.vertices = np.concatenate(self.polys)  # [V, 3] global
        self.centroids = np.array([p.mean(axis=0) for p in self.polys])
        self.backgrounds = {ch: self._background(cal) for ch, cal in self.rig.items()}

    def _background(self, cal: Calibration) -> np.ndarray:
        """Sky gradient above and hazy off-road ground below the horizon, from the camera's mounting."""
        s = self.style
        H, W = cal.height, cal.width
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(cal.intrinsic).T
        R = cal.sensor_to_ego()[:3, :3]
        d = rays @ R.T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        dz = d[..., 2]
        height = cal.translation[2]
        sky_w = np.clip(dz / 0.5, 0, 1)[..., None] ** 0.6
        sky = (1 - sky_w) * np.array(s.sky_horizon) + sky_w * np.array(s.sky_top)
        dist = np.where(dz < 0, height / np.maximum(-dz, 1e-6), np.inf)
        fog = (1 - np.exp(-dist / s.haze))[..., None]
        ground = (1 - fog) * np.array(s.ground) + fog * np.array(s.sky_horizon)
        img = np.where((dz < 0)[..., None], ground, sky) * self.tint
        return np.clip(img, 0, 255).astype(np.uint8)

    def _fog(self, colour: np.ndarray, dist: float) -> np.ndarray:
        f = 1 - np.exp(-dist / self.style.haze)
        return (1 - f) * colour + f * np.array(self.style.sky_horizon) * self.tint

    def render(self, channel: str, ego_to_global: np.ndarray, boxes: list[BoxState],
               time_s: float = 0.0) -> tuple[np.ndarray, dict[int, float]]:
        """One image (H x W x 3, BGR, uint8) and the visible fraction of every box that projects into it;
        ``time_s``: the simulation time of the junction's light states."""
        cal = self.rig[channel]
        K = cal.intrinsic
        cam_to_global = ego_to_global @ cal.sensor_to_ego()
        g2c = np.linalg.inv(cam_to_global)
        R, t = g2c[:3, :3], g2c[:3, 3]
        cam_pos = cam_to_global[:3, 3]
        img = self.backgrounds[channel].copy()
        H, W = img.shape[:2]

        def draw(poly_cam: np.ndarray, colour, target=img):
            if poly_cam[:, 2].min() < NEAR:
                poly_cam = clip_near(poly_cam)
                if len(poly_cam) == 0:
                    return None
            uv = poly_cam[:, :2] / poly_cam[:, 2:3] * K[[0, 1], [0, 1]] + K[:2, 2]
            pts = np.round(np.clip(uv, -1e5, 1e5) * 4).astype(np.int32)  # 2 bits of sub-pixel precision
            cv2.fillPoly(target, [pts], colour, lineType=cv2.LINE_8, shift=2)
            return uv

        # Road surfaces and markings.
        dist = np.linalg.norm(self.centroids[:, :2] - cam_pos[:2], axis=1)
        verts_cam = self.vertices @ R.T + t
        for i in np.nonzero(dist < FAR_CULL)[0]:
            p = verts_cam[self.offsets[i] : self.offsets[i + 1]]
            if p[:, 2].max() < NEAR or _outside_frustum(p, K, W, H):
                continue
            draw(p, tuple(float(c) for c in self._fog(self.colours[i], dist[i])))

        # Vehicle shadows, then the vehicles far to near.
        order = sorted(boxes, key=lambda b: -np.linalg.norm(b.center - cam_pos))
        sun = np.array(self.style.sun)
        for b in order:
            fp = box_corners(b.center, b.yaw, (b.size[0] + 0.3, b.size[1] + 0.3, b.size[2]))[:4]
            fp[:, 2] = 0.0
            fp[:, :2] -= sun[:2] / max(sun[2], 0.3) * 0.15 * b.size[2]
            draw(fp @ R.T + t, tuple(float(c) for c in np.array(self.style.asphalt) * 0.45 * self.tint))
        ids = np.zeros((H, W), np.uint16)
        hulls: dict[int, float] = {}
        image_box = box(0, 0, W, H)
        things = [(np.linalg.norm(b.center - cam_pos), b, None) for b in boxes] + \
                 [(np.linalg.norm(p.box.center - cam_pos), p.box, p) for p in self._signal_props(time_s)]
        for dist_b, b, prop in sorted(things, key=lambda x: -x[0]):
            if dist_b > FAR_CULL:
                continue
            corners = box_corners(b.center, b.yaw, b.size)
            cc = corners @ R.T + t
            if cc[:, 2].max() < NEAR or _outside_frustum(cc, K, W, H):
                continue
            paint = np.array(b.paint, dtype=np.float64)
            projected = []
            for name, idx in FACES.items():
                face = corners[list(idx)]
                normal = np.cross(face[1] - face[0], face[3] - face[0])
                if np.dot(normal, face[0] - cam_pos) >= 0:
                    continue  # back face
                normal /= np.linalg.norm(normal)
                shade = self.style.ambient + (1 - self.style.ambient) * max(0.0, float(normal @ sun))
                if prop is not None:  # a light head, a pole or a sign: its lamps and plates glow unshaded
                    if not prop.plate:
                        draw(face @ R.T + t, tuple(float(c) for c in np.clip(self._fog(paint * shade * self.tint, dist_b), 0, 255)))
                        draw(face @ R.T + t, 0, target=ids)
                    for detail, dcol in (prop.front if name == "front" else prop.back if name == "rear" else []):
                        draw(detail @ R.T + t, tuple(float(c) for c in np.clip(self._fog(np.array(dcol) * self.tint, dist_b), 0, 255)))
                        draw(detail @ R.T + t, 0, target=ids)
                    continue
                colour = tuple(float(c) for c in np.clip(self._fog(paint * shade * self.tint, dist_b), 0, 255))
                uv = draw(face @ R.T + t, colour)
                if uv is None:
                    continue
                projected.append(uv)
                draw(face @ R.T + t, b.instance, target=ids)
                for detail, dcol in _face_details(name, face):
                    draw(detail @ R.T + t, tuple(float(c) for c in np.array(dcol) * shade * self.tint))
            if projected:
                hull = Polygon(cv2.convexHull(np.concatenate(projected).astype(np.float32))[:, 0, :])
                hulls[b.instance] = float(hull.intersection(image_box).area) if hull.is_valid else 0.0
        counts = np.bincount(ids.ravel(), minlength=max(hulls, default=0) + 1)
        visible = {i: min(1.0, counts[i] / a) if a > 1.0 else 0.0 for i, a in hulls.items()}
        return img, visible

    def _signal_props(self, time_s: float) -> list[Prop]:
        """The junction's signal parts at ``time_s``, built once per combination of light states."""
        if self.controls is None:
            return []
        key = tuple(self.controls.state(s, time_s)[0] for s in self.controls.signals)
        if key not in self._props:
            self._props[key] = [self._prop(p) for p in signals.parts(self.controls, time_s)]
        return self._props[key]

    def _prop(self, part: signals.Part) -> Prop:
        """A signal part in the global frame, with its lamps or octagons."""
        centre, yaw, size = part.box(self.to_global)
        b = BoxState(centre, yaw, size, part.colour, 0)
        f, xy, (depth, width, _) = np.array([np.cos(yaw), np.sin(yaw)]), centre[:2], size
        side = np.array([-f[1], f[0]])  # to the left, seen from behind the face

        def plate(centre_z, half, n, sign, offset):
            """A regular n-gon (n = 4: a square lamp) on the front (sign 1) or back (-1) face."""
            a = np.pi / n + (np.arange(n) * 2 * np.pi / n) * sign
            r = half / np.cos(np.pi / n)
            u, v = r * np.cos(a), r * np.sin(a)
            base = np.array([*(xy + sign * f * (depth / 2 + offset)), centre_z])
            return base + u[:, None] * np.array([*side, 0.0]) * -sign + v[:, None] * np.array([0.0, 0.0, 1.0])

        zc = (part.z0 + part.z1) / 2
        if part.octagon:
            half = width / 2
            front = [(plate(zc, half, 8, 1, 0.01), signals.SIGN_WHITE), (plate(zc, 0.85 * half, 8, 1, 0.02), signals.SIGN_RED)]
            return Prop(b, True, front, [(plate(zc, half, 8, -1, 0.01), signals.POLE_COLOUR)])
        return Prop(b, False, [(plate(z, signals.LAMP / 2, 4, 1, 0.01), c) for z, c in part.lamps], [])

    def finish(self, img: np.ndarray, seed: int) -> bytes:
        """Sensor noise and JPEG encoding (deterministic for a given ``seed``)."""
        cv2.setRNGSeed(seed % 2_147_483_647)
        noise = np.zeros(img.shape, np.int16)
        cv2.randn(noise, 0, self.style.noise_sigma)
        noisy = cv2.add(img.astype(np.int16), noise, dtype=cv2.CV_16S)
        out = np.clip(noisy, 0, 255).astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, self.style.jpeg_quality])
        assert ok
        return buf.tobytes()


def _face_details(name: str, face: np.ndarray) -> list[tuple[np.ndarray, tuple]]:
    """Windows on the sides, head/tail lights: they make orientation visible. ``face`` is [4, 3] with
    corners (bottom a, bottom b, top b, top a)."""
    if name == "top":
        return []
    a, b, tb, ta = face
    up = ta - a
    along = b - a

    def quad(u0, u1, v0, v1):
        return np.array([a + along * u0 + up * v0, a + along * u1 + up * v0, a + along * u1 + up * v1, a + along * u0 + up * v1])

    out = [(quad(0.08, 0.92, 0.6, 0.9), (60, 45, 35))]  # glass
    if name == "front":
        out += [(quad(0.05, 0.2, 0.3, 0.42), (200, 240, 250)), (quad(0.8, 0.95, 0.3, 0.42), (200, 240, 250))]
    elif name == "rear":
        out += [(quad(0.05, 0.2, 0.3, 0.42), (30, 30, 200)), (quad(0.8, 0.95, 0.3, 0.42), (30, 30, 200))]
    return out


def _outside_frustum(p: np.ndarray, K: np.ndarray, W: int, H: int) -> bool:
    """True when all points lie on the outer side of one of the four side planes of the view frustum."""
    z = np.maximum(p[:, 2], 1e-6)
    front = p[:, 2] > NEAR
    if not front.any():
        return True
    x = (p[:, 0] * K[0, 0] / z + K[0, 2])
    y = (p[:, 1] * K[1, 1] / z + K[1, 2])
    if front.all():
        return bool((x < 0).all() or (x > W).all() or (y < 0).all() or (y > H).all())
    return False


def _split(poly: np.ndarray, max_len: float) -> list[np.ndarray]:
    """Cut a long thin polygon [K, 2] into convex-hull-free pieces no longer than ``max_len`` (shapely)."""
    shape = Polygon(poly).buffer(0)
    minx, miny, maxx, maxy = shape.bounds
    if max(maxx - minx, maxy - miny) <= max_len or shape.is_empty:
        return [np.asarray(g.exterior.coords)[:-1] for g in getattr(shape, "geoms", [shape]) if not g.is_empty]
    pieces = []
    nx, ny = int(np.ceil((maxx - minx) / max_len)), int(np.ceil((maxy - miny) / max_len))
    for i in range(nx):
        for j in range(ny):
            cell = box(minx + i * max_len, miny + j * max_len, minx + (i + 1) * max_len, miny + (j + 1) * max_len)
            part = shape.intersection(cell)
            for g in getattr(part, "geoms", [part]):
                if isinstance(g, Polygon) and not g.is_empty and g.area > 1e-3:
                    pieces.append(np.asarray(g.exterior.coords)[:-1])
    return pieces


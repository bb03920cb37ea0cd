"""Frames of a driven route for a GIF: a top-down BEV (lanes, route, vehicles, the plan, and the stop lines and
light heads of a junction in their current state) beside the front camera."""

from __future__ import annotations

import cv2
import numpy as np

from ..synth.signals import LAMP_COLOURS, SIGN_RED, light_heads, sign_position
from .sim import Episode

PX_PER_M = 4.0
BEV_SIZE = 288  # px: 72 m x 72 m around the ego


def _to_px(world: np.ndarray, ego: np.ndarray, heading: float) -> np.ndarray:
    """World points -> BEV pixels, ego-centred with its heading up."""
    d = np.asarray(world, np.float64) - ego
    c, s = np.cos(heading), np.sin(heading)
    fwd = d[..., 0] * c + d[..., 1] * s
    right = -d[..., 0] * s + d[..., 1] * c
    return np.stack([BEV_SIZE / 2 + right * PX_PER_M, BEV_SIZE * 0.65 - fwd * PX_PER_M], -1)


def _poly(img, pts, colour, filled=True):
    p = np.round(pts * 4).astype(np.int32)
    if filled:
        cv2.fillPoly(img, [p], colour, lineType=cv2.LINE_AA, shift=2)
    else:
        cv2.polylines(img, [p], False, colour, 2, lineType=cv2.LINE_AA, shift=2)


def frame(ep: Episode, plan_lidar: np.ndarray | None, title: str, command: str | None) -> np.ndarray:
    """One RGB frame [H, W, 3]: BEV on the left, CAM_FRONT on the right, a caption on top."""
    ego, h = ep.ego.position, ep.ego.heading
    bev = np.full((BEV_SIZE, BEV_SIZE, 3), (40, 70, 50), np.uint8)
    for g in ep.geometry.lanes.values():
        if np.min(np.linalg.norm(g.center - ego, axis=1)) < 60:
            _poly(bev, _to_px(np.concatenate([g.left, g.right[::-1]]), ego, h), (90, 90, 90))
    _poly(bev, _to_px(ep.dense, ego, h), (80, 160, 230), filled=False)
    light = _draw_signals(bev, ep, ego, h)
    for v in ep.road.vehicles[1:]:
        if np.linalg.norm(v.position - ego) < 60:
            _poly(bev, _to_px(v.polygon()[:4], ego, h), (200, 200, 60) if not v.crashed else (230, 60, 60))
    _poly(bev, _to_px(ep.ego.polygon()[:4], ego, h), (240, 240, 240))
    if plan_lidar is not None:
        T = ep.lidar_to_global(ep.tick)
        g = plan_lidar @ T[:2, :2].T + T[:2, 3]
        world = np.stack([g[:, 0] - ep.tile.ox, ep.tile.oy - g[:, 1]], -1)
        px = _to_px(world, ego, h)
        for p in px:
            cv2.circle(bev, tuple(int(round(c)) for c in p), 3, (255, 80, 200), -1, lineType=cv2.LINE_AA)
    img, _ = ep.renderer.render("CAM_FRONT", ep.ego_pose(ep.tick)[2], ep.boxes(), ep.t)
    cam = cv2.cvtColor(cv2.resize(img, (int(BEV_SIZE * img.shape[1] / img.shape[0]), BEV_SIZE)), cv2.COLOR_BGR2RGB)
    out = np.concatenate([bev, cam], axis=1)
    caption = f"{title}  t={ep.t:4.1f}s  v={ep.ego.speed:4.1f}m/s" + (f"  light={light}" if light else "") + \
              f"  RC={ep.rc.percentage:5.1f}%  collisions={len(ep.collisions.events)}" + (f"  cmd={command}" if command else "")
    bar = np.zeros((22, out.shape[1], 3), np.uint8)
    cv2.putText(bar, caption, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([bar, out], axis=0)


def _draw_signals(bev: np.ndarray, ep: Episode, ego: np.ndarray, h: float) -> str | None:
    """Stop lines and light heads (RGB) in their state at ``ep.t``; returns the state on the ego's route."""
    controls, mine = ep.world.controls, None
    if controls is None:
        return None
    for s in controls.signals:
        state = controls.state(s, ep.t)[0]
        rgb = tuple(reversed(LAMP_COLOURS[state] if state in LAMP_COLOURS else SIGN_RED))
        a, b = (tuple(int(round(c)) for c in p) for p in _to_px(s.line, ego, h))
        cv2.line(bev, a, b, rgb, 3, lineType=cv2.LINE_AA)
        for xy in [x for x, _, _ in light_heads(s)] if s.kind == "traffic_light" else [sign_position(s)]:
            cv2.circle(bev, tuple(int(round(c)) for c in _to_px(xy, ego, h)), 4, rgb, -1, lineType=cv2.LINE_AA)
        if s.lane in ep.world.route:
            mine = state
    return mine


def save_gif(frames: list[np.ndarray], path, fps: float = 2.0) -> None:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0, optimize=True)

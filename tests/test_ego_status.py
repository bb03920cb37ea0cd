"""The ego status pinned field by field: the 18-float can_bus and the 9-float ego_lcf_feat of one known drive,
worked out by hand from the path and the definitions of spec nuscenes_format.md sections 3.4-3.5, against
each of the four builders: ``echop prepare`` reading a synthetic scene through the devkit, ``echop drive``
(the simulator's state), the Bench2Drive agent (GNSS, IMU and speedometer in CARLA's left-handed frame) and
the Bench2Drive reader (its anno files).

The drive, of the ego's origin (the rear axle) in the nuScenes ``global`` frame: 6 s straight at heading
0.3 rad, accelerating at 1 m/s^2 from 6 m/s; then 5 s of a **left** turn at 12 m/s and +0.25 rad/s; then a
**right** turn at -0.25 rad/s. Sign convention, stated once: the global frame is right-handed with z up, so
a left turn is a positive yaw rate, a positive lateral (centripetal) acceleration in the ego frame (y left)
and, as the devkit's CAN bus README defines ``steeranglefeedback``, a positive steering angle.

The can_bus, field by field (what the info holds; then what the dataset makes of it):
    [0:3] rear-axle position, global; [3:7] ego -> global rotation quaternion (w, x, y, z);
    [7:10] acceleration, ego frame (longitudinal, lateral = v * yaw rate, 9.81); [10:13] rotation rate, ego
    frame (0, 0, yaw rate); [13:16] velocity, ego frame (v, 0, 0); [16], [17]: 0 in the info, the heading in
    radians in [0, 2pi) and in degrees once the dataset overwrites them (with [0:3] the ego pose's position and
    [3:7] its rotation), and the temporal deltas of [0:3] and [17] within a queue.
The ego_lcf_feat: (vx, vy) = v (cos, sin)(yaw + pi/2) with v = |displacement over 0.5 s| / 0.5 and the
*global* yaw (VAD's quirk), (ax, ay) = can_bus[7:9], the yaw rate over the last 0.5 s, length 4.084, width
1.85, v0 = the CAN speed, curvature = 2 * steering / 2.588 (its sign flipped in Singapore, VAD's quirk).
"""

from __future__ import annotations

import gzip
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from echop.data.infos import EGO_LENGTH, EGO_WIDTH, STEER_RATIO, lcf_vector
from echop.synth.frames import EGO_CENTER_TO_REAR_AXLE, pose_matrix

from tests.test_bench2drive import _agent, _Location, _Transform, agent_module, weights  # noqa: F401 (fixtures)

PSI0, V0, ACCEL = 0.3, 6.0, 1.0  # straight: heading [rad], initial speed [m/s], acceleration [m/s^2]
T_LEFT, T_RIGHT, T_END = 6.0, 11.0, 16.5  # [s] the left turn starts, the right turn starts, the drive ends
V_TURN, W_TURN = V0 + ACCEL * T_LEFT, 0.25  # 12 m/s through both turns, at +-0.25 rad/s
STEER_TURN = 0.06  # [rad] front-wheel angle in the turns (> 0 left)
KEYFRAMES = 28  # the synthetic scene's keyframes at 1.5 + 0.5 k s: 1.5 ... 15 s
CHECKED = {"straight": 3.0, "left turn": 8.5, "right turn": 14.0}  # [s] keyframes whose last 0.5 s lie in one segment


def _arc(p: np.ndarray, psi: float, v: float, w: float, tau: float) -> tuple[np.ndarray, float]:
    """Position and heading after ``tau`` s on a circle at speed ``v`` and yaw rate ``w`` (> 0: left)."""
    psi1 = psi + w * tau
    return p + v / w * np.array([math.sin(psi1) - math.sin(psi), math.cos(psi) - math.cos(psi1)]), psi1


def state(t: float, p0: np.ndarray) -> tuple[np.ndarray, float, float, float, float, float]:
    """The drive at ``t`` [s]: rear-axle position [2] and heading (global), speed, longitudinal acceleration,
    yaw rate and front-wheel angle (> 0 left)."""
    if t <= T_LEFT:
        s = V0 * t + ACCEL * t * t / 2
        return p0 + s * np.array([math.cos(PSI0), math.sin(PSI0)]), PSI0, V0 + ACCEL * t, ACCEL, 0.0, 0.0
    p1, psi1 = state(T_LEFT, p0)[:2]
    if t <= T_RIGHT:
        return (*_arc(p1, psi1, V_TURN, W_TURN, t - T_LEFT), V_TURN, 0.0, W_TURN, STEER_TURN)
    p2, psi2 = _arc(p1, psi1, V_TURN, W_TURN, T_RIGHT - T_LEFT)
    return (*_arc(p2, psi2, V_TURN, -W_TURN, t - T_RIGHT), V_TURN, 0.0, -W_TURN, -STEER_TURN)


def in_world(times: np.ndarray, p0: np.ndarray, tile) -> tuple[np.ndarray, ...]:
    """The drive at ``times`` as the synthetic world logs its ego: box centre [T, 2] and heading [T] in the
    ``world`` frame of ``tile`` (y down, so headings are clockwise), speed, acceleration, front-wheel angle
    (> 0 right)."""
    states = [state(t, p0) for t in times]
    centre = np.array([p + EGO_CENTER_TO_REAR_AXLE * np.array([math.cos(psi), math.sin(psi)]) for p, psi, *_ in states])
    world = np.stack([centre[:, 0] - tile.ox, tile.oy - centre[:, 1]], 1)
    speed, accel, steer = (np.array([s[i] for s in states]) for i in (2, 3, 5))
    return world, -np.array([s[1] for s in states]), speed, accel, -steer


def expected(t: float, p0: np.ndarray, next_message: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """can_bus [18] (as an info holds it) and ego_lcf_feat [9] at ``t``, from the definitions. ``next_message``:
    the CAN messages' spacing, where the converter reads acceleration, rotation rate and velocity from the
    message after the chosen one (VAD's quirk; 0: the live builders' single state)."""
    p, psi, v, _, _, steer = state(t, p0)
    _, _, vn, an, wn, _ = state(t + next_message, p0)
    p_prev, psi_prev = state(t - 0.5, p0)[:2]
    can = np.array([p[0], p[1], 0.0, math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2),
                    an, vn * wn, 9.81, 0.0, 0.0, wn, vn, 0.0, 0.0, 0.0, 0.0])
    speed = float(np.linalg.norm(p - p_prev)) / 0.5
    lcf = np.array([speed * math.cos(psi + math.pi / 2), speed * math.sin(psi + math.pi / 2), an, vn * wn,
                    (psi - psi_prev) / 0.5, 4.084, 1.85, v, 2 * STEER_RATIO * steer / 2.588])
    return can, lcf


def assert_status(can: np.ndarray, lcf: np.ndarray, want_can: np.ndarray, want_lcf: np.ndarray, where: str) -> None:
    """Each field on its own, named, so that a failure says which one and where."""
    fields = {"translation [0:3]": (slice(0, 3), 2e-3), "rotation [3:7]": (slice(3, 7), 1e-6),
              "acceleration [7:10]": (slice(7, 10), 1e-4), "rotation rate [10:13]": (slice(10, 13), 1e-4),
              "velocity [13:16]": (slice(13, 16), 1e-4), "yaw [16:18]": (slice(16, 18), 1e-6)}
    for name, (sl, tol) in fields.items():
        np.testing.assert_allclose(np.asarray(can, np.float64)[sl], want_can[sl], atol=tol, err_msg=f"{where}: can_bus {name}")
    for i, name in enumerate(("vx", "vy", "ax", "ay", "yaw rate", "length", "width", "v0", "curvature")):
        assert float(lcf[i]) == pytest.approx(want_lcf[i], abs=2e-4), f"{where}: ego_lcf_feat {name}"


def test_the_drive_turns_left_then_right_with_the_stated_signs():
    """The hand-made values themselves: a left turn has a positive yaw rate, lateral acceleration and curvature."""
    p0 = np.zeros(2)
    for name, t in CHECKED.items():
        can, lcf = expected(t, p0)
        sign = {"straight": 0, "left turn": 1, "right turn": -1}[name]
        assert np.sign(can[12]) == np.sign(lcf[4]) == np.sign(can[8]) == np.sign(lcf[8]) == sign, name
    can, lcf = expected(CHECKED["left turn"], p0)
    assert can[12] == lcf[4] == pytest.approx(0.25) and can[8] == pytest.approx(12 * 0.25)
    # the chord of 0.5 s on the circle of radius 12 / 0.25 = 48 m, over 0.5 s
    assert math.hypot(lcf[0], lcf[1]) == pytest.approx(2 * 48 * math.sin(0.25 * 0.5 / 2) / 0.5)
    _, lcf = expected(CHECKED["straight"], p0)
    assert math.hypot(lcf[0], lcf[1]) == pytest.approx(V0 + ACCEL * (3.0 - 0.25))  # the mean speed over 2.5-3 s
    assert (EGO_LENGTH, EGO_WIDTH) == (4.084, 1.85)


# ------------------------------------------------------------------------------------------ nuScenes (devkit)
@pytest.fixture(scope="module")
def drive_scene(tmp_path_factory):
    """One synthetic scene written by the world's own writer with the drive in place of the simulated ego,
    read back through the devkit by ``echop prepare``: (infos, the drive's start in the global frame)."""
    import echop.synth.generate as gen
    from echop.data.infos import load_infos
    from echop.data.prepare import prepare
    from echop.synth.mapexport import layout
    from echop.synth.roadgeom import RoadGeometry
    from echop.synth.simulate import SceneLog

    start = {}

    def drive(world, seed, duration, disturbances=()):
        t = layout()[0][world.variant].tile
        start["p0"] = p0 = t.to_global(np.array([100.0, 0.0]))
        dt = 0.02  # the pose messages' spacing: every message falls on a logged step
        pos, heading, speed, accel, steer = in_world(np.arange(0.0, T_END + 1e-9, dt), p0, t)
        return SceneLog(family="highway", variant=world.variant, seed=seed, dt=dt, ego_pos=pos, ego_heading=heading,
                        ego_speed=speed, ego_accel=accel, ego_steer=steer, agents={}, route_progress=100.0,
                        goal_distance=100.0, ego_crashed=False, offroad_steps=0,
                        geometry=RoadGeometry(world.road.network, world.ped_crossings, world.junction_edges))

    root = tmp_path_factory.mktemp("ego_status") / "nuscenes"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(gen, "simulate", drive)
        summary = gen.generate(gen.SynthConfig(out=str(root), scenes=1, keyframes=KEYFRAMES, width=32, height=18,
                                               families=("highway",), workers=1))
    paths = prepare(str(root), summary["version"], str(root.parent / "infos.pkl"), ("train",), log=lambda *_: None)
    infos, _ = load_infos(paths["train"], str(root))
    assert infos[0]["map_location"] == "boston-seaport"  # no Singapore sign flip of the curvature here
    return infos, start["p0"]


def test_devkit_infos_hold_the_drives_ego_status(drive_scene):
    from echop.data.dataset import DataConfig, PlanningDataset, absolute_can_bus

    infos, p0 = drive_scene
    ds = PlanningDataset(infos, DataConfig(), train=False)
    for name, t in CHECKED.items():
        k = round((t - 1.5) / 0.5)
        info = infos[k]
        can, lcf = expected(t, p0, next_message=0.02)  # the converter's next pose message, 20 ms later
        assert_status(info["can_bus"], info["gt_ego_lcf_feat"], can, lcf, f"devkit, {name}")
        # What the dataset reads (spec 3.5): the ego pose in [0:3] and [3:7], the heading in [16] and [17] ...
        psi = state(t, p0)[1]
        absolute = absolute_can_bus(info)
        np.testing.assert_allclose(absolute[:7], can[:7], atol=2e-3, err_msg=f"{name}: can_bus [0:7] from the ego pose")
        assert (absolute[16], absolute[17]) == pytest.approx((psi, math.degrees(psi)), abs=1e-6), name
        # ... and the deltas within a queue: the global displacement and the heading change in degrees.
        deltas = ds.queue_can_bus([k - 1, k])
        p_prev, psi_prev = state(t - 0.5, p0)[:2]
        np.testing.assert_allclose(deltas[1, :2], state(t, p0)[0] - p_prev, atol=1e-3, err_msg=name)
        assert deltas[1, 17] == pytest.approx(math.degrees(psi - psi_prev), abs=1e-5) and deltas[0, 17] == 0.0
    # VAD's scene-start fallback: no previous sample, so v comes from the displacement to the next one.
    first = infos[0]["gt_ego_lcf_feat"]
    p_a, p_b = state(1.5, p0)[0], state(2.0, p0)[0]
    assert math.hypot(first[0], first[1]) == pytest.approx(np.linalg.norm(p_b - p_a) / 0.5, abs=1e-4)


def test_vads_singapore_quirk_flips_the_curvature_only():
    pose = {"translation": [10.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
    prev = {"translation": [5.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
    can = np.zeros(18)
    boston = lcf_vector(pose, prev, can, 10.0, 0.9, "boston-seaport")
    singapore = lcf_vector(pose, prev, can, 10.0, 0.9, "singapore-onenorth")
    assert boston[8] == pytest.approx(2 * 0.9 / 2.588) and singapore[8] == pytest.approx(-boston[8])
    assert np.array_equal(boston[:8], singapore[:8])
    assert lcf_vector(pose, prev, can, 10.0, None, "boston-seaport")[8] == 0.0  # no CAN: curvature 0


# ------------------------------------------------------------------------------------------ echop drive
def test_the_closed_loops_frames_give_the_same_ego_status():
    """``ModelPolicy.frame_info`` on a simulator episode whose logged ego state is the drive's (10 Hz ticks)."""
    import cv2

    from echop.closed_loop.agents import ModelPolicy
    from echop.closed_loop.routes import SEED_BASE, Route
    from echop.closed_loop.sim import Episode
    from echop.data.infos import CAMERAS

    ep = Episode(Route("ego-status", "highway", SEED_BASE + 9001, traffic=1.0, max_length=60.0), (32, 18))
    assert ep.location == "boston-seaport"
    p0 = ep.tile.to_global(np.array([100.0, 0.0]))
    jpeg = cv2.imencode(".jpg", np.zeros((18, 32, 3), np.uint8))[1].tobytes()
    for name, t in CHECKED.items():
        tick = round(t * 10)
        pos, heading, speed, accel, steer = in_world(np.arange(tick + 1) / 10, p0, ep.tile)
        ep.log.update(pos=list(pos), heading=list(heading), speed=list(speed), accel=list(accel), steer=list(steer))
        ep.tick = tick
        info = ModelPolicy.frame_info(SimpleNamespace(blank={c: jpeg for c in CAMERAS}), ep, command=2)
        assert_status(info["can_bus"], info["gt_ego_lcf_feat"], *expected(t, p0), f"echop drive, {name}")


# ------------------------------------------------------------------------------------------ Bench2Drive agent
def test_the_bench2drive_agent_reads_the_same_ego_status_from_gnss_imu_and_speed(agent_module, weights, tmp_path,
                                                                                monkeypatch):
    """The agent at 20 Hz along the drive: GNSS (CARLA's left-handed location y = -global y), the IMU
    (compass 0 = north, clockwise; gyroscope z > 0 clockwise; accelerometer x forward), the speedometer, and
    its last control's steer (> 0 right). ``plan_from_infos`` is replaced to keep the info it was given."""
    from echop.closed_loop.route import GeoReference

    m = agent_module
    p0 = np.array([100.0, 50.0])
    geo = GeoReference(0.0, 0.0)
    carla = lambda p: (float(p[0]), float(-p[1]))  # noqa: E731 - global -> CARLA world
    route = [state(s, p0)[0] for s in np.arange(0.0, T_END, 1.0)]
    agent, conf = _agent(m, weights, tmp_path, monkeypatch, {})
    agent.set_global_plan([({"lat": g[0], "lon": g[1], "z": 0.0}, 4) for g in (geo.to_gps(carla(p)) for p in route)],
                          [(_Transform(_Location(*carla(p))), 4) for p in route])
    agent.setup(conf)
    seen, steer_now = [], [0.0]
    monkeypatch.setattr(m, "plan_from_infos", lambda model, cfg, infos: (seen.append(infos[-1]), np.zeros((6, 2)))[1])
    agent.pid = SimpleNamespace(control=lambda plan, speed, target: (-steer_now[0], 0.0, 0.0, {}))  # CARLA: > 0 right
    frame = np.zeros((8, 8, 4), np.uint8)
    checks = {round(t * m.HZ): name for name, t in CHECKED.items()}
    for tick in range(max(checks) + 1):
        t = tick / m.HZ
        p, psi, v, a, w, steer_now[0] = state(t, p0)
        imu = np.array([a, -v * w, 9.81, 0.0, 0.0, -w, math.pi / 2 - psi])  # left-handed: a left turn is gyro z < 0
        data = {cam: (tick, frame) for cam in m.CAMERAS} | {"GPS": (tick, geo.to_gps(carla(p))), "IMU": (tick, imu),
                                                             "SPEED": (tick, {"speed": v})}
        seen.clear()
        agent.run_step(data, t)
        if tick in checks:  # the steer it reports is its control of the tick before: the same within a segment
            info = seen[-1]
            assert_status(info["can_bus"], info["gt_ego_lcf_feat"], *expected(t, p0), f"agent, {checks[tick]}")


# ------------------------------------------------------------------------------------------ Bench2Drive reader
def test_the_bench2drive_reader_reads_the_same_ego_status_from_anno_files(tmp_path):
    """A clip of the drive at 10 Hz in CARLA's frames (world, ego and LiDAR left-handed: y right), with the anno's
    ``speed``, world ``acceleration``, ``angular_velocity`` (deg/s, z > 0 clockwise) and ``steer`` (> 0 right)."""
    from echop.data.bench2drive import clip_infos

    p0 = np.array([100.0, 50.0])
    clip = tmp_path / "Route" / "Town01_Route1_Weather1"
    (clip / "anno").mkdir(parents=True)
    flip = np.diag([1.0, -1.0, 1.0, 1.0])  # right-handed <-> CARLA's left-handed (y mirrored)
    l2e = np.eye(4)  # CARLA's LiDAR has the ego's axes
    l2e[:3, 3] = (-0.39, 0.0, 1.84)
    cams = {cam: {"cam2ego": np.eye(4).tolist(), "intrinsic": np.eye(3).tolist()}
            for cam in ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")}
    for i in range(round(T_END * 10)):
        p, psi, v, a, w, steer = state(i / 10, p0)
        e2w = flip @ pose_matrix(p, psi) @ flip  # CARLA ego -> CARLA world
        fwd, left = e2w[:3, 0], -e2w[:3, 1]
        anno = {"speed": v, "acceleration": (a * fwd + v * w * left).tolist(), "angular_velocity": [0.0, 0.0, -math.degrees(w)],
                "steer": -steer, "command_near": 4,
                "sensors": {"LIDAR_TOP": {"world2lidar": np.linalg.inv(e2w @ l2e).tolist(), "lidar2ego": l2e.tolist()}, **cams}}
        with gzip.open(clip / "anno" / f"{i:05d}.json.gz", "wt") as f:
            json.dump(anno, f)
    infos = clip_infos(clip)
    for name, t in CHECKED.items():
        info = infos[round(t / 0.5)]
        assert info["timestamp"] == round(t * 1e6)
        assert_status(info["can_bus"], info["gt_ego_lcf_feat"], *expected(t, p0), f"Bench2Drive reader, {name}")

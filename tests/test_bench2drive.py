"""The Bench2Drive agent without CARLA (fake ``carla`` and leaderboard modules, sensor data rendered from a
synthetic scene), and the reader of Bench2Drive's training data on a hand-built clip."""

from __future__ import annotations

import gzip
import importlib
import json
import math
import sys
import types

import cv2
import numpy as np
import pytest
import torch
from pyquaternion import Quaternion

from echop.closed_loop.route import GeoReference
from echop.closed_loop.routes import SEED_BASE, Route
from echop.closed_loop.sim import Episode
from echop.synth.frames import Calibration, Tile, pose_matrix
from echop.synth.render import CameraRenderer, make_style


# ------------------------------------------------------------------------------------------ fake CARLA
class VehicleControl:
    def __init__(self, throttle=0.0, steer=0.0, brake=0.0):
        self.throttle, self.steer, self.brake = throttle, steer, brake


class _Location:
    def __init__(self, x, y, z=0.0):
        self.x, self.y, self.z = x, y, z


class _Transform:
    def __init__(self, location):
        self.location = location


class _AutonomousAgent:
    """The leaderboard base class as far as the agent uses it."""

    def __init__(self, carla_host="localhost", carla_port=2000, debug=False):
        self.setup_called = False

    def set_global_plan(self, global_plan_gps, global_plan_world_coord):
        self._global_plan, self._global_plan_world_coord = global_plan_gps, global_plan_world_coord

    def get_metric_info(self):
        return {"acceleration": [0.0, 0.0, 0.0], "angular_velocity": [0.0, 0.0, 0.0], "forward_vector": [1.0, 0.0, 0.0],
                "right_vector": [0.0, 1.0, 0.0], "location": [0.0, 0.0, 0.0], "rotation": [0.0, 0.0, 0.0]}


@pytest.fixture()
def agent_module(monkeypatch):
    carla = types.ModuleType("carla")
    carla.VehicleControl = VehicleControl
    aa = types.ModuleType("leaderboard.autoagents.autonomous_agent")
    aa.AutonomousAgent = _AutonomousAgent
    aa.Track = types.SimpleNamespace(SENSORS="SENSORS", MAP="MAP")
    for name, mod in {"carla": carla, "leaderboard": types.ModuleType("leaderboard"),
                      "leaderboard.autoagents": types.ModuleType("leaderboard.autoagents"),
                      "leaderboard.autoagents.autonomous_agent": aa}.items():
        monkeypatch.setitem(sys.modules, name, mod)
    import echop.closed_loop.bench2drive_agent as m

    m = importlib.reload(m)
    assert m.AutonomousAgent is _AutonomousAgent
    yield m
    monkeypatch.undo()
    importlib.reload(m)


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """A tiny EchoP as a .safetensors weights file (random weights)."""
    from safetensors.torch import save_file

    from echop.checkpoint import build_model
    from echop.config import load, to_dict

    torch.manual_seed(0)
    cfg = load("tiny", None, [])
    model = build_model(cfg)
    path = tmp_path_factory.mktemp("b2d") / "tiny.safetensors"
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path),
              metadata={"format": "echop-weights", "config": json.dumps(to_dict(cfg))})
    return path


class Scene:
    """A synthetic highway seen through the agent's own rig: BGRA 1600 x 900 frames, GPS, IMU, speed."""

    def __init__(self, m, speed: float, stopped_lead: bool = False):
        self.m = m
        self.ep = Episode(Route("b2d", "highway", SEED_BASE + 9100, traffic=1.0, max_length=100.0), (320, 180))
        self.geo = GeoReference(0.0, 0.0)
        self.speed = speed
        rig = {}
        for cam, (s2l, K) in m.camera_calibrations().items():
            s2e = m.lidar_to_ego() @ s2l
            rig[cam] = Calibration(cam, tuple(s2e[:3, 3]), tuple(Quaternion(matrix=s2e[:3, :3], atol=1e-9).elements), K,
                                   m.CAMERA_W, m.CAMERA_H)
        self.renderer = CameraRenderer(self.ep.geometry, self.ep.tile.to_global, rig, make_style(np.random.default_rng(0)))
        ego = self.ep.ego
        if stopped_lead:  # an NPC stopped 9 m ahead in the ego's lane
            lead = self.ep.road.vehicles[1]
            lead.position = ego.position + 9.0 * np.array([math.cos(ego.heading), math.sin(ego.heading)])
            lead.heading, lead.speed = ego.heading, 0.0

    def plan(self):
        gps = [({"lat": g[0], "lon": g[1], "z": 0.0}, opt) for g, opt in
               ((self.geo.to_gps(p), o) for p, o in self.ep.sparse)]
        world = [(_Transform(_Location(*p)), o) for p, o in self.ep.sparse]
        return gps, world

    def sensors(self, tick: int) -> dict:
        ego = self.ep.ego
        f = np.array([math.cos(ego.heading), math.sin(ego.heading)])
        centre = ego.position + self.speed * tick / self.m.HZ * f
        e2g = pose_matrix(self.ep.tile.to_global(centre), Tile.yaw(ego.heading))
        boxes = self.ep.boxes()
        data = {}
        for cam in self.renderer.rig:
            img, _ = self.renderer.render(cam, e2g, boxes)
            data[cam] = (tick, cv2.cvtColor(img, cv2.COLOR_BGR2BGRA))
        data["GPS"] = (tick, self.geo.to_gps(centre))
        data["IMU"] = (tick, np.array([0.0, 0.0, 9.81, 0.0, 0.0, 0.0, ego.heading + math.pi / 2]))
        data["SPEED"] = (tick, {"speed": self.speed})
        return data


def _agent(m, weights, tmp_path, monkeypatch, options: dict, scene: Scene | None = None):
    """The agent as the evaluator starts it: constructed, given the route's plan, set up; plus its conf string."""
    monkeypatch.setenv("SAVE_PATH", str(tmp_path / "save"))
    opts = tmp_path / "agent.json"
    opts.write_text(json.dumps(options))
    agent = getattr(m, m.get_entry_point())("localhost", 2000)
    conf = f"{opts}+{weights}+route_0"
    if scene is not None:
        agent.set_global_plan(*scene.plan())
        agent.setup(conf)
    return agent, conf


def test_sensors_are_the_bench2drive_rig_and_pass_the_leaderboards_checks(agent_module, weights, tmp_path, monkeypatch):
    m = agent_module
    agent, conf = _agent(m, weights, tmp_path, monkeypatch, {})
    agent.setup(conf)
    sensors = agent.sensors()
    ids = [s["id"] for s in sensors]
    assert len(set(ids)) == len(ids) and agent.track == "SENSORS"
    kinds = [s["type"] for s in sensors]
    assert kinds.count("sensor.camera.rgb") == 6 and kinds.count("sensor.other.gnss") == 1 and kinds.count("sensor.other.imu") == 1
    assert all(math.dist((s.get("x", 0), s.get("y", 0), s.get("z", 0)), (0, 0, 0)) <= 3.0 for s in sensors)
    assert {s["id"]: s["fov"] for s in sensors if "fov" in s}["CAM_BACK"] == 110
    cal = m.camera_calibrations()
    for cam, point, (u, v) in (("CAM_FRONT", (0.0, 20.0, -0.24), (800, 450)), ("CAM_BACK", (0.0, -30.0, -0.24), (800, 450)),
                               ("CAM_FRONT_RIGHT", (0.55 + 20 * math.sin(math.radians(55)), 0.66 + 20 * math.cos(math.radians(55)), -0.24),
                                (800, 450))):  # on each camera's optical axis (mounts in the LiDAR frame: CARLA y, x + 0.39)
        s2l, K = cal[cam]
        p = np.linalg.inv(s2l) @ np.array([*point, 1.0])  # LiDAR (x right, y forward) -> camera
        uv = K @ p[:3] / p[2]
        assert uv[:2] == pytest.approx([u, v], abs=0.5), cam
    assert K[0, 0] == pytest.approx(1142.5, abs=0.1) and cal["CAM_BACK"][1][0, 0] == pytest.approx(560.2, abs=0.1)


def test_a_straight_road_steers_straight_and_a_stopped_lead_vehicle_brakes(agent_module, weights, tmp_path, monkeypatch):
    m = agent_module
    scene = Scene(m, speed=8.0)
    agent, _ = _agent(m, weights, tmp_path, monkeypatch, {"planner": "constant_velocity"}, scene)
    controls = [agent.run_step(scene.sensors(t), t / m.HZ) for t in range(25)]
    assert all(isinstance(c, VehicleControl) for c in controls)
    assert max(abs(c.steer) for c in controls[-5:]) < 0.05
    assert agent.last["command"] == 2 and agent.last["plan"][-1] == pytest.approx([0.0, 24.0], abs=0.3)
    stopped = Scene(m, speed=0.0, stopped_lead=True)
    agent, _ = _agent(m, weights, tmp_path, monkeypatch, {"planner": "constant_velocity"}, stopped)
    c = [agent.run_step(stopped.sensors(t), t / m.HZ) for t in range(3)][-1]
    assert (c.brake, c.throttle) == (1.0, 0.0)


def test_the_network_runs_end_to_end_and_writes_metric_info(agent_module, weights, tmp_path, monkeypatch):
    m = agent_module
    scene = Scene(m, speed=8.0)
    agent, _ = _agent(m, weights, tmp_path, monkeypatch, {"command": "roadoption"}, scene)
    seen = {}
    real = m.plan_from_infos

    def spy(model, cfg, infos):
        seen["infos"] = infos
        return real(model, cfg, infos)

    monkeypatch.setattr(m, "plan_from_infos", spy)
    for t in range(12):
        c = agent.run_step(scene.sensors(t), t / m.HZ)
        assert -1 <= c.steer <= 1 and 0 <= c.throttle <= 0.75 and c.brake in (0.0, 1.0)
    infos = seen["infos"]
    assert [i["frame_idx"] for i in infos] == [1, 11]  # the queue: frames 0.5 s apart
    jpeg = infos[-1]["cams"]["CAM_FRONT"]["jpeg"]
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (900, 1600, 3) and len(jpeg) < 200_000  # JPEG quality 20
    assert infos[-1]["can_bus"][13] == pytest.approx(8.0) and infos[-1]["gt_ego_fut_cmd"].tolist() == [0, 0, 1]
    assert infos[-1]["gt_ego_his_trajs"] == pytest.approx(np.array([[0.0, 4.0], [0.0, 4.0]]), abs=1e-4)
    agent.destroy()
    info = json.loads((tmp_path / "save" / "route_0" / "metric_info.json").read_text())
    assert len(info) == 12 and set(info["0"]) >= {"acceleration", "angular_velocity", "forward_vector"}


def test_bad_agent_options_are_named(agent_module, weights, tmp_path, monkeypatch):
    m = agent_module
    agent, conf = _agent(m, weights, tmp_path, monkeypatch, {"comand": "target"})
    with pytest.raises(ValueError, match="comand"):
        agent.setup(conf)


# ------------------------------------------------------------------------------------------ training data
def _clip(root, frames: int = 40, speed: float = 5.0, turn_at: int | None = None):
    """A hand-built Bench2Drive clip in CARLA's frames, all left-handed as CARLA records them (world x forward
    along the road, y right, z up; the ego, the LiDAR and each camera x forward, y right, z up): the ego drives
    +x at ``speed``; a car 10 m ahead drives the same; one truck stands 6 m to the right, unseen by the LiDAR.
    ``command_near`` is LANEFOLLOW (4), LEFT (1) from frame ``turn_at``."""
    clip = root / "HardBreakRoute" / "Town12_Route7_Weather3"
    (clip / "anno").mkdir(parents=True)
    l2e = np.eye(4)  # the LiDAR's axes are the ego's
    l2e[:3, 3] = (-0.39, 0.0, 1.84)
    cv2ego = np.eye(3)  # the front camera looks forward: its (Unreal) axes are the ego's
    K = np.array([[114.25, 0, 80], [0, 114.25, 45], [0, 0, 1]])  # FOV 70 at the 160 x 90 fixture images
    for name, folder in (("CAM_FRONT", "rgb_front"), ("CAM_FRONT_LEFT", "rgb_front_left"), ("CAM_FRONT_RIGHT", "rgb_front_right"),
                         ("CAM_BACK", "rgb_back"), ("CAM_BACK_LEFT", "rgb_back_left"), ("CAM_BACK_RIGHT", "rgb_back_right")):
        (clip / "camera" / folder).mkdir(parents=True)
    for i in range(frames):
        x = speed * i / 10.0
        e2w = np.eye(4)
        e2w[:3, 3] = (x, 0.0, 0.0)
        w2l = np.linalg.inv(e2w @ l2e)
        sensors = {"LIDAR_TOP": {"world2lidar": w2l.tolist(), "lidar2ego": l2e.tolist()}}
        for cam, folder in (("CAM_FRONT", "rgb_front"), ("CAM_FRONT_LEFT", "rgb_front_left"), ("CAM_FRONT_RIGHT", "rgb_front_right"),
                            ("CAM_BACK", "rgb_back"), ("CAM_BACK_LEFT", "rgb_back_left"), ("CAM_BACK_RIGHT", "rgb_back_right")):
            c2e = np.eye(4)
            c2e[:3, :3] = cv2ego
            c2e[:3, 3] = (0.8, 0.0, 1.6)
            sensors[cam] = {"cam2ego": c2e.tolist(), "intrinsic": K.tolist(), "world2cam": np.linalg.inv(e2w @ c2e).tolist()}
            cv2.imwrite(str(clip / "camera" / folder / f"{i:05d}.jpg"), np.full((90, 160, 3), 100, np.uint8))

        def box(aid, cls, cx, cy, yaw_deg, ext, points):
            T = np.eye(4)
            c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
            T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
            T[:3, 3] = (cx, cy, 0.8)
            return {"class": cls, "id": aid, "center": [cx, cy, 0.8], "extent": ext, "world2vehicle": np.linalg.inv(T).tolist(),
                    "num_points": points}

        anno = {"x": x, "y": 0.0, "theta": math.pi / 2, "speed": speed, "acceleration": [0.0, 0.0, 0.0],
                "angular_velocity": [0.0, 0.0, 0.0], "steer": 0.0, "throttle": 0.3, "brake": 0.0,
                "command_near": 1 if turn_at is not None and i >= turn_at else 4, "x_command_near": x + 30, "y_command_near": 0.0,
                "sensors": sensors,
                "bounding_boxes": [{"class": "ego_vehicle", "id": 1, "center": [x, 0, 0.8], "extent": [2.4, 1.0, 0.8]},
                                   box(2, "vehicle", x + 10.0, 0.0, 0.0, [2.0, 0.9, 0.75], 120),
                                   box(3, "vehicle", 6.0, 6.0, 90.0, [3.5, 1.2, 1.5], 0),
                                   {"class": "traffic_light", "id": 9, "center": [50, 5, 3], "extent": [0.5, 0.5, 1.0]}]}
        with gzip.open(clip / "anno" / f"{i:05d}.json.gz", "wt") as f:
            json.dump(anno, f)
    return clip


def test_bench2drive_annotations_become_infos_in_echops_layout(tmp_path):
    from echop.data.bench2drive import prepare_bench2drive
    from echop.data.dataset import DataConfig, PlanningDataset
    from echop.data.infos import load_infos
    from echop.evaluate import agent_futures

    _clip(tmp_path / "b2d", turn_at=20)
    paths = prepare_bench2drive(str(tmp_path / "b2d"), str(tmp_path / "b2d_{split}.pkl"), ("train",), log=lambda *_: None)
    infos, meta = load_infos(paths["train"])
    assert len(infos) == 8 and meta["command_rule"] == "roadoption"  # 40 frames at 10 Hz -> 2 Hz keyframes
    first = infos[0]
    assert first["gt_ego_fut_trajs"] == pytest.approx(np.tile([0.0, 2.5], (6, 1)), abs=1e-6)  # 5 m/s, y forward
    assert first["fut_valid_flag"] and not infos[-1]["fut_valid_flag"] and infos[-1]["gt_ego_fut_masks"].sum() == 0
    assert first["gt_ego_his_trajs"] == pytest.approx(np.tile([0.0, 2.5], (2, 1)), abs=1e-6)  # extrapolated back
    assert [int(np.argmax(i["gt_ego_fut_cmd"])) for i in infos] == [2] * 4 + [1] * 4  # LANEFOLLOW, then LEFT
    assert first["can_bus"][13] == pytest.approx(5.0)
    assert Quaternion(first["ego2global_rotation"]).yaw_pitch_roll[0] == pytest.approx(0.0, abs=1e-9)
    # The car ahead: 10 m forward of the ego's centre = 10.39 m ahead of the LiDAR; its future moves with the ego.
    names = list(first["gt_names"])
    car = names.index("vehicle.car") if first["gt_boxes"][0][1] > 5 else 1
    assert first["gt_boxes"][car][:2] == pytest.approx([0.0, 10.39], abs=1e-6)
    assert first["gt_boxes"][car][3:5] == pytest.approx([1.8, 4.0])  # w, l from the half extents
    assert first["valid_flag"].tolist() == [True, False]  # the truck has no LiDAR points
    # CARLA's y right is the LiDAR's x right: the truck 6 m to the right of the road, 6 m ahead of the ego's centre
    assert first["gt_boxes"][1 - car][:2] == pytest.approx([6.0, 6.39], abs=1e-6)
    fut, mask, kept = agent_futures(first)  # evaluation reads them as it reads nuScenes infos
    assert len(kept) == 1 and fut[:, 0, 1] == pytest.approx(10.39 + 2.5 * np.arange(1, 7), abs=1e-6)
    assert fut[0, 0, 2] == pytest.approx(math.pi / 2, abs=1e-6)  # heading along the LiDAR's y axis (nuScenes yaw)
    # The cameras: a point 20 m ahead at camera height projects to CAM_FRONT's centre through the dataset.
    ds = PlanningDataset(infos, DataConfig(image_size=(160, 90), photometric=False, grid_mask=False), train=False)
    sample = ds[0]
    p = sample["lidar2img"][-1, 0].double() @ torch.tensor([0.0, 20.0 + 1.19, -0.24, 1.0], dtype=torch.float64)
    assert (p[:2] / p[2]).tolist() == pytest.approx([80.0, 45.0], abs=1e-3)


def test_bench2drive_reader_errors(tmp_path):
    from echop.data.bench2drive import prepare_bench2drive
    from echop.data.infos import InfoError

    with pytest.raises(InfoError, match="holds no Bench2Drive clips"):
        prepare_bench2drive(str(tmp_path), str(tmp_path / "x.pkl"), ("train",))
    clip = _clip(tmp_path / "b2d", frames=6)
    (clip / "anno" / "00005.json.gz").write_bytes(b"not gzip")
    with pytest.raises(InfoError, match="00005.json.gz is not a readable"):
        prepare_bench2drive(str(tmp_path / "b2d"), str(tmp_path / "x.pkl"), ("train",))

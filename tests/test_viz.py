"""Figures are written and the drawn trajectory sits where the projection says."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from nuscenes.utils.geometry_utils import view_points
from pyquaternion import Quaternion

from echop.viz import TRAJ_BGR, bev_figure, camera_mosaic


def devkit_pixels(nusc, info: dict, plan: np.ndarray, camera: str) -> np.ndarray:
    """The plan's ground points [6, 2] (LiDAR frame, z on the ego's ground plane) in ``camera``'s pixels, by the
    devkit's own chain (as in ``NuScenesExplorer.map_pointcloud_to_image``): LiDAR -> ego -> global at the
    LiDAR's time -> ego at the camera's time -> camera, then ``view_points``. Nothing of echop's is used."""
    sample = nusc.get("sample", info["token"])
    lidar, cam = (nusc.get("sample_data", sample["data"][ch]) for ch in ("LIDAR_TOP", camera))
    cs_l, pose_l = nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"]), nusc.get("ego_pose", lidar["ego_pose_token"])
    cs_c, pose_c = nusc.get("calibrated_sensor", cam["calibrated_sensor_token"]), nusc.get("ego_pose", cam["ego_pose_token"])
    pts = np.concatenate([plan, np.full((len(plan), 1), -cs_l["translation"][2])], axis=1).T  # [3, 6] LiDAR frame
    pts = Quaternion(cs_l["rotation"]).rotation_matrix @ pts + np.c_[cs_l["translation"]]  # ego
    pts = Quaternion(pose_l["rotation"]).rotation_matrix @ pts + np.c_[pose_l["translation"]]  # global
    pts = Quaternion(pose_c["rotation"]).rotation_matrix.T @ (pts - np.c_[pose_c["translation"]])  # ego (camera time)
    pts = Quaternion(cs_c["rotation"]).rotation_matrix.T @ (pts - np.c_[cs_c["translation"]])  # camera
    assert (pts[2] > 1.0).all()
    return view_points(pts, np.array(cs_c["camera_intrinsic"]), normalize=True)[:2].T


def test_mosaic_draws_the_plan_where_the_devkit_projects_it(infos, nusc, tmp_path):
    train, _, _ = infos
    info = next(i for i in train if i["fut_valid_flag"] and np.cumsum(i["gt_ego_fut_trajs"], 0)[-1, 1] > 5)
    plan = np.cumsum(info["gt_ego_fut_trajs"], 0) + np.array([1.0, 0.0])  # 1 m to the right of the GT
    drawn = camera_mosaic(info, plan, tmp_path / "mosaic.png")
    mosaic = cv2.imread(str(tmp_path / "mosaic.png"))
    H, W = cv2.imread(info["cams"]["CAM_FRONT"]["data_path"]).shape[:2]
    assert len(drawn["CAM_BACK"]) == 0  # a forward plan is not seen from behind
    uv = devkit_pixels(nusc, info, plan, "CAM_FRONT")
    inside = [(u, v) for u, v in np.round(uv).astype(int) if 0 <= u < W and 0 <= v < H]
    assert len(inside) >= 3
    tile = mosaic[:H, W:2 * W].astype(int)  # CAM_FRONT is the middle tile of the top row
    for u, v in inside:
        assert np.abs(tile[v, u] - np.array(TRAJ_BGR)).max() <= 40, (u, v, tile[v, u])
    # And the plan is drawn nowhere else: far from every projected waypoint and segment, no magenta.
    magenta = np.argwhere((np.abs(tile - np.array(TRAJ_BGR)) <= 40).all(-1))[:, ::-1]  # (u, v)
    seg = uv  # the drawn polyline runs through every waypoint, also those below the image
    far = [p for p in magenta if min(_point_segment(p, a, b) for a, b in zip(seg[:-1], seg[1:])) > 6]
    assert len(magenta) > 20 and not far, far[:5]


def _point_segment(p, a, b) -> float:
    t = np.clip(np.dot(p - a, b - a) / max(np.dot(b - a, b - a), 1e-9), 0, 1)
    return float(np.linalg.norm(p - (a + t * (b - a))))


def test_bev_figure_puts_a_right_turn_right_of_the_ego_and_ahead(infos, tmp_path):
    """The BEV figure's own axes: x right, y forward. A plan that bends right ends right of the (green) ego and
    above it; mirrored axes would put it left or below."""
    train, _, _ = infos
    info = dict(train[0], map_vectors=[], gt_boxes=np.zeros((0, 7)), gt_ego_fut_trajs=np.zeros((6, 2)))
    plan = np.array([[0.5, 4], [1.5, 8], [3, 12], [5, 15], [8, 18], [12, 20]], float)
    bev_figure(info, plan, tmp_path / "bev.png")
    img = cv2.imread(str(tmp_path / "bev.png")).astype(int)
    colour = lambda hexa: np.array([int(hexa[i:i + 2], 16) for i in (5, 3, 1)])  # BGR of "#rrggbb"
    where = lambda hexa: np.argwhere((np.abs(img - colour(hexa)) <= 30).all(-1))[:, ::-1].astype(float)  # (u, v)
    ego, blue = where("#2ca02c"), where("#1f77b4")
    assert len(ego) > 20 and len(blue) > 20
    tip = blue[np.argmax(blue[:, 0])]  # the rightmost plan pixel
    scale = (ego[:, 1].max() - ego[:, 1].min()) / 4.084  # pixels per metre from the ego's drawn length (EGO_LENGTH)
    centre = ego.mean(0)
    assert (tip[0] - centre[0]) / scale == pytest.approx(12.0, abs=1.5)  # 12 m right
    assert (centre[1] - tip[1]) / scale == pytest.approx(20.0 - 0.5, abs=1.5)  # 19.5 m ahead of the ego's centre


def test_viz_command(infos, tmp_path, capsys):
    from echop import cli
    from echop.config import load
    from echop.train import train

    cfg = load("tiny", None, [f"train_infos={infos[2]['train']}", f"run_dir={tmp_path / 'run'}", "max_steps=1"])
    ckpt = train(cfg, log=lambda *_: None)["last_checkpoint"]
    assert cli.main(["viz", "--checkpoint", ckpt, "--data", str(infos[2]["val"]), "--samples", "0,3",
                     "--second", ckpt, "--out", str(tmp_path / "viz")]) == 0
    files = sorted(p.name for p in (tmp_path / "viz").iterdir())
    assert files == ["bev_00000.png", "bev_00003.png", "cams_00000.png", "cams_00003.png"]
    assert all((tmp_path / "viz" / f).stat().st_size > 1000 for f in files)
    assert cli.main(["viz", "--checkpoint", ckpt, "--data", str(infos[2]["val"]), "--samples", "999"]) == 2


def test_viz_from_a_dataroot_writes_a_scene_gif(tiny_dataset, infos, tmp_path):
    from PIL import Image

    from echop import cli
    from echop.config import load
    from echop.train import train

    root, _ = tiny_dataset
    cfg = load("tiny", None, [f"train_infos={infos[2]['train']}", f"run_dir={tmp_path / 'run'}", "max_steps=1"])
    ckpt = train(cfg, log=lambda *_: None)["last_checkpoint"]
    out = tmp_path / "viz"
    assert cli.main(["viz", "--checkpoint", ckpt, "--data", str(root), "--samples", "1", "--scene", "0",
                     "--out", str(out)]) == 0
    val = infos[1]
    first_scene = [i for i in val if i["scene_token"] == val[0]["scene_token"]]
    with Image.open(out / "scene_000.gif") as gif:
        assert gif.n_frames == len(first_scene) and gif.size[0] > gif.size[1]
    assert (out / "infos_val.pkl").is_file() and (out / "bev_00001.png").stat().st_size > 1000
    assert cli.main(["viz", "--checkpoint", ckpt, "--data", str(root), "--samples", "", "--scene", "99",
                     "--out", str(out)]) == 2
    assert cli.main(["viz", "--checkpoint", ckpt, "--data", str(tmp_path), "--out", str(out)]) == 2  # no tables

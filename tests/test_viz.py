"""Figures are written and the drawn trajectory sits where the projection says."""

from __future__ import annotations

import cv2
import numpy as np

from echop.viz import TRAJ_BGR, bev_figure, camera_mosaic


def test_bev_and_mosaic(infos, tmp_path):
    train, _, _ = infos
    info = next(i for i in train if i["fut_valid_flag"] and np.cumsum(i["gt_ego_fut_trajs"], 0)[-1, 1] > 5)
    plan = np.cumsum(info["gt_ego_fut_trajs"], 0)
    bev_figure(info, plan, tmp_path / "bev.png", second=plan * 0.9)
    img = cv2.imread(str(tmp_path / "bev.png"))
    assert img is not None and img.std() > 5
    drawn = camera_mosaic(info, plan, tmp_path / "mosaic.png")
    mosaic = cv2.imread(str(tmp_path / "mosaic.png"))
    H, W = cv2.imread(info["cams"]["CAM_FRONT"]["data_path"]).shape[:2]
    assert len(drawn["CAM_FRONT"]) >= 3 and len(drawn["CAM_BACK"]) == 0  # a forward plan is seen from the front only
    for u, v in drawn["CAM_FRONT"]:  # CAM_FRONT is the middle tile of the top row
        px = mosaic[v, W + u].astype(int)
        assert np.abs(px - np.array(TRAJ_BGR)).max() <= 40, (u, v, px)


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

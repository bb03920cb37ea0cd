"""Planning infos and the Dataset, checked against independent computations on the synthetic set."""

from __future__ import annotations

import json
import pickle
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
from nuscenes.utils.geometry_utils import view_points
from pyquaternion import Quaternion

from echop.data.dataset import CorruptSample, DataConfig, PlanningDataset, SkippedSamples, collate
from echop.data.infos import CAMERAS, InfoError, load_infos, scene_splits
from echop.data.prepare import prepare

from .conftest import TINY
from .helpers import contrast_to_surroundings


def _cam_to_lidar(cam: dict) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cam["sensor2lidar_rotation"], cam["sensor2lidar_translation"]
    return T


def test_vad_keys_and_splits(infos, tiny_dataset):
    train, val, paths = infos
    _, summary = tiny_dataset
    assert len(train) + len(val) == TINY["scenes"] * TINY["keyframes"]
    assert {i["scene_name"] for i in val} == set(summary["split"]["val"])
    info = train[0]
    for key in ("token", "prev", "next", "scene_token", "timestamp", "frame_idx", "map_location", "can_bus", "cams",
                "lidar2ego_translation", "ego2global_rotation", "gt_ego_fut_trajs", "gt_ego_fut_masks", "gt_ego_fut_cmd",
                "gt_ego_his_trajs", "gt_ego_lcf_feat", "fut_valid_flag", "gt_boxes", "gt_names", "gt_agent_fut_trajs",
                "gt_agent_fut_masks", "gt_agent_fut_yaw", "map_vectors"):
        assert key in info, key
    assert set(info["cams"]) == set(CAMERAS) and info["can_bus"].shape == (18,)
    for cam in info["cams"].values():
        assert {"data_path", "cam_intrinsic", "sensor2lidar_rotation", "sensor2lidar_translation",
                "sensor2ego_rotation", "ego2global_translation"} <= set(cam)
    assert [i["frame_idx"] for i in train[: TINY["keyframes"]]] == list(range(TINY["keyframes"]))
    assert sum(i["fut_valid_flag"] for i in train[: TINY["keyframes"]]) == TINY["keyframes"] - 6


def _lidar_global(nusc, sample):
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cs, pose = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]), nusc.get("ego_pose", sd["ego_pose_token"])
    return cs, pose, np.array(pose["translation"]) + Quaternion(pose["rotation"]).rotate(cs["translation"])


def test_ego_future_matches_an_independent_computation(infos, nusc):
    train, val, _ = infos
    for info in train + val:
        sample = nusc.get("sample", info["token"])
        cs, pose, _ = _lidar_global(nusc, sample)
        expected, mask, s = [], [], sample
        for _ in range(6):
            if s["next"]:
                s = nusc.get("sample", s["next"])
                p = _lidar_global(nusc, s)[2]
                p = Quaternion(pose["rotation"]).inverse.rotate(p - np.array(pose["translation"]))
                p = Quaternion(cs["rotation"]).inverse.rotate(p - np.array(cs["translation"]))
                expected.append(p[:2]), mask.append(1.0)
            else:
                expected.append(expected[-1] if expected else np.zeros(2)), mask.append(0.0)
        np.testing.assert_allclose(np.cumsum(info["gt_ego_fut_trajs"], axis=0), np.array(expected), atol=1e-4)
        np.testing.assert_array_equal(info["gt_ego_fut_masks"], mask)
        x = np.array(expected)[-1, 0]
        assert info["gt_ego_fut_cmd"].argmax() == (0 if x >= 2 else 1 if x <= -2 else 2)


def test_lidar2img_agrees_with_the_devkit_and_hits_vehicles(infos, nusc):
    train, _, _ = infos
    cfg = DataConfig(image_size=(TINY["width"] // 2, TINY["height"] // 2), photometric=False, grid_mask=False)
    ds = PlanningDataset(train, cfg, train=False)
    checked, on_vehicle = 0, []
    for idx in range(0, len(train), 3):
        info = train[idx]
        item = ds[idx]
        for n, cam in enumerate(CAMERAS):
            sd_token = info["cams"][cam]["sample_data_token"]
            _, boxes, K = nusc.get_sample_data(sd_token)
            by_token = {b.token: b for b in boxes}
            for j, ann_token in enumerate(nusc.get("sample", info["token"])["anns"]):
                if ann_token not in by_token or by_token[ann_token].center[2] < 2:
                    continue
                c_lidar = np.array([*info["gt_boxes"][j, :3], 1.0])
                uvw = item["lidar2img"][-1, n].double().numpy() @ c_lidar
                uv = uvw[:2] / uvw[2]
                ref = view_points(by_token[ann_token].center[:, None], np.array(K), normalize=True)[:2, 0] * 0.5
                np.testing.assert_allclose(uv, ref, atol=0.05)
                checked += 1
                ann = nusc.get("sample_annotation", ann_token)
                if ann["visibility_token"] == "4" and by_token[ann_token].center[2] < 25:
                    # The projected box lands on the rendered vehicle in the Dataset's own (resized) image.
                    corners_cam = np.concatenate([by_token[ann_token].corners(), np.ones((1, 8))])  # camera frame
                    corners_lidar = _cam_to_lidar(info["cams"][cam]) @ corners_cam
                    px = item["lidar2img"][-1, n].double().numpy() @ corners_lidar
                    px = (px[:2] / px[2:3]).T
                    rgb = (item["img"][-1, n] * ds.std + ds.mean).permute(1, 2, 0).numpy()[: cfg.image_size[1]]
                    c = contrast_to_surroundings(rgb, px)
                    if c is not None:
                        on_vehicle.append(c)
    assert checked > 10
    assert on_vehicle and min(on_vehicle) > 12.0, sorted(on_vehicle)[:5]


def test_history_is_same_scene_and_never_future(infos):
    """The queue, pinned: eval takes the two keyframes before, a scene start repeats the scene's first frame,
    training picks distinct earlier frames of the same scene, and the images are those frames' images."""
    train, _, _ = infos
    first = {}  # scene -> index of its first keyframe
    for i, info in enumerate(train):
        first.setdefault(info["scene_token"], i)
    ev, tr = PlanningDataset(train, DataConfig(), train=False), PlanningDataset(train, DataConfig(), train=True)
    rng = np.random.default_rng(0)
    for idx, info in enumerate(train):
        start, k = first[info["scene_token"]], train[idx]["frame_idx"]
        assert k == idx - start
        assert ev.queue_indices(idx, rng) == [max(idx - 2, start), max(idx - 1, start), idx]
        for _ in range(5):
            q = tr.queue_indices(idx, rng)
            assert q[-1] == idx and all(start <= i <= idx for i in q) and q == sorted(q)
            assert all(idx - 3 <= i for i in q)  # from the 3 candidates before
            if k >= 3:
                assert len(set(q)) == 3, q  # distinct earlier frames
        f = ev.future_index(idx)
        assert f == (idx + 3 if idx + 3 < len(train) and train[idx + 3]["scene_token"] == info["scene_token"] else None)
    # The images of queue slot k are the images of infos[queue[k]], loaded on their own.
    cfg = DataConfig(image_size=(160, 90))
    ds, idx = PlanningDataset(train, cfg, train=False), start + 5
    item = ds[idx]
    for slot, i in enumerate(ds.queue_indices(idx, rng)):
        alone = PlanningDataset(train, cfg, train=False, indices=[i])._load_images(train[i], None, train[i]["token"])[0]
        assert torch.equal(item["img"][slot], alone), slot
    assert not torch.equal(item["img"][0], item["img"][2])
    # prev_exists (BEVFormer's prev_bev_exists): False for the first slot and for a frame repeated at a scene start.
    assert item["prev_exists"].tolist() == [False, True, True]
    assert ds[start]["prev_exists"].tolist() == [False, False, False]
    assert ds[start + 1]["prev_exists"].tolist() == [False, False, True]
    # The future frame's can_bus carries the motion current -> future (spec 2.2), the rest is the future's own.
    j = ds.future_index(idx)
    yaw = lambda info: np.degrees(Quaternion(info["ego2global_rotation"]).yaw_pitch_roll[0]) % 360.0
    f = item["future_can_bus"].double().numpy()
    moved = np.subtract(train[j]["ego2global_translation"], train[idx]["ego2global_translation"])
    assert np.linalg.norm(moved[:2]) > 1.0  # the ego does move in these 1.5 s
    np.testing.assert_allclose(f[:3], moved, atol=1e-3)
    assert f[17] == pytest.approx(yaw(train[j]) - yaw(train[idx]), abs=1e-3)
    np.testing.assert_allclose(f[16], np.radians(yaw(train[j])), atol=1e-5)
    np.testing.assert_allclose(f[7:16], np.asarray(train[j]["can_bus"])[7:16], atol=1e-4)


def test_eval_plans_do_not_see_the_future_frame(infos):
    from echop.model.echop import build

    train, _, _ = infos
    ds = PlanningDataset(train, DataConfig(image_size=(128, 64)), train=False)
    batch = collate([ds[5]])
    torch.manual_seed(0)
    model = build("tiny").eval()
    with torch.no_grad():
        plan = model(batch)["trajs"]
        noisy = dict(batch, future_img=torch.randn_like(batch["future_img"]),
                     future_lidar2img=torch.randn_like(batch["future_lidar2img"]), future_can_bus=torch.randn(1, 18))
        assert torch.equal(model(noisy)["trajs"], plan)


def test_items_loader_and_determinism(infos):
    train, _, _ = infos
    cfg = DataConfig(image_size=(160, 90))
    ev = PlanningDataset(train, cfg, train=False)
    a, b = ev[5], ev[5]
    assert a["img"].shape == (3, 6, 3, 96, 160) and a["lidar2img"].shape == (3, 6, 4, 4)
    assert a["future_img"].shape == (6, 3, 96, 160) and bool(a["future_valid"])
    assert torch.equal(a["img"], b["img"])
    assert (a["img"][..., 90:, :] == 0).all()  # bottom padding (zero == mean colour)
    tr = PlanningDataset(train, cfg, train=True, seed=1)
    x, y = tr[5], tr[5]
    assert torch.equal(x["img"], y["img"])  # augmentation is a function of (seed, epoch, index)
    tr.set_epoch(1)
    assert not torch.equal(tr[5]["img"][-1], x["img"][-1])
    loader = torch.utils.data.DataLoader(ev, batch_size=2, num_workers=2, pin_memory=True, collate_fn=collate)
    batch = next(iter(loader))
    assert batch["img"].shape[0] == 2 and batch["skipped"] == [] and len(batch["token"]) == 2


def test_corrupt_and_missing_images(infos, tmp_path):
    train, _, _ = infos
    bad = [dict(i) for i in train[:6]]
    cams = dict(bad[1]["cams"])
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(open(cams["CAM_FRONT"]["data_path"], "rb").read()[:500])
    cams["CAM_FRONT"] = dict(cams["CAM_FRONT"], data_path=str(broken))
    bad[1]["cams"] = cams
    cams = dict(bad[5]["cams"])
    cams["CAM_BACK"] = dict(cams["CAM_BACK"], data_path=str(tmp_path / "missing.jpg"))
    bad[5]["cams"] = cams
    ds = PlanningDataset(bad, DataConfig(image_size=(160, 90)), train=False)
    with pytest.raises(CorruptSample, match=f"sample {bad[1]['token']}.*broken.jpg.*corrupt"):
        ds[1]
    with pytest.raises(CorruptSample, match=f"sample {bad[5]['token']}.*missing.jpg.*not found"):
        ds[5]
    with pytest.raises(CorruptSample, match=f"sample {bad[2]['token']}.*broken.jpg.*queue frame {bad[1]['token']}"):
        ds[2]  # its history holds the broken frame
    ds = PlanningDataset(bad, DataConfig(image_size=(160, 90), on_corrupt="skip"), train=False)
    batch = collate([ds[i] for i in (0, 1, 5)])
    assert batch["skipped"] == [bad[1]["token"], bad[5]["token"]] and batch["img"].shape[0] == 1
    tally = SkippedSamples()
    tally.update(batch)
    tally.update(collate([ds[0]]))
    assert tally.report().startswith("corrupt samples skipped: 2 (") and bad[5]["token"] in tally.report()


def test_bad_dataroots_versions_and_info_files(tiny_dataset, infos, tmp_path):
    root, summary = tiny_dataset
    with pytest.raises(InfoError, match="version 'v1.0-trainval' not found.*available: v1.0-synth"):
        prepare(str(root), "v1.0-trainval", str(tmp_path / "x.pkl"))
    with pytest.raises(InfoError, match="does not exist"):
        prepare(str(tmp_path / "nowhere"), "v1.0-synth", str(tmp_path / "x.pkl"))
    (tmp_path / "empty" / "v1.0-synth").mkdir(parents=True)
    with pytest.raises(InfoError, match="holds no nuScenes tables"):
        prepare(str(tmp_path / "empty"), "v1.0-synth", str(tmp_path / "x.pkl"))
    foreign = tmp_path / "foreign.pkl"
    foreign.write_bytes(pickle.dumps({"data_list": [], "metainfo": {}}))
    with pytest.raises(InfoError, match="unknown source"):
        load_infos(foreign)
    (tmp_path / "garbage.pkl").write_bytes(b"not a pickle")
    with pytest.raises(InfoError, match="corrupt"):
        load_infos(tmp_path / "garbage.pkl")
    # A cache from another dataroot or code version is refused, and `prepare` rebuilds it.
    _, _, paths = infos
    stale = tmp_path / "stale_train.pkl"
    data = pickle.loads(paths["train"].read_bytes())
    data["metadata"]["code_version"] = "0.0.0"
    stale.write_bytes(pickle.dumps(data))
    with pytest.raises(InfoError, match="built by echop 0.0.0"):
        load_infos(stale)
    with pytest.raises(InfoError, match="was built from"):
        load_infos(paths["train"], str(tmp_path))
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    messages = []
    prepare(str(copy), summary["version"], str(tmp_path / "stale_{split}.pkl"), ("train",), log=messages.append)
    assert any("rebuilding" in m for m in messages)
    assert load_infos(stale, str(copy))[1]["dataroot"] == str(copy.resolve())
    # Same dataroot, regenerated dataset (here: sample.json rewritten): the cache is rebuilt, not reused.
    messages = []
    prepare(str(copy), summary["version"], str(tmp_path / "stale_{split}.pkl"), ("train",), log=messages.append)
    assert any("up to date" in m for m in messages)
    sample_json = copy / summary["version"] / "sample.json"
    sample_json.write_text(json.dumps(json.loads(sample_json.read_text()), indent=2))
    messages = []
    prepare(str(copy), summary["version"], str(tmp_path / "stale_{split}.pkl"), ("train",), log=messages.append)
    assert any("rebuilding" in m for m in messages)
    # Without the generator's split file, the official-split rule applies: a scene outside the train list is val.
    (copy / "echop_synth.json").unlink()
    from nuscenes.nuscenes import NuScenes

    from nuscenes.utils.splits import create_splits_scenes

    splits = scene_splits(NuScenes(summary["version"], str(copy), verbose=False), str(copy))
    official_train = set(create_splits_scenes()["train"])
    names = [s["name"] for s in summary["scenes"]]
    assert splits == {"train": [n for n in names if n in official_train], "val": [n for n in names if n not in official_train]}


def _pose_info(yaw_deg: float, x: float, scene: str = "s", frame: int = 0) -> dict:
    """The fields ``queue_can_bus`` reads: a pose heading ``yaw_deg`` at (x, 0) and a zero CAN-bus record."""
    return {"can_bus": np.zeros(18), "ego2global_translation": [x, 0.0, 0.0], "scene_token": scene, "frame_idx": frame,
            "ego2global_rotation": list(Quaternion(axis=[0, 0, 1], degrees=yaw_deg).elements)}


def test_can_bus_yaw_delta_across_heading_zero():
    infos = [_pose_info(359.0, 0.0, frame=0), _pose_info(1.0, 4.0, frame=1)]  # turning left through 0 deg
    released = PlanningDataset(infos, DataConfig(), train=False).queue_can_bus([0, 1])
    wrapped = PlanningDataset(infos, DataConfig(wrap_yaw_delta=True), train=False).queue_can_bus([0, 1])
    assert released[1, 17] == pytest.approx(-358.0) and wrapped[1, 17] == pytest.approx(2.0)  # BEVFormer's jump / the turn
    assert released[0, 17] == wrapped[0, 17] == 0.0 and released[1, 0] == pytest.approx(4.0)  # first frame: no motion
    assert np.allclose(np.delete(released, 17, axis=1), np.delete(wrapped, 17, axis=1))  # nothing else changes


class _RunsACommand:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):  # what a crafted pickle does: call a function while loading
        return (shutil.copyfile, (__file__, self.marker))


def test_an_info_file_that_would_run_code_is_refused_and_nothing_runs(infos, tmp_path):
    _, _, paths = infos
    marker = tmp_path / "it_ran"
    data = pickle.loads(paths["train"].read_bytes())
    for where in ("metadata", "info"):
        evil = tmp_path / f"evil_{where}.pkl"
        crafted = {**data, "metadata": {**data["metadata"], "x": _RunsACommand(marker)}} if where == "metadata" else \
            {**data, "infos": [{**data["infos"][0], "cams": _RunsACommand(marker)}, *data["infos"][1:]]}
        evil.write_bytes(pickle.dumps(crafted))
        with pytest.raises(InfoError, match=r"refers to shutil\.copyfile.*nothing in it ran"):
            load_infos(evil)
        assert not marker.exists()


def test_an_info_file_in_vads_layout_loads(infos, tmp_path):
    """VAD's converter writes {'infos': [...], 'metadata': {'version': ...}} with numpy arrays and scalars;
    pickle protocol 2 (and bytes through _codecs) as well as the newest protocol must load."""
    _, _, paths = infos
    ours = pickle.loads(paths["train"].read_bytes())["infos"]
    vad = [{**info, "timestamp": np.int64(info["timestamp"]), "fut_valid_flag": np.bool_(info["fut_valid_flag"]),
            "gt_names": np.array(["car", "pedestrian"]), "lidar_path": b"samples/LIDAR_TOP/x.pcd.bin"} for info in ours]
    for protocol in (2, pickle.HIGHEST_PROTOCOL):
        path = tmp_path / f"vad_nuscenes_infos_temporal_train_p{protocol}.pkl"
        path.write_bytes(pickle.dumps({"infos": vad, "metadata": {"version": "v1.0-trainval"}}, protocol=protocol))
        loaded, meta = load_infos(path)
        assert meta == {"version": "v1.0-trainval"} and len(loaded) == len(ours)
        np.testing.assert_array_equal(loaded[3]["gt_ego_fut_trajs"], ours[3]["gt_ego_fut_trajs"])
        assert loaded[3]["timestamp"] == ours[3]["timestamp"] and list(loaded[0]["gt_names"]) == ["car", "pedestrian"]


def test_the_encoders_pillars_land_where_the_devkit_projects_them(infos, nusc):
    """Spatial cross-attention's geometry: each BEV cell's pillar points, projected by
    ``BEVEncoder.pillars_in_cameras`` with the dataset's lidar2img, against the devkit's own chain (LiDAR ->
    ego -> global -> ego at the camera's time -> camera -> ``view_points``), and its visibility flag."""
    from echop.model.bev_encoder import BEVEncoder
    from echop.model.echop import PC_RANGE

    train, _, _ = infos
    cfg = DataConfig(image_size=(160, 90))
    ds, idx = PlanningDataset(train, cfg, train=False), 4
    info, item = train[idx], ds[idx]
    enc = BEVEncoder(dim=16, bev_h=8, bev_w=8, pc_range=PC_RANGE, layers=1, heads=2, ffn=32, tsa_points=2, sca_points=4,
                     num_z=2, num_cams=6).double()
    H, W = item["img"].shape[-2:]  # padded
    uv, visible = enc.pillars_in_cameras(item["lidar2img"][-1][None].double(), (H, W))
    xy = (enc.ref_2d.double() * torch.tensor([PC_RANGE[3] - PC_RANGE[0], PC_RANGE[4] - PC_RANGE[1]]).double()
          + torch.tensor(PC_RANGE[:2]).double()).numpy()  # [HW, 2] cell centres, lidar frame
    zs = PC_RANGE[2] + (np.arange(2) + 0.5) / 2 * (PC_RANGE[5] - PC_RANGE[2])
    sample = nusc.get("sample", info["token"])
    lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    l_cs, l_pose = nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"]), nusc.get("ego_pose", lidar["ego_pose_token"])
    seen = 0
    for n, cam in enumerate(CAMERAS):
        sd = nusc.get("sample_data", sample["data"][cam])
        c_cs, c_pose = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]), nusc.get("ego_pose", sd["ego_pose_token"])
        for z_i, z in enumerate(zs):
            p = np.stack([xy[:, 0], xy[:, 1], np.full(len(xy), z)])  # [3, HW] lidar
            p = Quaternion(l_cs["rotation"]).rotation_matrix @ p + np.array(l_cs["translation"])[:, None]
            p = Quaternion(l_pose["rotation"]).rotation_matrix @ p + np.array(l_pose["translation"])[:, None]
            p = Quaternion(c_pose["rotation"]).rotation_matrix.T @ (p - np.array(c_pose["translation"])[:, None])
            p = Quaternion(c_cs["rotation"]).rotation_matrix.T @ (p - np.array(c_cs["translation"])[:, None])
            depth = p[2]
            px = view_points(p, np.array(c_cs["camera_intrinsic"]), normalize=True)[:2]  # full-size pixels
            px = px * np.array([[cfg.image_size[0] / sd["width"]], [cfg.image_size[1] / sd["height"]]])
            inside = (depth > 1e-5) & (px[0] > 0) & (px[0] < W) & (px[1] > 0) & (px[1] < H)
            got = uv[0, n, :, z_i].numpy() * np.array([W, H])
            np.testing.assert_allclose(got[inside], px.T[inside], atol=1e-3)
            assert visible[0, n][torch.from_numpy(inside)].all()
            seen += int(inside.sum())
    assert seen > 50
    behind = (xy[:, 1] < -5) & (np.abs(xy[:, 0]) < 3)  # cells behind the ego
    assert not visible[0, CAMERAS.index("CAM_FRONT")][torch.from_numpy(behind)].any()
    assert visible[0, CAMERAS.index("CAM_BACK")][torch.from_numpy(behind)].all()


def test_commands_follow_the_simulated_route_through_writer_devkit_and_infos(tmp_path):
    """A scene whose simulated route takes the junction's left exit (highway-env destination o1) must be labelled
    *left* somewhere and *right* nowhere in its infos, and the right exit (o3) the other way round; the straight
    exit (o2) straight throughout. The route comes from the simulator, the labels from the devkit's poses: a
    handedness error in any frame conversion between them swaps left and right."""
    from echop.synth.generate import SynthConfig, generate
    from echop.synth.scenarios import build_world

    root = tmp_path / "nuscenes"
    # Seed 7 gives the three intersection scenes the three exits (chosen by searching build_world's routes).
    summary = generate(SynthConfig(out=str(root), scenes=3, seed=7, families=("intersection",), keyframes=32,
                                   width=64, height=36, workers=1))
    paths = prepare(str(root), summary["version"], str(tmp_path / "infos_{split}.pkl"), log=lambda *_: None)
    infos = [i for p in paths.values() for i in load_infos(p, str(root))[0]]
    exits = {"o1": "left", "o2": "straight", "o3": "right"}
    names = ("right", "left", "straight")  # the command index order
    seen = set()
    for scene in summary["scenes"]:
        exit_ = exits[build_world("intersection", scene["seed"]).route[-1][1]]  # the simulator's own route
        token = next(s["token"] for s in json.load(open(root / summary["version"] / "scene.json")) if s["name"] == scene["name"])
        frames = sorted((i for i in infos if i["scene_token"] == token), key=lambda i: i["frame_idx"])
        commands = {names[int(np.argmax(i["gt_ego_fut_cmd"]))] for i in frames}
        yaw = [Quaternion(i["ego2global_rotation"]).yaw_pitch_roll[0] for i in frames]
        turned = np.degrees(np.unwrap(yaw)[-1] - yaw[0])  # global frame, z up: a left turn is counter-clockwise
        if exit_ == "left":
            assert "left" in commands and "right" not in commands and turned > 45, (scene["name"], commands, turned)
        elif exit_ == "right":
            assert "right" in commands and "left" not in commands and turned < -45, (scene["name"], commands, turned)
        else:
            assert commands == {"straight"} and abs(turned) < 10, (scene["name"], commands, turned)
        seen.add(exit_)
    assert seen == {"left", "straight", "right"}


def test_a_mirrored_sample_is_its_worlds_mirror_image(infos):
    """``data.mirror``: each camera slot sees the flipped image of its mirror camera, where a reflected point
    projects with the slot's lidar2img; the can_bus moves the previous BEV mirror-wise; the labels turn the
    other way."""
    from echop.data.mirror import SOURCE_CAMERA
    from echop.model.bev_encoder import BEVEncoder
    from echop.model.echop import PC_RANGE

    train, _, _ = infos
    cfg = DataConfig(image_size=(160, 90), photometric=False, grid_mask=False, mirror=1.0)
    ds = PlanningDataset(train, cfg, train=True)
    idx = max((i for i, info in enumerate(train) if info["frame_idx"] >= 3),  # the most turning, with history
              key=lambda i: abs(np.asarray(train[i]["gt_ego_fut_trajs"])[:, 0].sum()))
    info = train[idx]
    img, l2i = (t.double().numpy() for t in ds._load_images(info, None, info["token"]))
    m_img, m_l2i = (t.double().numpy() for t in ds._load_images(info, None, info["token"], mirrored=True))
    W, H = cfg.image_size
    rng = np.random.default_rng(0)
    points = np.concatenate([info["gt_boxes"][:, :3], rng.uniform([-15, -30, -1.8], [15, 30, 0], (400, 3))])  # lidar
    checked = 0
    for j, cam in enumerate(CAMERAS):
        m = CAMERAS.index(SOURCE_CAMERA[cam])  # the slot that holds this camera's image in the mirror image
        for p in points:
            uvd = l2i[j] @ [*p, 1.0]
            if uvd[2] < 1 or not (0 < uvd[0] / uvd[2] < W and 0 < uvd[1] / uvd[2] < H):
                continue
            u, v = uvd[:2] / uvd[2]
            m_uvd = m_l2i[m] @ [-p[0], p[1], p[2], 1.0]
            np.testing.assert_allclose(m_uvd[:2] / m_uvd[2], [W - u, v], atol=1e-4)  # (float32)
            np.testing.assert_allclose(m_uvd[2], uvd[2], rtol=1e-5)  # the same depth
            mu, mv = (m_uvd[:2] / m_uvd[2]).astype(int)
            np.testing.assert_array_equal(m_img[m, :, mv, mu], img[j, :, int(v), int(u)])  # the same colour there
            checked += 1
    assert checked > 200
    for P in (l2i, m_l2i):  # each slot's camera stands on its side in the mirror image too (its centre: P's null space)
        centre_x = [np.linalg.svd(P[n, :3])[2][-1] for n in range(len(CAMERAS))]
        side = [c[0] / c[3] for c in centre_x]  # lidar x, right
        assert all((x < 0) if "LEFT" in cam else (x > 0) if "RIGHT" in cam else True for cam, x in zip(CAMERAS, side)), side

    item = ds[idx]
    plain = PlanningDataset(train, replace(cfg, mirror=0.0), train=True)
    cans = torch.from_numpy(plain.queue_can_bus(item["queue"])).float()
    enc = BEVEncoder(dim=16, bev_h=8, bev_w=8, pc_range=PC_RANGE, layers=1, heads=2, ffn=32, tsa_points=2, sca_points=4,
                     num_z=2, num_cams=6)
    shift, m_shift = enc.ego_shift(cans[1:]), enc.ego_shift(item["can_bus"][1:])  # [Q - 1, 2] (x lateral, y forward)
    assert shift.abs().max() > 1e-3
    torch.testing.assert_close(m_shift, shift * torch.tensor([-1.0, 1.0]), atol=1e-5, rtol=1e-4)
    turn = (item["can_bus"][1:, 17] + cans[1:, 17] + 180) % 360 - 180  # the turn reversed (up to BEVFormer's 360 jump)
    torch.testing.assert_close(turn, torch.zeros_like(turn), atol=1e-3, rtol=0)
    yaw = Quaternion(item["can_bus"][-1, 3:7].double().numpy()).yaw_pitch_roll[0] % (2 * np.pi)
    assert yaw == pytest.approx(float(item["can_bus"][-1, 16]), abs=1e-5)  # the pose and the yaw agree

    fut = np.asarray(info["gt_ego_fut_trajs"])
    np.testing.assert_allclose(item["ego_fut_trajs"].numpy(), fut * [-1, 1], atol=1e-6)
    assert item["ego_fut_cmd"].tolist() == [info["gt_ego_fut_cmd"][k] for k in (1, 0, 2)]
    lcf = np.asarray(info["gt_ego_lcf_feat"])
    np.testing.assert_allclose(item["ego_lcf_feat"].numpy(), lcf * [1, -1, 1, -1, -1, 1, 1, 1, -1], atol=1e-6)
    assert PlanningDataset(train, cfg, train=False)[idx]["ego_fut_trajs"].equal(torch.as_tensor(fut).float())  # training only

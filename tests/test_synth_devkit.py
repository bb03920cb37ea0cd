"""The generated dataroot loads unchanged through the official nuscenes-devkit."""

from __future__ import annotations

import json

import numpy as np
import pytest
from nuscenes.can_bus.can_bus_api import NuScenesCanBus
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.utils.data_classes import LidarPointCloud

from echop.synth.mapexport import PRIOR_MASKS
from echop.synth.writer import CAMERA_CHANNELS, CATEGORIES

from .conftest import TINY


def test_tables_and_links(nusc, tiny_dataset):
    root, summary = tiny_dataset
    assert len(nusc.scene) == TINY["scenes"]
    assert len(nusc.sample) == TINY["scenes"] * TINY["keyframes"]
    assert {s["family"] for s in summary["scenes"]} == {"intersection", "roundabout", "highway", "merge"}
    # category.json in lidarseg index order: position == index (VAD's collision metric relies on it).
    assert [c["name"] for c in nusc.category] == list(CATEGORIES)
    for scene in nusc.scene:
        tokens, s = [], nusc.get("sample", scene["first_sample_token"])
        while True:
            tokens.append(s["token"])
            assert set(s["data"]) == set(CAMERA_CHANNELS) | {"LIDAR_TOP"}
            if not s["next"]:
                break
            nxt = nusc.get("sample", s["next"])
            assert nxt["prev"] == s["token"]
            assert 490_000 <= nxt["timestamp"] - s["timestamp"] <= 510_000  # 2 Hz keyframes
            s = nxt
        assert tokens[-1] == scene["last_sample_token"] and len(tokens) == scene["nbr_samples"]
    for inst in nusc.instance:  # annotation tracks are linked and counted
        ann, n = nusc.get("sample_annotation", inst["first_annotation_token"]), 1
        while ann["next"]:
            nxt = nusc.get("sample_annotation", ann["next"])
            assert nxt["prev"] == ann["token"] and nxt["instance_token"] == inst["token"]
            ann, n = nxt, n + 1
        assert ann["token"] == inst["last_annotation_token"] and n == inst["nbr_annotations"]
    names = {a["category_name"] for a in nusc.sample_annotation}
    assert names <= set(CATEGORIES) and "vehicle.car" in names
    assert {nusc.get("visibility", a["visibility_token"])["level"] for a in nusc.sample_annotation} <= {
        "v0-40", "v40-60", "v60-80", "v80-100"}
    assert sum(a["num_lidar_pts"] > 0 for a in nusc.sample_annotation) > 0.5 * len(nusc.sample_annotation)
    split = summary["split"]
    assert sorted(split["train"] + split["val"]) == sorted(s["name"] for s in nusc.scene) and split["val"]
    assert json.loads((root / "echop_synth.json").read_text())["split"] == split


def test_sensor_files_and_calibration(nusc):
    for sd in nusc.sample_data:
        path, boxes, K = nusc.get_sample_data(sd["token"])
        assert path.endswith(sd["filename"]) and (nusc.dataroot and __import__("os").path.exists(path))
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        if sd["sensor_modality"] == "camera":
            assert (sd["width"], sd["height"]) == (TINY["width"], TINY["height"])
            K = np.array(cs["camera_intrinsic"])
            assert K[0, 0] == pytest.approx(1266.417 * TINY["width"] / 1600, rel=0.02) or sd["channel"] != "CAM_FRONT"
    lidar_sd = nusc.get("sample_data", nusc.sample[0]["data"]["LIDAR_TOP"])
    pc = LidarPointCloud.from_file(f"{nusc.dataroot}/{lidar_sd['filename']}")
    assert pc.points.shape[1] > 1000 and np.abs(pc.points[2]).max() < 10.0
    # The road returns: the most common height is the ground, 1.84 m below the roof sensor (LIDAR_TRANSLATION).
    counts, edges = np.histogram(pc.points[2], bins=np.arange(-5.0, 5.01, 0.1))
    assert -1.84 == pytest.approx(edges[np.argmax(counts)] + 0.05, abs=0.15)
    ann = nusc.sample_annotation[len(nusc.sample_annotation) // 2]
    assert np.isfinite(nusc.box_velocity(ann["token"])).all() or not (ann["prev"] or ann["next"])


def test_map_expansion_and_can_bus(tiny_dataset, nusc):
    root, _ = tiny_dataset
    for location in PRIOR_MASKS:  # all four locations, as VAD's VectorizedLocalMap expects
        m = NuScenesMap(str(root), location)
        assert m.json_obj["version"] == "1.3" and m.canvas_edge[0] > 0
        assert m.lane and m.drivable_area and m.road_segment
        tokens = [lane["token"] for lane in m.lane[:3]]
        assert all(len(v) > 1 for v in m.discretize_lanes(tokens, 1.0).values())
    assert NuScenesMap(str(root), "singapore-onenorth").ped_crossing  # the intersection has zebra crossings
    # Dividers by direction: the highway's lanes all run one way, the intersection's roads carry both.
    highway, crossing = NuScenesMap(str(root), "boston-seaport"), NuScenesMap(str(root), "singapore-onenorth")
    assert highway.lane_divider and not highway.road_divider
    assert crossing.road_divider and crossing.lane_divider
    can = NuScenesCanBus(dataroot=str(root))
    for scene in nusc.scene:
        pose = can.get_messages(scene["name"], "pose")
        first = nusc.get("sample", scene["first_sample_token"])
        assert pose[0]["utime"] <= first["timestamp"] and len(pose) > 40
        assert list(pose[0]) == ["accel", "orientation", "pos", "rotation_rate", "utime", "vel"]
        assert can.get_messages(scene["name"], "steeranglefeedback")

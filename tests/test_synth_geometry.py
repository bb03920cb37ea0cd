"""Geometry of the synthetic data, checked through the devkit: boxes land on the rendered vehicles,
ego poses and boxes lie on the map's drivable area."""

from __future__ import annotations

import cv2
import numpy as np
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.utils.geometry_utils import BoxVisibility, view_points

from echop.synth.writer import CAMERA_CHANNELS

from .helpers import contrast_to_surroundings


def _near_unoccluded_boxes(nusc, max_depth=25.0):
    for sample in nusc.sample:
        for ch in CAMERA_CHANNELS:
            path, boxes, K = nusc.get_sample_data(sample["data"][ch], box_vis_level=BoxVisibility.ALL)
            for b in boxes:
                ann = nusc.get("sample_annotation", b.token)
                if b.center[2] < max_depth and ann["visibility_token"] == "4":
                    yield path, b, np.array(K)


def test_boxes_project_onto_rendered_vehicles(nusc):
    contrasts = []
    for path, box, K in _near_unoccluded_boxes(nusc):
        corners = view_points(box.corners(), K, normalize=True)[:2].T
        c = contrast_to_surroundings(cv2.imread(path), corners)
        if c is not None:
            contrasts.append(c)
    assert len(contrasts) >= 5, "the tiny dataset should contain several near, unoccluded vehicles"
    # Every such box covers a rendered vehicle: its pixels differ clearly from the surroundings.
    assert min(contrasts) > 12.0, sorted(contrasts)[:5]


def test_boxes_miss_when_shifted(nusc):
    """The same contrast vanishes when the box is moved sideways onto empty road: the test above is not
    satisfied by any box-shaped region."""
    hits, misses = [], []
    for path, box, K in _near_unoccluded_boxes(nusc, max_depth=20.0):
        img = cv2.imread(path).astype(np.float32)
        for shift, out in ((0.0, hits), (box.wlh[1] + box.wlh[0] + 6.0, misses)):
            b = box.copy()
            b.translate(np.array([shift, 0.0, 0.0]))
            c = view_points(b.corners(), K, normalize=True)[:2].T
            if b.center[2] < 1 or (c < 0).any() or (c[:, 0] > img.shape[1]).any() or (c[:, 1] > img.shape[0]).any():
                continue
            mask = np.zeros(img.shape[:2], np.uint8)
            cv2.fillConvexPoly(mask, cv2.convexHull(np.round(c).astype(np.int32)), 1)
            out.append(float(img[mask > 0].std(axis=0).mean()))
    assert hits and misses, "need boxes that can be shifted onto empty road inside the image"
    assert np.median(hits) > np.median(misses)


def test_ego_and_boxes_on_drivable_area(nusc, tiny_dataset):
    root, _ = tiny_dataset
    maps = {}
    on_road, total = 0, 0
    for sample in nusc.sample:
        scene = nusc.get("scene", sample["scene_token"])
        location = nusc.get("log", scene["log_token"])["location"]
        m = maps.setdefault(location, NuScenesMap(str(root), location))
        pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        assert m.record_on_point(*pose["translation"][:2], "drivable_area"), (scene["name"], pose["translation"])
        for ann_token in sample["anns"]:
            x, y = nusc.get("sample_annotation", ann_token)["translation"][:2]
            on_road += bool(m.record_on_point(x, y, "drivable_area"))
            total += 1
    assert total > 0 and on_road == total

"""Image checks shared by the tests."""

from __future__ import annotations

import cv2
import numpy as np


def contrast_to_surroundings(img: np.ndarray, polygon_px: np.ndarray) -> float | None:
    """Mean absolute colour difference between the inside of a projected box (its convex hull, eroded)
    and the median colour of a ring around it; None when either region is too small to judge."""
    hull = cv2.convexHull(np.round(polygon_px).astype(np.int32))
    inside = np.zeros(img.shape[:2], np.uint8)
    cv2.fillConvexPoly(inside, hull, 1)
    core = cv2.erode(inside, np.ones((5, 5), np.uint8))
    ring = cv2.dilate(inside, np.ones((21, 21), np.uint8)) - cv2.dilate(inside, np.ones((7, 7), np.uint8))
    if core.sum() < 30 or ring.sum() < 30:
        return None
    road = np.median(img[ring > 0], axis=0)
    return float(np.abs(img[core > 0].astype(np.float32) - road).mean())

"""The map's drivable area at the BEV cells: the target of the optional drivable-area loss (``model.loss.drivable``,
``model/drivable_head.py``) and of the BEV probe (``benchmarks/probe_bev.py``).

For a planning info and the BEV's cell centres [HW, 2] (current ``lidar`` frame), whether each centre lies on the
map's ``drivable_area`` layer, read with nuscenes-devkit's map API from the dataset's map expansion (on real
nuScenes as on the synthetic world, whose map export writes the same layer). This is map supervision, as VAD's
and UniAD's map heads have; SSR and EchoP train without it.
"""

from __future__ import annotations

import numpy as np

from ..errors import EchopError
from .infos import info_lidar_to_global


class DrivableArea:
    """Each map location's drivable area, loaded once, queried at the cell centres of one BEV grid."""

    def __init__(self, dataroot: str | None, cells_xy: np.ndarray):
        """``dataroot``: the nuScenes root holding ``maps/expansion``; ``cells_xy`` [HW, 2] cell centres, lidar frame."""
        if not dataroot:
            raise EchopError("the drivable-area target needs the dataset's map expansion, but the info file does not say "
                             "where the dataset lies; rebuild the infos with `echop prepare`")
        self.dataroot = dataroot
        self.cells = np.asarray(cells_xy, dtype=np.float64)
        self.areas: dict = {}

    def area(self, location: str):
        if location not in self.areas:
            import shapely
            from nuscenes.map_expansion.map_api import NuScenesMap

            try:
                m = NuScenesMap(self.dataroot, location)
            except (FileNotFoundError, KeyError) as e:
                raise EchopError(f"cannot read the map of {location} under {self.dataroot}/maps/expansion ({e}); the "
                                 "drivable-area target needs nuScenes' map expansion") from None
            area = shapely.union_all([m.extract_polygon(t) for rec in m.drivable_area for t in rec["polygon_tokens"]])
            shapely.prepare(area)
            self.areas[location] = area
        return self.areas[location]

    def __call__(self, info: dict, mirrored: bool = False) -> np.ndarray:
        """[HW] bool: is each cell centre of the info's BEV on the drivable area? ``mirrored``: of the info's
        mirror image (``data/mirror.py``), whose cell (x, y) is the original's (-x, y)."""
        import shapely

        M = info_lidar_to_global(info)
        cells = self.cells * [-1.0, 1.0] if mirrored else self.cells  # [HW, 2] lidar
        g = cells @ M[:2, :2].T + M[:2, 3]  # [HW, 2] global
        return shapely.contains_xy(self.area(info["map_location"]), g[:, 0], g[:, 1])

"""Far fixes and the robot's own odometry to object positions in the odometry frame (``/NS/tag_<epc>/fused``).

Each far fix becomes a world bearing, the fix's direction plus the array's heading at that moment, from the
array's odometry pose; the last ``window`` bearings of a tag are triangulated by `polo.localize.fusion` (robust,
NLOS bearings rejected), each weighted by the core of its stated std (`polo.localize.uncertainty.core_std_rad`);
with every path of the fixes, the nearest static source their rays meet (the direct path is the shortest).
A jump of the odometry (`polo.ros2.odometry.OdometryWatch`) moves the frame the earlier
bearings were measured in, so they are dropped.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from polo.localize.fusion import Bearing, FusedPosition, FusionConfig, PathBearings, fuse_bearings, path_sources
from polo.localize.uncertainty import core_std_rad

if TYPE_CHECKING:
    from polo.ros2.convert import ArrayPose


class OdometryFusion:
    """Bearings per tag, fused as they come (``add``); ``jumps`` is the odometry watch's jump count."""

    def __init__(self, window: int = 8, config: FusionConfig = FusionConfig()) -> None:
        self.window = window
        self.config = config
        self.bearings: dict[str, list[Bearing]] = {}
        self.paths: dict[str, list[PathBearings]] = {}
        self._jumps = 0

    def add(self, record: dict[str, Any], pose: ArrayPose, jumps: int = 0) -> FusedPosition | None:
        """The tag's fused position after the far fix ``record`` (`polo.fixes`) seen at ``pose``, or None (a near
        fix, or the rays do not pin the object down yet). With the fixes' paths (``paths_deg``), the nearest
        static source their rays meet is the tag (`polo.approach.ApproachController.nearest_source`); else the
        strongest bearings are fused."""
        if jumps != self._jumps:
            self.bearings.clear()
            self.paths.clear()
            self._jumps = jumps
        if record.get("mode") != "far":
            return None
        epc = str(record["epc"])
        xy, cov = np.asarray(pose.xy_m, dtype=float), np.asarray(pose.cov_m2, dtype=float)
        std = core_std_rad(math.radians(float(record["theta_std_deg"])))
        track = self.bearings.setdefault(epc, [])
        track.append(Bearing(xy, cov, pose.heading_rad + math.radians(float(record["theta_deg"])), std,
                             pose.heading_std_rad))
        del track[:-self.window]
        paths = self.paths.setdefault(epc, [])
        paths_deg = record.get("paths_deg") or [record["theta_deg"]]
        paths.append(PathBearings(xy, cov, pose.heading_rad + np.deg2rad(np.asarray(paths_deg, dtype=float)), std,
                                  pose.heading_std_rad))
        del paths[:-self.window]
        sources = path_sources(paths, fusion=self.config)
        if sources:
            return min((f for _, f in sources), key=lambda f: float(np.hypot(*(f.position_m - xy))))
        fused = fuse_bearings(track, self.config)
        return fused if fused.observable else None

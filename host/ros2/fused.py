"""Far fixes and the robot's own odometry to object positions in the odometry frame (``/NS/tag_<epc>/fused``).

Each far fix becomes a world bearing, the fix's direction plus the array's heading at that moment, from the
array's odometry pose; the last ``window`` bearings of a tag are triangulated by `polo.localize.fusion` (robust,
NLOS bearings rejected). A jump of the odometry (`polo.ros2.odometry.OdometryWatch`) moves the frame the earlier
bearings were measured in, so they are dropped.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from polo.localize.fusion import Bearing, FusedPosition, FusionConfig, fuse_bearings

if TYPE_CHECKING:
    from polo.ros2.convert import ArrayPose


class OdometryFusion:
    """Bearings per tag, fused as they come (``add``); ``jumps`` is the odometry watch's jump count."""

    def __init__(self, window: int = 8, config: FusionConfig = FusionConfig()) -> None:
        self.window = window
        self.config = config
        self.bearings: dict[str, list[Bearing]] = {}
        self._jumps = 0

    def add(self, record: dict[str, Any], pose: ArrayPose, jumps: int = 0) -> FusedPosition | None:
        """The tag's fused position after the far fix ``record`` (`polo.fixes`) seen at ``pose``, or None (a near
        fix, or the rays do not pin the object down yet)."""
        if jumps != self._jumps:
            self.bearings.clear()
            self._jumps = jumps
        if record.get("mode") != "far":
            return None
        track = self.bearings.setdefault(str(record["epc"]), [])
        track.append(Bearing(np.asarray(pose.xy_m, dtype=float), np.asarray(pose.cov_m2, dtype=float),
                             pose.heading_rad + math.radians(float(record["theta_deg"])),
                             math.radians(float(record["theta_std_deg"])), pose.heading_std_rad))
        del track[:-self.window]
        fused = fuse_bearings(track, self.config)
        return fused if fused.observable else None

"""Odometry faults, judged before the approach's bearing fusion (`polo.localize.fusion`) trusts a pose.

A jump (a relocalisation, a reset of the odometry, stamps going back) moves the frame the earlier bearings were
measured in: the pose after it is flagged ``jumped`` so the fusion can drop the bearings before it. Odometry
that stops leaves the last pose growing stale: `latest` returns None after ``stale_s`` so nobody fuses with a
pose the robot has long left. Each condition gives one health line when it starts and one when it clears.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from polo.localize.fusion import wrap_rad
from polo.ros2.convert import ArrayPose


@dataclass(frozen=True)
class OdometryLimits:
    """A move faster than ``max_speed_m_s`` (plus ``slack_m``) or a turn faster than ``max_turn_rad_s`` (plus
    ``slack_rad``) between two messages is a jump; no message for ``stale_s`` (on the receiving clock) is a stop."""

    max_speed_m_s: float = 2.0
    max_turn_rad_s: float = 3.0
    slack_m: float = 0.1
    slack_rad: float = 0.1
    stale_s: float = 1.0


class OdometryWatch:
    """Feed it every pose (`update`); ask for the current one with `latest`. Thread-safe (DDS delivers
    odometry on its own thread)."""

    def __init__(self, topic: str, health: Callable[[str], None], limits: OdometryLimits = OdometryLimits(),
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.topic = topic
        self.limits = limits
        self._health = health
        self._clock = clock
        self._lock = threading.Lock()
        self._last: ArrayPose | None = None
        self._received_s = 0.0
        self._stopped = False
        self.jumps = 0

    def _set_stopped(self, message: str | None) -> None:
        if message is not None and not self._stopped:
            self._health(message)
        elif message is None and self._stopped:
            self._health(f"ok: odometry on {self.topic} is back")
        self._stopped = message is not None

    def update(self, pose: ArrayPose) -> ArrayPose:
        """The pose, flagged ``jumped`` when it is not reachable from the previous one."""
        lim = self.limits
        with self._lock:
            previous, self._last = self._last, pose
            self._received_s = self._clock()
            self._set_stopped(None)
            if previous is None:
                return pose
            dt = pose.stamp_s - previous.stamp_s
            moved = float(np.hypot(*(pose.xy_m - previous.xy_m)))
            turned = abs(float(wrap_rad(pose.heading_rad - previous.heading_rad)))
            if dt < 0:
                why = f"its stamp went back {-dt:.3f} s"
            elif moved > lim.max_speed_m_s * dt + lim.slack_m:
                why = f"it moved {moved:.2f} m in {dt:.3f} s"
            elif turned > lim.max_turn_rad_s * dt + lim.slack_rad:
                why = f"it turned {math.degrees(turned):.0f} deg in {dt:.3f} s"
            else:
                return pose
            self.jumps += 1
            # A jump is an event, not a lasting condition: one line each time.
            self._health(f"odometry on {self.topic} jumped ({why}): bearings before it are dropped")
            self._last = replace(pose, jumped=True)
            return self._last

    def latest(self) -> ArrayPose | None:
        """The latest pose; None before the first and while odometry is stopped (a health line says so)."""
        with self._lock:
            if self._last is None:
                return None
            silent = self._clock() - self._received_s
            stopped = silent > self.limits.stale_s
            self._set_stopped(f"odometry on {self.topic} stopped: nothing for {silent:.1f} s; the approach "
                      "holds until it is back" if stopped else None)
            return None if stopped else self._last

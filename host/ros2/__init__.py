"""ROS 2 output of a run: fixes, health and the array's mounting as ROS 2 topics over DDS (Cyclone DDS, no
rclpy) and as ROS 2 MCAP bags; odometry in from ``nav_msgs/msg/Odometry``.

The JSON Lines fixes (`polo.fixes`) stay the base contract; everything here is derived from those records.
cyclonedds and mcap are imported only when this output is asked for (`require`).
"""

from __future__ import annotations

import importlib

from polo.errors import PoloError

__all__ = ["require"]


def require(*modules: str) -> None:
    """Import check of the optional ``ros2`` extra (cyclonedds, mcap, mcap_ros2), with a one-line fix."""
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError:
            raise PoloError(f"ROS 2 output needs the Python package '{name}': install polo-locator[ros2] "
                            "(pip install 'polo-locator[ros2]')") from None

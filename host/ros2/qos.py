"""Quality of service of the ROS 2 topics, in one place for the DDS endpoints and the bag's channel metadata.

ROS 2's defaults (rmw_qos_profile_default): reliable, volatile, keep last 10. ``/tf_static`` as tf2_ros's
static broadcaster offers it: reliable, transient local, keep last 1, so a node that starts later still gets
the mounting. Odometry is read best effort (a best-effort reader matches reliable and best-effort publishers).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from polo.errors import PoloError

# rmw's enum values, as rosbag2 writes them into ``offered_qos_profiles``.
_RMW_KEEP_LAST, _RMW_RELIABLE, _RMW_BEST_EFFORT, _RMW_TRANSIENT_LOCAL, _RMW_VOLATILE, _RMW_AUTOMATIC = 1, 1, 2, 1, 2, 1
# rmw's "infinite" duration (deadline, lifespan, lease): the largest sec and nsec.
_INFINITE = "\n    sec: 2147483647\n    nsec: 4294967295"


@dataclass(frozen=True)
class TopicQos:
    reliable: bool = True
    depth: int = 10
    transient_local: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.depth <= 10000:
            raise PoloError(f"QoS depth {self.depth} must be 1-10000 (ROS 2's default is 10)")

    def yaml(self) -> str:
        """rosbag2's ``offered_qos_profiles`` text for a channel (one profile), so ``ros2 bag play`` offers the
        same QoS (transient local matters for ``/tf_static``)."""
        return (f"- history: {_RMW_KEEP_LAST}\n  depth: {self.depth}\n"
                f"  reliability: {_RMW_RELIABLE if self.reliable else _RMW_BEST_EFFORT}\n"
                f"  durability: {_RMW_TRANSIENT_LOCAL if self.transient_local else _RMW_VOLATILE}\n"
                f"  deadline:{_INFINITE}\n  lifespan:{_INFINITE}\n  liveliness: {_RMW_AUTOMATIC}\n"
                f"  liveliness_lease_duration:{_INFINITE}\n  avoid_ros_namespace_conventions: false\n")

    def dds(self) -> Any:
        """The Cyclone DDS QoS (XCDR1 data representation, the one ROS 2's RMWs use)."""
        from cyclonedds.core import Policy, Qos
        from cyclonedds.util import duration

        reliability = (Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)) if self.reliable
                       else Policy.Reliability.BestEffort)
        durability = Policy.Durability.TransientLocal if self.transient_local else Policy.Durability.Volatile
        return Qos(reliability, durability, Policy.History.KeepLast(self.depth),
                   Policy.DataRepresentation(use_cdrv0_representation=True))


TF_STATIC_QOS = TopicQos(reliable=True, depth=1, transient_local=True)
ODOMETRY_QOS = TopicQos(reliable=False, depth=5)

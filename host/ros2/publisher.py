"""ROS 2 topics over DDS without rclpy: Cyclone DDS writers on ROS 2's topic and type names, and the odometry
reader.

A ROS 2 node (rmw_cyclonedds_cpp or rmw_fastrtps_cpp) on the same domain sees ``rt/NS/...`` as ``/NS/...``
with the types of `polo.ros2.messages`. Nothing here opens a port until a `DdsPublisher` is made, which only
``--ros2`` does. The network: ``interface`` (an address or a name, e.g. ``127.0.0.1`` for loopback-only
operation) or, without it, ``CYCLONEDDS_URI`` / Cyclone's default. On loopback, which has no multicast,
discovery goes to unicast peers on 127.0.0.1.
"""

from __future__ import annotations

import ipaddress
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from polo.errors import PoloError
from polo.ros2.convert import DIAGNOSTICS_TOPIC, TF_STATIC_TOPIC, ArrayPose, Mount, array_pose, dds_topic
from polo.ros2.odometry import OdometryWatch
from polo.ros2.qos import ODOMETRY_QOS, TF_STATIC_QOS, TopicQos

# ROS 2's usable DDS domain ids (the RTPS port formula leaves room for 0-232).
MAX_DOMAIN_ID = 232


class DdsUnavailable(PoloError):
    """DDS could not be brought up (bad interface, no network, domain refused)."""


@dataclass(frozen=True)
class DdsConfig:
    """``domain_id``: ROS_DOMAIN_ID; ``interface``: the one network interface to use (address or name), None for
    CYCLONEDDS_URI or Cyclone's default; ``qos``: the output topics' QoS (``/tf_static``'s is fixed)."""

    domain_id: int = 0
    interface: str | None = None
    qos: TopicQos = field(default_factory=TopicQos)

    def __post_init__(self) -> None:
        if not 0 <= self.domain_id <= MAX_DOMAIN_ID:
            raise PoloError(f"ROS 2 domain id {self.domain_id} must be 0-{MAX_DOMAIN_ID} (ROS_DOMAIN_ID)")

    def cyclone_xml(self) -> str | None:
        """Cyclone's configuration for ``interface`` (None: leave it to CYCLONEDDS_URI or the default)."""
        if self.interface is None:
            return None
        try:
            loopback = ipaddress.ip_address(self.interface).is_loopback
            where = f'address="{self.interface}"'
        except ValueError:
            loopback = self.interface == "lo"
            where = f'name="{self.interface}"'
        discovery = ("<AllowMulticast>false</AllowMulticast>", "<Discovery><ParticipantIndex>auto</ParticipantIndex>"
                     "<MaxAutoParticipantIndex>30</MaxAutoParticipantIndex><Peers><Peer address=\"127.0.0.1\"/>"
                     "</Peers></Discovery>") if loopback else ("", "")
        return (f'<CycloneDDS><Domain Id="any"><General><Interfaces><NetworkInterface {where}/></Interfaces>'
                f"{discovery[0]}</General>{discovery[1]}</Domain></CycloneDDS>")


def _check_interface(interface: str) -> None:
    """Refuse an interface this machine does not have, in words (Cyclone's own error is a bare code)."""
    names = [name for _, name in socket.if_nameindex()]
    try:
        ipaddress.ip_address(interface)
    except ValueError:
        if interface not in names:
            raise DdsUnavailable(f"no network interface {interface!r} on this machine (it has {', '.join(names)}); "
                                 "give one of those to --ros2-interface") from None
        return
    family = socket.AF_INET6 if ":" in interface else socket.AF_INET
    with socket.socket(family, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind((interface, 0))
        except OSError:
            raise DdsUnavailable(f"no network interface with address {interface} on this machine (it has "
                                 f"{', '.join(names)}); give one of its addresses to --ros2-interface") from None


class DdsPublisher:
    """One domain participant with a writer per topic (made at the first message). ``problem`` gets one line
    per condition worth knowing about (a subscriber left, another publisher on our topics)."""

    def __init__(self, config: DdsConfig, problem: Callable[[str], None]) -> None:
        from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication
        from cyclonedds.core import DDSException
        from cyclonedds.domain import Domain, DomainParticipant

        self.config = config
        self._problem = problem
        self._lock = threading.Lock()
        self._writers: dict[str, Any] = {}
        self._matched: dict[str, int] = {}
        self._others: set[Any] = set()  # participants seen publishing on our topics
        if config.interface is not None:
            _check_interface(config.interface)
        try:
            xml = config.cyclone_xml()
            self._domain: Any = None if xml is None else Domain(config.domain_id, xml)
            self.participant: Any = DomainParticipant(config.domain_id)
            self._publications: Any = BuiltinDataReader(self.participant, BuiltinTopicDcpsPublication)
        except DDSException as exc:
            if exc.code == DDSException.DDS_RETCODE_PRECONDITION_NOT_MET:
                raise DdsUnavailable(f"DDS domain {config.domain_id} is already in use in this process with another "
                                     "configuration; give another --ros2-domain") from None
            where = f" on interface {config.interface}" if config.interface else ""
            raise DdsUnavailable(f"cannot start DDS in domain {config.domain_id}{where} ({exc}); check the "
                                 "interface (--ros2-interface: an address or name of this machine's, e.g. "
                                 "127.0.0.1) or CYCLONEDDS_URI") from None
        self._own = self.participant.get_guid()

    def _writer(self, ros_topic: str, cls: type) -> Any:
        from cyclonedds.pub import DataWriter
        from cyclonedds.topic import Topic

        if ros_topic not in self._writers:
            qos = TF_STATIC_QOS if ros_topic == TF_STATIC_TOPIC else self.config.qos
            topic: Any = Topic(self.participant, dds_topic(ros_topic), cls, qos=qos.dds())
            self._writers[ros_topic] = DataWriter(self.participant, topic, qos=qos.dds())
            self._matched[ros_topic] = 0
        return self._writers[ros_topic]

    def publish(self, ros_topic: str, message: Any) -> None:
        """Write one message (raises cyclonedds' DDSException when the write fails)."""
        with self._lock:
            self._writer(ros_topic, type(message)).write(message)

    def check(self) -> None:
        """Report subscribers that left and other participants publishing on our topics."""
        problems: list[str] = []
        with self._lock:
            left = []
            for ros_topic, writer in self._writers.items():
                now = writer.get_publication_matched_status().current_count
                if now < self._matched[ros_topic]:
                    left.append(f"{ros_topic} ({now} left)")
                self._matched[ros_topic] = now
            if left:
                problems.append(f"ros2: subscribers went away: {', '.join(left)}; publishing goes on")
            # /diagnostics and /tf_static have many publishers by design; our own namespace should have one.
            ours = {dds_topic(t) for t in self._writers if t not in (DIAGNOSTICS_TOPIC, TF_STATIC_TOPIC)}
            for pub in self._publications.take(64):
                topic, who = str(getattr(pub, "topic_name", "")), getattr(pub, "participant_key", None)
                if topic in ours and who != self._own and who not in self._others:
                    self._others.add(who)
                    problems.append(f"ros2: another publisher on {topic.removeprefix('rt')} in DDS domain "
                                    f"{self.config.domain_id}: two locators share the namespace; give each its "
                                    "own --ros2-namespace (or --ros2-domain)")
        # Outside the lock: a problem is itself published (on /diagnostics).
        for text in problems:
            self._problem(text)

    def matched(self, ros_topic: str) -> int:
        """Subscribers currently matched on ``ros_topic`` (0 before its first message)."""
        with self._lock:
            writer = self._writers.get(ros_topic)
            return 0 if writer is None else int(writer.get_publication_matched_status().current_count)

    def close(self) -> None:
        """Leave the domain now: delete the participant (its writers and readers with it) and the domain.

        cyclonedds deletes an entity when its Python object is collected; a reference kept elsewhere (an
        odometry subscriber the caller holds) would keep the participant in the domain, so delete it here."""
        with self._lock:
            for entity in (self.participant, self._domain):
                if entity is not None:
                    entity.__del__()
            self._writers.clear()
            self._publications = self.participant = self._domain = None


class OdometrySubscriber:
    """``nav_msgs/msg/Odometry`` on ``ros_topic`` to array poses (`array_pose` with the mounting), through an
    `OdometryWatch` that flags jumps and stops; ``callback`` gets every pose (from DDS's listener thread)."""

    def __init__(self, publisher: DdsPublisher, ros_topic: str, mount: Mount, watch: OdometryWatch,
                 callback: Callable[[ArrayPose], None] | None = None) -> None:
        from cyclonedds.core import Listener
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        from polo.ros2.messages import Odometry

        self.ros_topic = ros_topic
        self.mount = mount
        self.watch = watch
        self.callback = callback
        self._type = Odometry
        topic = Topic(publisher.participant, dds_topic(ros_topic), Odometry, qos=ODOMETRY_QOS.dds())
        self._reader = DataReader(publisher.participant, topic, qos=ODOMETRY_QOS.dds(),
                                  listener=Listener(on_data_available=self._on_data))

    def _on_data(self, reader: Any) -> None:
        for message in reader.take(16):
            if not isinstance(message, self._type):
                continue  # an InvalidSample: the publisher went away (dispose/unregister)
            pose = self.watch.update(array_pose(message, self.mount))
            if self.callback is not None:
                self.callback(pose)

    def latest(self) -> ArrayPose | None:
        """The latest pose, None before the first one or once odometry stopped (`OdometryWatch.latest`)."""
        return self.watch.latest()

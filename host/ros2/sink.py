"""The ROS 2 output of a run: its options (``--ros2``, ``--bag``, ``--mount`` ...) and the fix sink the run loop
feeds (`Ros2Sink`: ``fix(record)``, ``health(text)``, ``close()``).

Off by default: without ``--ros2`` no DDS participant exists and no port is opened; without ``--bag`` no file
is written. Faults of the ROS 2 side never stop the run nor touch its JSON Lines: DDS that cannot start is one
line on stderr and the run goes on without it; a failing write, a subscriber that leaves, another publisher
on our topics, odometry that jumps or stops are health lines (stderr and ``/diagnostics``). A bag path that
cannot be written is refused before the run starts.
"""

from __future__ import annotations

import argparse
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from polo.errors import PoloError
from polo.output import check_output_path, progress
from polo.ros2 import require
from polo.ros2.qos import TopicQos

DEFAULT_NAMESPACE = "polo"
DEFAULT_FRAME = "polo_array"
DEFAULT_PARENT = "base_link"
DEFAULT_ODOM = "/odom"


@dataclass(frozen=True)
class Ros2Options:
    """What ``add_ros2_options`` parsed: DDS (``dds`` True) and/or a ``bag`` path, the names, QoS and mounting."""

    dds: bool = False
    bag: str | None = None
    domain_id: int = 0
    namespace: str = DEFAULT_NAMESPACE
    interface: str | None = None
    qos: TopicQos = field(default_factory=TopicQos)
    mount: Any = None  # polo.ros2.convert.Mount, or None: no /tf_static
    frame_id: str = DEFAULT_FRAME
    parent_frame: str = DEFAULT_PARENT
    odom_topic: str = DEFAULT_ODOM


def _whole(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a whole number") from None


def add_ros2_options(parser: argparse.ArgumentParser) -> None:
    """The ROS 2 options of ``polo run`` and ``polo replay`` (and the names of ``polo bag``)."""
    g = parser.add_argument_group("ROS 2 output (off unless asked for)")
    g.add_argument("--ros2", action="store_true",
                   help="publish fixes, health and the mounting as ROS 2 topics over DDS (opens network ports)")
    g.add_argument("--bag", metavar="FILE.mcap", default=None, help="also write them as a ROS 2 MCAP bag")
    g.add_argument("--ros2-domain", metavar="ID", type=_whole, default=None,
                   help="DDS domain (default: $ROS_DOMAIN_ID, else 0)")
    g.add_argument("--ros2-namespace", metavar="NS", default=DEFAULT_NAMESPACE,
                   help=f"topic namespace (default {DEFAULT_NAMESPACE}: /{DEFAULT_NAMESPACE}/fixes, ...)")
    g.add_argument("--ros2-interface", metavar="ADDR", default=None,
                   help="the one network interface for DDS, an address or a name (127.0.0.1: this machine only); "
                        "default: $CYCLONEDDS_URI or Cyclone's choice")
    g.add_argument("--ros2-qos", choices=("reliable", "best-effort"), default="reliable",
                   help="reliability of the output topics (default reliable, as ROS 2's default profile)")
    g.add_argument("--ros2-depth", metavar="N", type=_whole, default=10, help="history depth (default 10)")
    g.add_argument("--ros2-odom", metavar="TOPIC", default=DEFAULT_ODOM,
                   help=f"nav_msgs/msg/Odometry input for the approach (default {DEFAULT_ODOM})")
    g.add_argument("--mount", metavar="X,Y,Z,YAW_DEG", default=None,
                   help="the array's mounting on the robot, published on /tf_static: centre in metres and yaw in "
                        "degrees about z in --mount-parent (broadside facing the robot's +x: yaw -90)")
    g.add_argument("--mount-parent", metavar="FRAME", default=DEFAULT_PARENT,
                   help=f"the frame --mount is given in (default {DEFAULT_PARENT})")


def ros2_options_from(args: argparse.Namespace) -> Ros2Options | None:
    """The validated options, None when neither ``--ros2`` nor ``--bag`` is given. Raises `PoloError` for bad
    values, a bag path that cannot be written, and a missing ros2 extra, all before the run starts."""
    dds, bag = bool(getattr(args, "ros2", False)), getattr(args, "bag", None)
    if not dds and bag is None:
        if getattr(args, "mount", None) is not None:
            raise PoloError("--mount only applies to ROS 2 output: add --ros2 and/or --bag FILE.mcap")
        return None
    require("cyclonedds", *(("mcap", "mcap_ros2") if bag is not None else ()))
    from polo.ros2.convert import Mount, TopicNames
    from polo.ros2.publisher import DdsConfig

    if bag is not None:
        check_output_path(bag)
        if not bag.endswith(".mcap"):
            raise PoloError(f"--bag {bag}: give a file name ending in .mcap (ROS 2's MCAP storage)")
    domain = args.ros2_domain if args.ros2_domain is not None else _env_domain()
    TopicNames(args.ros2_namespace)
    config = DdsConfig(domain_id=domain, interface=args.ros2_interface,
                       qos=TopicQos(reliable=args.ros2_qos == "reliable", depth=args.ros2_depth))
    return Ros2Options(dds=dds, bag=bag, domain_id=config.domain_id, namespace=args.ros2_namespace,
                       interface=args.ros2_interface, qos=config.qos,
                       mount=None if args.mount is None else Mount.parse(args.mount),
                       parent_frame=args.mount_parent, odom_topic=args.ros2_odom)


def _env_domain() -> int:
    text = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if not text:
        return 0
    try:
        return int(text)
    except ValueError:
        raise PoloError(f"ROS_DOMAIN_ID={text!r} is not a whole number; unset it or give --ros2-domain") from None


class Ros2Sink:
    """Fix records and health lines out as ROS 2 messages, over DDS and/or into a bag.

    ``emit`` writes a health line of the sink's own (the run's stderr health line, or the terminal view); the
    sink also publishes it on ``/diagnostics``. Bag stamps follow the stream: the mounting and health before
    the first fix are written with the first fix's stamp, later health with the latest fix's stamp, so that
    ``ros2 bag play`` plays them in order; DDS messages carry the wall clock until the first fix."""

    def __init__(self, options: Ros2Options, emit: Callable[[str], None],
                 clock_ns: Callable[[], int] = time.time_ns) -> None:
        from polo.ros2.bag import BagWriter
        from polo.ros2.convert import TopicNames
        from polo.ros2.publisher import DdsConfig, DdsPublisher, DdsUnavailable

        self.options = options
        self.names = TopicNames(options.namespace)
        self._emit = emit
        self._clock_ns = clock_ns
        self._lock = threading.Lock()
        self._stream_ns: int | None = None
        self._pending: list[tuple[str, Callable[[int], Any]]] = []
        self.bag = None if options.bag is None else BagWriter(options.bag, options.qos)
        self.dds: DdsPublisher | None = None
        self.odometry: Any = None
        from polo.ros2.fused import OdometryFusion

        self._fusion = OdometryFusion()
        if options.dds:
            try:
                self.dds = DdsPublisher(DdsConfig(options.domain_id, options.interface, options.qos), self._problem)
            except DdsUnavailable as exc:
                rest = " and to the bag" if self.bag is not None else ""
                progress(f"ros2: {exc}; the fixes go on as JSON Lines{rest}")
        if options.mount is not None:
            from polo.ros2.convert import TF_STATIC_TOPIC, mount_message

            self._send(TF_STATIC_TOPIC, lambda ns: mount_message(options.mount, options.parent_frame,
                                                                 options.frame_id, ns))

    def _problem(self, text: str) -> None:
        self._emit(text)
        self.health(text)

    def _send(self, topic: str, build: Callable[[int], Any], stamp_ns: int | None = None) -> None:
        """Publish and record ``build(stamp)``; a stamp of None follows the stream (see the class docstring)."""
        from cyclonedds.core import DDSException

        failed = None
        with self._lock:
            if self.bag is not None:
                try:
                    self._record(topic, build, stamp_ns)
                except OSError as exc:
                    failed = (f"ros2: writing the bag {self.bag.path} failed ({exc.strerror or exc}); the bag stopped "
                              f"(what was written is in {self.bag.path.name}.partial), the fixes go on")
                    self.bag.discard(keep_partial=True)
                    self.bag = None
            if stamp_ns is not None:
                self._stream_ns = stamp_ns
        if failed is not None:
            self._problem(failed)
        dds = self.dds
        if dds is not None:
            when = next(t for t in (stamp_ns, self._stream_ns, self._clock_ns()) if t is not None)
            try:
                dds.publish(topic, build(when))
            except DDSException as exc:
                self.dds = None
                dds.close()
                self._problem(f"ros2: publishing on {topic} failed ({exc}); DDS output stopped, the fixes go on")

    def _record(self, topic: str, build: Callable[[int], Any], stamp_ns: int | None) -> None:
        assert self.bag is not None
        if stamp_ns is None and self._stream_ns is None:
            self._pending.append((topic, build))
            return
        if stamp_ns is not None and self._stream_ns is None:
            for held_topic, held in self._pending:
                self.bag.write(held_topic, held(stamp_ns), stamp_ns)
            self._pending.clear()
        when = stamp_ns if stamp_ns is not None else self._stream_ns
        assert when is not None
        self.bag.write(topic, build(when), when)

    def fix(self, record: dict[str, Any]) -> None:
        """One fix record (`polo.fixes.fix_record`) out on its topics."""
        from polo.ros2.convert import fix_messages, stamp_ns

        when = stamp_ns(record)
        for topic, message in fix_messages(record, self.names, self.options.frame_id):
            self._send(topic, _fixed(message), when)
        if self.dds is not None:
            self.dds.check()
        if self.odometry is not None:
            pose = self.odometry.latest()
            if pose is not None:
                fused = self._fusion.add(record, pose, self.odometry.watch.jumps)
                if fused is not None:
                    self.fused(str(record["epc"]), fused.position_m, fused.cov_m2, when, pose.frame_id)

    def fused(self, epc: str, position_m: Any, cov_m2: Any, stamp_ns: int, frame_id: str = "odom") -> None:
        """The approach's fused far position of ``epc`` (`polo.localize.fusion.FusedPosition`) in the odometry
        frame."""
        from polo.ros2.convert import fused_message

        topic, message = fused_message(epc, position_m, cov_m2, stamp_ns, frame_id, self.names)
        self._send(topic, _fixed(message), stamp_ns)

    def health(self, text: str) -> None:
        """One health line out on ``/diagnostics``."""
        from polo.ros2.convert import DIAGNOSTICS_TOPIC, health_message

        self._send(DIAGNOSTICS_TOPIC, lambda ns: health_message(text, ns, self.names))

    def tee(self, health: Callable[[str], None]) -> Callable[[str], None]:
        """A health callback that writes the run's own line and publishes it too."""
        def both(text: str) -> None:
            health(text)
            self.health(text)
        return both

    def subscribe_odometry(self, callback: Callable[[Any], None] | None = None) -> Any:
        """Odometry in (`polo.ros2.publisher.OdometrySubscriber`, poses of the array through an
        `polo.ros2.odometry.OdometryWatch`); None without DDS."""
        from polo.ros2.convert import Mount
        from polo.ros2.odometry import OdometryWatch
        from polo.ros2.publisher import OdometrySubscriber

        if self.dds is None:
            return None
        watch = OdometryWatch(self.options.odom_topic, self._problem)
        self.odometry = OdometrySubscriber(self.dds, self.options.odom_topic, self.options.mount or Mount(), watch,
                                           callback)
        return self.odometry

    def close(self) -> None:
        """Finish the bag (written in place only now) and leave the DDS domain."""
        with self._lock:
            if self.bag is not None:
                when = self._stream_ns if self._stream_ns is not None else self._clock_ns()
                for topic, held in self._pending:
                    self.bag.write(topic, held(when), when)
                self._pending.clear()
                self.bag.close()
                progress(f"wrote {self.bag.count} ROS 2 messages to {self.bag.path}")
        self.odometry = None
        if self.dds is not None:
            self.dds.close()
            self.dds = None


def _fixed(message: Any) -> Callable[[int], Any]:
    """A message builder for a message whose stamp is already set."""
    return lambda _ns: message

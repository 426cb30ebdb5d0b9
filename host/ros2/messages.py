"""ROS 2 message types as Cyclone DDS IDL structs, with ROS 2's own DDS type names, and their ``.msg`` text.

Written from the ROS 2 message specifications (common_interfaces: std_msgs, geometry_msgs, nav_msgs,
diagnostic_msgs; geometry2: tf2_msgs; rcl_interfaces: builtin_interfaces). ROS 2's rosidl maps
``pkg/msg/Type`` onto the DDS type ``pkg::msg::dds_::Type_``; field order, types and fixed array lengths
are the specification's, so the CDR layout (XCDR1, classic CDR: the representation ROS 2's RMWs use) is the
one a ROS 2 node decodes. ROS 2 ``byte`` is IDL ``octet``.

`definition` writes the concatenated ``.msg`` text that rosbag2 embeds in MCAP schemas (top-level fields, then
every nested type after a line of 80 ``=`` and ``MSG: pkg/Type``), from these classes: one source of truth.
This module imports cyclonedds: import it only when ROS 2 output is asked for (`polo.ros2.require`).
"""

# No `from __future__ import annotations`: cyclonedds resolves the field annotations as real types.
import typing
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from cyclonedds.idl import IdlStruct
from cyclonedds.idl import types as t

if TYPE_CHECKING:  # what the IDL annotations hold, for mypy (cyclonedds' own mypy plugin is not configured)
    Covariance6x6 = list[float]
else:
    Covariance6x6 = t.array[t.float64, 36]


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: t.int32 = 0
    nanosec: t.uint32 = 0


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
class String(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    data: str = ""


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0


@dataclass
class Vector3Stamped(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3Stamped_"):
    header: Header = field(default_factory=Header)
    vector: Vector3 = field(default_factory=Vector3)


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0


@dataclass
class PointStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PointStamped_"):
    header: Header = field(default_factory=Header)
    point: Point = field(default_factory=Point)


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0
    w: t.float64 = 1.0


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose = field(default_factory=Pose)
    covariance: Covariance6x6 = field(default_factory=lambda: [0.0] * 36)


@dataclass
class PoseWithCovarianceStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"):
    header: Header = field(default_factory=Header)
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3 = field(default_factory=Vector3)
    angular: Vector3 = field(default_factory=Vector3)


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist = field(default_factory=Twist)
    covariance: Covariance6x6 = field(default_factory=lambda: [0.0] * 36)


@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)
    twist: TwistWithCovariance = field(default_factory=TwistWithCovariance)


@dataclass
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3 = field(default_factory=Vector3)
    rotation: Quaternion = field(default_factory=Quaternion)


@dataclass
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    transform: Transform = field(default_factory=Transform)


if TYPE_CHECKING:
    TransformSequence = list[TransformStamped]
else:
    TransformSequence = t.sequence[TransformStamped]


@dataclass
class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
    transforms: TransformSequence = field(default_factory=list)


@dataclass
class KeyValue(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
    key: str = ""
    value: str = ""


if TYPE_CHECKING:
    KeyValueSequence = list[KeyValue]
else:
    KeyValueSequence = t.sequence[KeyValue]


@dataclass
class DiagnosticStatus(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
    """``level``: OK 0, WARN 1, ERROR 2, STALE 3 (the specification's byte constants)."""

    level: t.byte = 0
    name: str = ""
    message: str = ""
    hardware_id: str = ""
    values: KeyValueSequence = field(default_factory=list)


if TYPE_CHECKING:
    StatusSequence = list[DiagnosticStatus]
else:
    StatusSequence = t.sequence[DiagnosticStatus]


@dataclass
class DiagnosticArray(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticArray_"):
    header: Header = field(default_factory=Header)
    status: StatusSequence = field(default_factory=list)


DIAGNOSTIC_OK, DIAGNOSTIC_WARN, DIAGNOSTIC_ERROR, DIAGNOSTIC_STALE = 0, 1, 2, 3


def ros_type(cls: type) -> str:
    """The ROS 2 type name of a DDS type: ``geometry_msgs::msg::dds_::Vector3_`` -> ``geometry_msgs/msg/Vector3``."""
    package, _, _, name = cls.__idl_typename__.split("::")  # type: ignore[attr-defined]
    return f"{package}/msg/{name.removesuffix('_')}"


def _field_type(hint: Any) -> tuple[str, type | None]:
    """The ``.msg`` type of one annotation, and the nested struct it refers to (if any)."""
    if isinstance(hint, type) and issubclass(hint, IdlStruct):
        package, _, name = ros_type(hint).split("/")
        return f"{package}/{name}", hint
    if hint is str:
        return "string", None
    meta = typing.get_args(hint)[1]
    if isinstance(meta, str):
        return meta, None
    inner, nested = _field_type(meta.subtype)
    if isinstance(meta, t.array):
        return f"{inner}[{meta.length}]", nested
    return f"{inner}[]", nested


def _fields(cls: type) -> tuple[list[str], list[type]]:
    lines, nested = [], []
    for name, hint in typing.get_type_hints(cls, include_extras=True).items():
        text, sub = _field_type(hint)
        lines.append(f"{text} {name}")
        if sub is not None:
            nested.append(sub)
    return lines, nested


def definition(cls: type) -> str:
    """The concatenated ``.msg`` definition of ``cls`` (rosbag2's MCAP schema text, encoding ``ros2msg``)."""
    top, pending = _fields(cls)
    parts = ["\n".join(top)]
    seen: set[type] = set()
    while pending:
        sub = pending.pop(0)
        if sub in seen:
            continue
        seen.add(sub)
        lines, more = _fields(sub)
        package, _, name = ros_type(sub).split("/")
        parts.append("=" * 80 + f"\nMSG: {package}/{name}\n" + "\n".join(lines))
        pending.extend(more)
    return "\n".join(parts) + "\n"

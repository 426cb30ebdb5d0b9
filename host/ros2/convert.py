"""From POLO's fix records (`polo.fixes`) and health lines to ROS 2 messages, and from odometry to the approach's
poses.

Topics (ROS names; DDS topic names add ``rt``), ``NS`` the namespace (default ``polo``), ``EPC`` in lower case:

- ``/NS/fixes`` ``std_msgs/msg/String``: every fix record as its JSON Lines line, verbatim (the base contract,
  EPC, uncertainty, flags and all; what a bag is read back from).
- ``/NS/tag_EPC/bearing`` ``geometry_msgs/msg/Vector3Stamped``: a far fix's unit bearing in the array frame,
  (sin theta, cos theta, 0): x along the array, y broadside, z up (the array plane holds the bearing).
- ``/NS/tag_EPC/point`` ``geometry_msgs/msg/PointStamped`` and ``/NS/tag_EPC/pose``
  ``geometry_msgs/msg/PoseWithCovarianceStamped``: a near fix's position in the array frame, z = 0; the pose's
  covariance (row-major 6 x 6 over x, y, z, roll, pitch, yaw) holds NRP's 2 x 2 in x, y and
  `UNKNOWN_VARIANCE` on the diagonal for z and the rotations (a tag position has no orientation).
- ``/NS/tag_EPC/fused`` ``PoseWithCovarianceStamped``: the approach's fused far position (`polo.localize.fusion`)
  in the odometry frame, covariance filled likewise.
- ``/diagnostics`` ``diagnostic_msgs/msg/DiagnosticArray``: each health line, WARN (or OK for "ok: ..." lines),
  name ``polo/NS``.
- ``/tf_static`` ``tf2_msgs/msg/TFMessage``: the array's mounting, parent frame (``base_link``) to the array frame
  (``polo_array``), from ``--mount X,Y,Z,YAW_DEG`` (metres, degrees about the parent's z, REP 103).

Stamps: the fix's ``utc`` (capture start + sample time); a record without one (no wall-clock start) is stamped
with its ``time_s`` since the capture started.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np

from polo.errors import PoloError
from polo.fixes import fix_line
from polo.localize.fusion import wrap_rad
from polo.ros2 import messages as m

# Variance (m^2 or rad^2) of the components a fix does not measure, so that consumers weighting by covariance
# (robot_localization and the like) ignore them.
UNKNOWN_VARIANCE = 1e6
_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


@dataclass(frozen=True)
class Mount:
    """The array frame on the robot: its centre at (x, y, z) in the parent frame, turned by ``yaw_rad`` about
    the parent's z (counter-clockwise, REP 103). The array's broadside (+y) faces the robot's +x at yaw -90 deg."""

    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    yaw_rad: float = 0.0

    @classmethod
    def parse(cls, text: str) -> Mount:
        """``X,Y,Z,YAW_DEG`` (metres, degrees)."""
        try:
            x, y, z, yaw = (float(v) for v in text.split(","))
        except ValueError:
            raise PoloError(f"--mount {text!r} must be X,Y,Z,YAW_DEG (metres, degrees), e.g. 0.2,0,0.5,-90") from None
        if not all(math.isfinite(v) for v in (x, y, z, yaw)):
            raise PoloError(f"--mount {text!r} holds a non-finite number; give e.g. 0.2,0,0.5,-90")
        return cls(x, y, z, math.radians(yaw))


@dataclass(frozen=True)
class TopicNames:
    """ROS names of the output topics under ``namespace`` (see the module docstring)."""

    namespace: str = "polo"

    def __post_init__(self) -> None:
        tokens = self.namespace.strip("/").split("/")
        if not all(_TOKEN.fullmatch(tok) for tok in tokens):
            raise PoloError(f"ROS 2 namespace {self.namespace!r} must be names of letters, digits and _ "
                            "separated by /, not starting with a digit (e.g. polo or robot1/polo)")

    @property
    def base(self) -> str:
        return "/" + self.namespace.strip("/")

    @property
    def fixes(self) -> str:
        return f"{self.base}/fixes"

    def tag(self, epc: str, leaf: str) -> str:
        token = re.sub(r"[^a-z0-9_]", "_", str(epc).lower())
        return f"{self.base}/tag_{token}/{leaf}"


DIAGNOSTICS_TOPIC = "/diagnostics"
TF_STATIC_TOPIC = "/tf_static"


def dds_topic(ros_name: str) -> str:
    """ROS 2's DDS topic name of a ROS topic: ``/polo/fixes`` -> ``rt/polo/fixes``."""
    return "rt" + ros_name


def stamp_ns(record: dict[str, Any]) -> int:
    """A fix record's stamp in nanoseconds (UTC since the epoch, else since the capture started)."""
    utc = record.get("utc")
    if utc:
        when = datetime.fromisoformat(str(utc).replace("Z", "+00:00"))
        return int(when.timestamp()) * 1_000_000_000 + when.microsecond * 1000
    return int(round(float(record.get("time_s") or 0.0) * 1e9))


def ros_time(ns: int) -> m.Time:
    return m.Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def time_ns(stamp: m.Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def pose_covariance(cov_m2: Any) -> list[float]:
    """The 6 x 6 row-major covariance of a planar position: ``cov_m2`` (2 x 2) in x, y, the rest unknown."""
    cov = np.diag([0.0, 0.0, UNKNOWN_VARIANCE, UNKNOWN_VARIANCE, UNKNOWN_VARIANCE, UNKNOWN_VARIANCE])
    cov[:2, :2] = np.asarray(cov_m2, dtype=float)
    return [float(v) for v in cov.ravel()]


def _position(x_m: float, y_m: float, cov_m2: Any, header: m.Header) -> m.PoseWithCovarianceStamped:
    return m.PoseWithCovarianceStamped(header, m.PoseWithCovariance(m.Pose(m.Point(x_m, y_m, 0.0), m.Quaternion()),
                                                                    pose_covariance(cov_m2)))


def fix_messages(record: dict[str, Any], names: TopicNames, frame_id: str) -> list[tuple[str, Any]]:
    """The (ROS topic, message) pairs of one fix record."""
    header = m.Header(ros_time(stamp_ns(record)), frame_id)
    out: list[tuple[str, Any]] = [(names.fixes, m.String(fix_line(record)))]
    epc = record.get("epc") or "unknown"
    if record.get("theta_deg") is not None:
        theta = math.radians(float(record["theta_deg"]))
        out.append((names.tag(epc, "bearing"), m.Vector3Stamped(header, m.Vector3(math.sin(theta), math.cos(theta)))))
    if record.get("x_m") is not None and record.get("y_m") is not None:
        x, y = float(record["x_m"]), float(record["y_m"])
        out.append((names.tag(epc, "point"), m.PointStamped(header, m.Point(x, y, 0.0))))
        out.append((names.tag(epc, "pose"), _position(x, y, record.get("cov_m2") or np.zeros((2, 2)), header)))
    return out


def fused_message(epc: str, position_m: Any, cov_m2: Any, when_ns: int, frame_id: str,
                  names: TopicNames) -> tuple[str, m.PoseWithCovarianceStamped]:
    """The approach's fused far position (world = odometry frame ``frame_id``) as a pose with covariance."""
    p = np.asarray(position_m, dtype=float)
    return names.tag(epc, "fused"), _position(float(p[0]), float(p[1]), cov_m2, m.Header(ros_time(when_ns), frame_id))


def health_message(text: str, when_ns: int, names: TopicNames) -> m.DiagnosticArray:
    """One health line as a diagnostics array of one status (OK for "ok: ..." lines, else WARN)."""
    level = m.DIAGNOSTIC_OK if text.startswith("ok:") else m.DIAGNOSTIC_WARN
    status = m.DiagnosticStatus(level=level, name=f"polo{names.base}", message=text, hardware_id=names.base.strip("/"))
    return m.DiagnosticArray(m.Header(ros_time(when_ns), ""), [status])


def mount_message(mount: Mount, parent_frame: str, frame_id: str, when_ns: int) -> m.TFMessage:
    """The static transform parent -> array frame."""
    half = mount.yaw_rad / 2
    transform = m.Transform(m.Vector3(mount.x_m, mount.y_m, mount.z_m), m.Quaternion(0.0, 0.0, math.sin(half),
                                                                                     math.cos(half)))
    return m.TFMessage([m.TransformStamped(m.Header(ros_time(when_ns), parent_frame), frame_id, transform)])


@dataclass(frozen=True)
class ArrayPose:
    """The array's pose in the odometry frame, as the approach wants it (`polo.approach.OdometryPose`):
    ``xy_m`` the array centre, ``heading_rad`` the world bearing of its broadside (from +y towards +x, like the
    array's directions), their uncertainties, the odometry's stamp and frame; ``jumped``: the odometry jumped
    before this pose (bearings from before it no longer fit the same frame)."""

    xy_m: np.ndarray
    heading_rad: float
    cov_m2: np.ndarray
    heading_std_rad: float
    stamp_s: float
    frame_id: str = "odom"
    jumped: bool = False


def array_pose(odometry: m.Odometry, mount: Mount) -> ArrayPose:
    """The array's pose from the base's odometry (REP 103: yaw counter-clockwise from the odometry frame's x).

    The broadside's angle from x is yaw + mount yaw + 90 deg, and a bearing b from +y towards +x is the angle
    90 deg - b from x, so heading = -(yaw + mount yaw)."""
    q = odometry.pose.pose.orientation
    yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
    c, s = math.cos(yaw), math.sin(yaw)
    p = odometry.pose.pose.position
    xy = np.array([p.x + c * mount.x_m - s * mount.y_m, p.y + s * mount.x_m + c * mount.y_m])
    cov = np.asarray(odometry.pose.covariance, dtype=float).reshape(6, 6)
    heading = -(yaw + mount.yaw_rad)
    return ArrayPose(xy, float(wrap_rad(heading)), cov[:2, :2].copy(),
                     math.sqrt(max(cov[5, 5], 0.0)), time_ns(odometry.header.stamp) / 1e9,
                     odometry.header.frame_id or "odom")


def record_from_string(message: Any) -> dict[str, Any]:
    """A fix record back from its ``/NS/fixes`` message (any object with a ``data`` string)."""
    record = json.loads(message.data)
    if not isinstance(record, dict) or record.get("type") != "fix":
        raise PoloError("a /fixes message is not a POLO fix record; is this a POLO bag?")
    return record

"""Fix records and odometry to ROS 2 messages and back: frames, stamps, names."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("cyclonedds")

from polo.errors import PoloError  # noqa: E402
from polo.ros2 import messages as m  # noqa: E402
from polo.ros2.convert import (  # noqa: E402
    Mount,
    TopicNames,
    array_pose,
    fix_messages,
    fused_message,
    stamp_ns,
)


def _odometry(x: float, y: float, yaw: float) -> m.Odometry:
    pose = m.Pose(m.Point(x, y, 0.0), m.Quaternion(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)))
    return m.Odometry(m.Header(m.Time(12, 5), "odom"), "base_link", m.PoseWithCovariance(pose, [0.0] * 36))


def test_array_pose_turns_array_bearings_into_odometry_bearings() -> None:
    """For a tag anywhere, its bearing seen in the array frame plus the pose's heading is its bearing from the
    array centre in the odometry frame (both from +y towards +x), for any base pose and mounting."""
    rng = np.random.default_rng(5)
    for _ in range(50):
        base = rng.uniform(-5, 5, 2)
        yaw = rng.uniform(-np.pi, np.pi)
        mount = Mount(*rng.uniform(-0.5, 0.5, 3), rng.uniform(-np.pi, np.pi))
        tag = rng.uniform(-8, 8, 2)
        pose = array_pose(_odometry(float(base[0]), float(base[1]), yaw), mount)

        def rot(a: float) -> np.ndarray:
            return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])

        centre = base + rot(yaw) @ np.array([mount.x_m, mount.y_m])
        in_array = rot(mount.yaw_rad).T @ (rot(yaw).T @ (tag - base) - np.array([mount.x_m, mount.y_m]))
        body = math.atan2(in_array[0], in_array[1])
        world = math.atan2(*(tag - centre))
        np.testing.assert_allclose(pose.xy_m, centre, atol=1e-12)
        assert math.remainder(body + pose.heading_rad - world, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
        assert pose.stamp_s == pytest.approx(12.000000005) and pose.frame_id == "odom"


def test_records_without_wall_clock_are_stamped_with_capture_time() -> None:
    record = {"type": "fix", "utc": None, "time_s": 2.5, "epc": "3000ABCD", "mode": "far", "theta_deg": 90.0}
    assert stamp_ns(record) == 2_500_000_000
    topics = [topic for topic, _ in fix_messages(record, TopicNames("robot/polo"), "polo_array")]
    assert topics == ["/robot/polo/fixes", "/robot/polo/tag_3000abcd/bearing"]
    bearing = fix_messages(record, TopicNames(), "polo_array")[1][1]
    assert (bearing.header.stamp.sec, bearing.header.stamp.nanosec) == (2, 500_000_000)
    assert bearing.vector.x == pytest.approx(1.0) and bearing.vector.y == pytest.approx(0.0, abs=1e-15)


def test_fused_position_is_a_pose_in_the_odometry_frame() -> None:
    topic, msg = fused_message("E2", np.array([1.5, 2.5]), np.array([[0.04, 0.01], [0.01, 0.09]]), 7, "odom",
                               TopicNames())
    assert topic == "/polo/tag_e2/fused" and msg.header.frame_id == "odom"
    assert (msg.pose.pose.position.x, msg.pose.pose.position.y) == (1.5, 2.5)
    assert msg.pose.covariance[:2] == [0.04, 0.01] and msg.pose.covariance[6:8] == [0.01, 0.09]


def test_names_follow_ros_rules() -> None:
    for bad in ("", "9lives", "polo//x", "polo-x", "a b"):
        with pytest.raises(PoloError, match="namespace"):
            TopicNames(bad)
    assert TopicNames("/robot1/polo/").fixes == "/robot1/polo/fixes"
    assert m.ros_type(m.PoseWithCovarianceStamped) == "geometry_msgs/msg/PoseWithCovarianceStamped"
    assert m.definition(m.Vector3Stamped).splitlines()[:2] == ["std_msgs/Header header", "geometry_msgs/Vector3 vector"]


def test_odometry_poses_drive_the_bearing_fusion_to_the_tag() -> None:
    """Array-frame bearings of a tag seen from poses along a robot's path, with the poses from its odometry
    messages, fuse (`polo.localize.fusion`, as the approach builds its bearings) to the tag in the odometry
    frame."""
    from polo.localize.fusion import Bearing, fuse_bearings

    mount = Mount(0.25, 0.05, 0.4, math.radians(-90.0))
    tag = np.array([4.0, 1.5])
    bearings = []
    for k in range(6):
        x, y, yaw = 0.3 * k, 0.15 * (-1) ** k, math.radians(5.0 * k)
        pose = array_pose(_odometry(x, y, yaw), mount)
        # The truth in the array frame, straight from the geometry (not from array_pose).
        c, s = math.cos(yaw + mount.yaw_rad), math.sin(yaw + mount.yaw_rad)
        centre = np.array([x + math.cos(yaw) * mount.x_m - math.sin(yaw) * mount.y_m,
                           y + math.sin(yaw) * mount.x_m + math.cos(yaw) * mount.y_m])
        d = tag - centre
        in_array = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        theta = math.atan2(in_array[0], in_array[1])
        bearings.append(Bearing(pose.xy_m, pose.cov_m2 + 1e-4 * np.eye(2), theta + pose.heading_rad,
                                math.radians(1.0), 0.01))
    fused = fuse_bearings(bearings)
    assert fused.observable and not fused.rejected
    np.testing.assert_allclose(fused.position_m, tag, atol=1e-3)

"""A bag written by `polo bag` read by rosbags, a reader that shares no code with ours or with mcap's own: it uses
its bundled ROS 2 Humble type store, so types, stamps and values are checked against ROS 2's definitions."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

pytest.importorskip("rosbags")
pytest.importorskip("mcap_ros2")

from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from polo.cli.main import main  # noqa: E402

FAR = {"type": "fix", "utc": "2026-12-17T10:00:00.25Z", "sample": 1000, "time_s": 0.25,
       "epc": "E200000000000000000000AA", "mode": "far", "frame": "array", "theta_deg": 30.0, "theta_std_deg": 1.0,
       "paths_deg": [30.0], "packets": 8, "channel_hz": 915.25e6, "los": "unknown", "flags": []}
NEAR = {"type": "fix", "utc": "2026-12-17T10:00:01Z", "sample": 5000, "time_s": 1.25,
        "epc": "E200000000000000000000BB", "mode": "near", "frame": "array", "x_m": 0.1, "y_m": 0.5,
        "cov_m2": [[0.0001, 0.0], [0.0, 0.0004]], "packets": 8, "channel_hz": 915.25e6, "los": "los", "flags": []}


def test_rosbags_reads_our_bag_with_ros2_humble_types(tmp_path: Path) -> None:
    fixes = tmp_path / "fixes.jsonl"
    fixes.write_text(json.dumps(FAR) + "\n" + json.dumps(NEAR) + "\n")
    bag = tmp_path / "run.mcap"
    assert main(["bag", str(fixes), "--out", str(bag), "--mount", "0.3,0,0.5,0"]) == 0
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        messages = [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    assert types["/tf_static"] == "tf2_msgs/msg/TFMessage"
    assert types["/polo/tag_e200000000000000000000aa/bearing"] == "geometry_msgs/msg/Vector3Stamped"
    assert types["/polo/tag_e200000000000000000000bb/pose"] == "geometry_msgs/msg/PoseWithCovarianceStamped"
    by_topic = {topic: (t, m) for topic, t, m in messages}
    t_ns, bearing = by_topic["/polo/tag_e200000000000000000000aa/bearing"]
    assert t_ns == 1797501600_250000000
    assert (bearing.header.stamp.sec, bearing.header.stamp.nanosec) == (1797501600, 250000000)
    assert bearing.vector.x == pytest.approx(0.5) and bearing.vector.y == pytest.approx(math.sqrt(0.75))
    _, pose = by_topic["/polo/tag_e200000000000000000000bb/pose"]
    assert (pose.pose.pose.position.x, pose.pose.pose.position.y) == (0.1, 0.5)
    assert pose.pose.covariance[0] == 0.0001 and pose.pose.covariance[7] == 0.0004
    _, tf = by_topic["/tf_static"]
    assert tf.transforms[0].transform.translation.x == 0.3 and tf.transforms[0].child_frame_id == "polo_array"
    strings = [json.loads(m.data) for topic, _, m in messages if topic == "/polo/fixes"]
    assert strings == [FAR, NEAR]

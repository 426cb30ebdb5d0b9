"""ROS 2 topics over DDS, received by an independent peer in another process.

The peer is a plain Cyclone DDS program with the ROS 2 types written here from the ROS 2 message
specifications (common_interfaces, geometry2, rcl_interfaces), not from polo.ros2.messages: it matches our
writers only if type names and member layout agree (Cyclone checks XTypes assignability when both sides carry
type information), and decodes the CDR itself. Everything runs on loopback (127.0.0.1, unicast discovery), in a
domain of its own per test.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("cyclonedds")

from polo.ros2.convert import Mount  # noqa: E402
from polo.ros2.odometry import OdometryLimits, OdometryWatch  # noqa: E402
from polo.ros2.sink import Ros2Options, Ros2Sink  # noqa: E402

PEER = textwrap.dedent('''
    import dataclasses, json, sys, time
    from dataclasses import dataclass, field
    from cyclonedds.core import Policy, Qos
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.idl import IdlStruct
    from cyclonedds.idl import types as t
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
    from cyclonedds.util import duration

    # builtin_interfaces/msg/Time: int32 sec, uint32 nanosec
    @dataclass
    class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
        sec: t.int32
        nanosec: t.uint32

    # std_msgs/msg/Header: builtin_interfaces/Time stamp, string frame_id
    @dataclass
    class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
        stamp: Time
        frame_id: str

    @dataclass
    class String(IdlStruct, typename="std_msgs::msg::dds_::String_"):
        data: str

    @dataclass
    class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
        x: t.float64
        y: t.float64
        z: t.float64

    @dataclass
    class Vector3Stamped(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3Stamped_"):
        header: Header
        vector: Vector3

    @dataclass
    class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
        x: t.float64
        y: t.float64
        z: t.float64

    @dataclass
    class PointStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PointStamped_"):
        header: Header
        point: Point

    @dataclass
    class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
        x: t.float64
        y: t.float64
        z: t.float64
        w: t.float64

    @dataclass
    class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
        position: Point
        orientation: Quaternion

    # geometry_msgs/msg/PoseWithCovariance: Pose pose, float64[36] covariance
    @dataclass
    class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
        pose: Pose
        covariance: t.array[t.float64, 36]

    @dataclass
    class PoseWithCovarianceStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"):
        header: Header
        pose: PoseWithCovariance

    @dataclass
    class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
        linear: Vector3
        angular: Vector3

    @dataclass
    class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
        twist: Twist
        covariance: t.array[t.float64, 36]

    # nav_msgs/msg/Odometry: Header header, string child_frame_id, PoseWithCovariance pose,
    # TwistWithCovariance twist
    @dataclass
    class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
        header: Header
        child_frame_id: str
        pose: PoseWithCovariance
        twist: TwistWithCovariance

    @dataclass
    class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
        translation: Vector3
        rotation: Quaternion

    @dataclass
    class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
        header: Header
        child_frame_id: str
        transform: Transform

    @dataclass
    class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
        transforms: t.sequence[TransformStamped]

    @dataclass
    class KeyValue(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
        key: str
        value: str

    # diagnostic_msgs/msg/DiagnosticStatus: byte level, string name, string message, string hardware_id,
    # KeyValue[] values
    @dataclass
    class DiagnosticStatus(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
        level: t.byte
        name: str
        message: str
        hardware_id: str
        values: t.sequence[KeyValue]

    @dataclass
    class DiagnosticArray(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticArray_"):
        header: Header
        status: t.sequence[DiagnosticStatus]

    def qos(transient_local=False, depth=10):
        return Qos(Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
                   Policy.Durability.TransientLocal if transient_local else Policy.Durability.Volatile,
                   Policy.History.KeepLast(depth), Policy.DataRepresentation(use_cdrv0_representation=True))

    mode, domain = sys.argv[1], int(sys.argv[2])
    dp = DomainParticipant(domain)
    if mode == "listen":
        wanted = json.loads(sys.argv[3])  # {dds topic: type name}
        readers = {name: DataReader(dp, Topic(dp, name, globals()[kind]),
                                    qos=qos(name == "rt/tf_static", 1 if name == "rt/tf_static" else 10))
                   for name, kind in wanted.items()}
        print("ready", flush=True)
        got = set()
        end = time.time() + float(sys.argv[4])
        while time.time() < end and got != set(readers):
            for name, reader in readers.items():
                for sample in reader.take(10):
                    got.add(name)
                    print(json.dumps({"topic": name, "sample": dataclasses.asdict(sample)}), flush=True)
            time.sleep(0.02)
        print("done", flush=True)
        time.sleep(float(sys.argv[5]) if len(sys.argv) > 5 else 0.0)
    elif mode == "odom":
        writer = DataWriter(dp, Topic(dp, "rt/odom", Odometry), qos=qos())
        while writer.get_publication_matched_status().current_count == 0:
            time.sleep(0.02)
        # Matching is asymmetric: the reader may learn of this writer later, and a best-effort reader drops
        # what comes before.
        time.sleep(0.5)
        print("ready", flush=True)
        zero = [0.0] * 36
        for k, (x, y, yaw) in enumerate(json.loads(sys.argv[3])):
            cov = list(zero)
            cov[0], cov[7], cov[35] = 0.01, 0.02, 0.0004
            pose = Pose(Point(x, y, 0.0), Quaternion(0.0, 0.0, __import__("math").sin(yaw / 2),
                                                     __import__("math").cos(yaw / 2)))
            stamp = Time(1000 + k // 20, (k % 20) * 50_000_000)
            writer.write(Odometry(Header(stamp, "odom"), "base_link", PoseWithCovariance(pose, cov),
                                  TwistWithCovariance(Twist(Vector3(0, 0, 0), Vector3(0, 0, 0)), zero)))
            time.sleep(0.05)
        print("done", flush=True)
        time.sleep(0.5)  # the last samples leave before the participant goes away
    elif mode == "rival":
        writer = DataWriter(dp, Topic(dp, "rt/polo/fixes", String), qos=qos())
        end = time.time() + float(sys.argv[3])
        while time.time() < end:
            writer.write(String("{}"))
            time.sleep(0.05)
''')

LOOPBACK = ('<CycloneDDS><Domain Id="any"><General><Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces>'
            '<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>'
            '<MaxAutoParticipantIndex>30</MaxAutoParticipantIndex><Peers><Peer address="127.0.0.1"/></Peers>'
            '<LeaseDuration>1s</LeaseDuration></Discovery></Domain></CycloneDDS>')

EPC_FAR, EPC_NEAR = "E2000000000000000000000A", "E2000000000000000000000B"
FAR: dict[str, Any] = {
    "type": "fix", "utc": "2026-12-17T10:00:00.123456Z", "sample": 1234567, "time_s": 0.308642, "epc": EPC_FAR,
    "mode": "far", "frame": "array", "theta_deg": 12.345, "theta_std_deg": 1.2, "paths_deg": [12.3, -40.1],
    "packets": 8, "channel_hz": 922503700.0, "los": "unknown", "flags": []}
NEAR: dict[str, Any] = {
    "type": "fix", "utc": "2026-12-17T10:00:01.5Z", "sample": 1634567, "time_s": 0.408642, "epc": EPC_NEAR,
    "mode": "near", "frame": "array", "x_m": 0.12, "y_m": 0.95, "cov_m2": [[0.0004, 0.0001], [0.0001, 0.0009]],
    "packets": 8, "channel_hz": 922503700.0, "los": "los", "flags": []}


def _domain(offset: int) -> int:
    """A domain of this test's own (parallel test runs on the machine must not meet)."""
    return 20 + (os.getpid() * 7 + offset) % 200


def _peer(*args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "CYCLONEDDS_URI": LOOPBACK}
    proc = subprocess.Popen([sys.executable, "-c", PEER, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line.strip() == "ready", proc.stderr.read() if proc.stderr else line
    return proc


def _sink(domain: int, lines: list[str], mount: Mount | None = None, bag: Path | None = None) -> Ros2Sink:
    return Ros2Sink(Ros2Options(dds=True, domain_id=domain, interface="127.0.0.1", mount=mount,
                                bag=None if bag is None else str(bag)), lines.append)


def _samples(out: str) -> dict[str, list[dict]]:
    got: dict[str, list[dict]] = {}
    for line in out.splitlines():
        if line.startswith("{"):
            item = json.loads(line)
            got.setdefault(item["topic"], []).append(item["sample"])
    return got


def test_fixes_health_and_mounting_reach_an_independent_subscriber(tmp_path: Path) -> None:
    domain = _domain(1)
    wanted = {"rt/polo/fixes": "String", f"rt/polo/tag_{EPC_FAR.lower()}/bearing": "Vector3Stamped",
              f"rt/polo/tag_{EPC_NEAR.lower()}/point": "PointStamped",
              f"rt/polo/tag_{EPC_NEAR.lower()}/pose": "PoseWithCovarianceStamped",
              "rt/diagnostics": "DiagnosticArray", "rt/tf_static": "TFMessage"}
    peer = _peer("listen", str(domain), json.dumps(wanted), "15")
    lines: list[str] = []
    sink = _sink(domain, lines, Mount(0.2, 0.1, 0.5, math.radians(-90.0)), tmp_path / "run.mcap")
    end = time.monotonic() + 15
    while peer.poll() is None and time.monotonic() < end:
        sink.fix(FAR)
        sink.fix(NEAR)
        sink.health("no packets from any tag for 2 s: is the tag in the reader's field?")
        time.sleep(0.1)
    sink.close()
    out, err = peer.communicate(timeout=10)
    got = _samples(out)
    assert set(got) == set(wanted), err
    assert all("subscribers went away" in line for line in lines)  # the peer leaves once it has everything

    assert json.loads(got["rt/polo/fixes"][0]["data"]) in (FAR, NEAR)
    bearing = got[f"rt/polo/tag_{EPC_FAR.lower()}/bearing"][0]
    theta = math.radians(FAR["theta_deg"])
    assert bearing["vector"] == pytest.approx({"x": math.sin(theta), "y": math.cos(theta), "z": 0.0})
    assert bearing["header"] == {"stamp": {"sec": 1797501600, "nanosec": 123456000}, "frame_id": "polo_array"}
    point = got[f"rt/polo/tag_{EPC_NEAR.lower()}/point"][0]
    assert point["point"] == {"x": 0.12, "y": 0.95, "z": 0.0}
    assert point["header"]["stamp"] == {"sec": 1797501601, "nanosec": 500000000}
    pose = got[f"rt/polo/tag_{EPC_NEAR.lower()}/pose"][0]["pose"]
    cov = pose["covariance"]
    assert (cov[0], cov[1], cov[6], cov[7]) == (0.0004, 0.0001, 0.0001, 0.0009)
    assert cov[14] == cov[21] == cov[28] == cov[35] >= 1e3  # z and the rotations: unknown
    assert pose["pose"]["orientation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    status = got["rt/diagnostics"][0]["status"][0]
    assert status["level"] == 1 and status["message"].startswith("no packets")
    tf = got["rt/tf_static"][0]["transforms"][0]
    assert tf["header"]["frame_id"] == "base_link" and tf["child_frame_id"] == "polo_array"
    assert tf["transform"]["translation"] == pytest.approx({"x": 0.2, "y": 0.1, "z": 0.5})
    assert tf["transform"]["rotation"] == pytest.approx({"x": 0.0, "y": 0.0, "z": -math.sqrt(0.5),
                                                         "w": math.sqrt(0.5)})
    assert (tmp_path / "run.mcap").stat().st_size > 0


def test_late_subscriber_still_gets_the_mounting() -> None:
    """/tf_static is transient local: a node started after the locator gets the transform."""
    domain = _domain(2)
    lines: list[str] = []
    sink = _sink(domain, lines, Mount(0.0, 0.0, 0.3, 0.0))
    peer = _peer("listen", str(domain), json.dumps({"rt/tf_static": "TFMessage"}), "10")
    out, err = peer.communicate(timeout=15)
    sink.close()
    tf = _samples(out)["rt/tf_static"][0]["transforms"][0]
    assert tf["transform"]["translation"]["z"] == pytest.approx(0.3), err


def test_odometry_drives_array_poses_and_its_faults_are_health_lines() -> None:
    domain = _domain(3)
    lines: list[str] = []
    sink = _sink(domain, lines, Mount(0.3, 0.0, 0.4, math.radians(-90.0)))
    poses: list[Any] = []
    yaw = math.radians(30.0)
    path = [(0.02 * k, 0.0, yaw) for k in range(20)] + [(3.0, 0.0, yaw)]  # 1 m/s, then a 2.6 m jump
    sink.subscribe_odometry(poses.append)
    peer = _peer("odom", str(domain), json.dumps(path))
    assert peer.stdout is not None
    assert peer.stdout.readline().strip() == "done"
    deadline = time.monotonic() + 0.8  # the listener thread may still be delivering on a loaded machine
    while len(poses) < len(path) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert len(poses) == len(path)
    first = poses[0]
    # The array centre: 0.3 m ahead of the base along its heading; broadside facing the base's +x.
    assert first.xy_m == pytest.approx([0.3 * math.cos(yaw), 0.3 * math.sin(yaw)])
    # Bearings from +y towards +x: the robot's forward direction (30 deg from x) is a bearing of 60 deg.
    assert first.heading_rad == pytest.approx(math.radians(60.0))
    np.testing.assert_allclose(first.cov_m2, [[0.01, 0.0], [0.0, 0.02]])
    assert first.heading_std_rad == pytest.approx(0.02)
    assert [p.jumped for p in poses] == [False] * 20 + [True]
    assert sum("jumped" in line for line in lines) == 1
    assert sink.odometry.latest() is not None
    peer.communicate(timeout=20)
    time.sleep(1.2)
    assert sink.odometry.latest() is None
    assert any("stopped" in line for line in lines)
    sink.close()


def test_a_subscriber_that_disappears_is_a_health_line_and_publishing_goes_on() -> None:
    domain = _domain(4)
    peer = _peer("listen", str(domain), json.dumps({"rt/polo/fixes": "String"}), "10", "30")
    lines: list[str] = []
    sink = _sink(domain, lines)
    assert peer.stdout is not None
    end = time.monotonic() + 10
    while sink.dds is not None and sink.dds.matched("/polo/fixes") == 0 and time.monotonic() < end:
        sink.fix(FAR)
        time.sleep(0.05)
    assert sink.dds is not None and sink.dds.matched("/polo/fixes") == 1
    peer.send_signal(signal.SIGKILL)  # gone without a goodbye: found by its lease (1 s here)
    peer.wait(timeout=5)
    end = time.monotonic() + 8
    while not any("went away" in line for line in lines) and time.monotonic() < end:
        sink.fix(FAR)
        time.sleep(0.1)
    assert [line for line in lines if "went away" in line] == [
        "ros2: subscribers went away: /polo/fixes (0 left); publishing goes on"]
    sink.fix(FAR)
    assert sink.dds is not None
    sink.close()


def test_another_publisher_in_the_namespace_is_one_health_line() -> None:
    domain = _domain(5)
    rival = subprocess.Popen([sys.executable, "-c", PEER, "rival", str(domain), "8"],
                             env={**os.environ, "CYCLONEDDS_URI": LOOPBACK}, stderr=subprocess.PIPE)
    lines: list[str] = []
    sink = _sink(domain, lines)
    end = time.monotonic() + 8
    while not lines and time.monotonic() < end:
        sink.fix(FAR)
        time.sleep(0.1)
    for _ in range(5):
        sink.fix(FAR)
    sink.close()
    rival.kill()
    rival.wait()
    assert len(lines) == 1 and "another publisher on /polo/fixes" in lines[0]


def test_dds_that_cannot_start_is_one_line_and_the_bag_goes_on(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    from polo.ros2.bag import read_bag

    domain = _domain(6)
    sink = Ros2Sink(Ros2Options(dds=True, domain_id=domain, interface="polo-no-such0", bag=str(tmp_path / "a.mcap")),
                    print)
    assert sink.dds is None
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no network interface 'polo-no-such0'" in err[0] and "JSON Lines and to the bag" in err[0]
    sink.fix(FAR)
    sink.close()
    assert read_bag(tmp_path / "a.mcap").fixes == [FAR]

    first = _sink(domain, [])
    second = _sink(domain, [])  # the same domain again, in one process
    assert first.dds is not None and second.dds is None
    assert "already in use" in capsys.readouterr().err
    first.close()
    again = _sink(domain, [])  # a closed sink has left: its domain can be made anew
    assert again.dds is not None
    again.close()


def test_odometry_watch_flags_jumps_back_stamps_and_stops() -> None:
    from polo.ros2.convert import ArrayPose

    now = [0.0]
    lines: list[str] = []
    watch = OdometryWatch("/odom", lines.append, OdometryLimits(stale_s=1.0), clock=lambda: now[0])

    def pose(x: float, heading: float, stamp: float) -> ArrayPose:
        return ArrayPose(np.array([x, 0.0]), heading, np.zeros((2, 2)), 0.0, stamp)

    assert watch.latest() is None
    assert not watch.update(pose(0.0, 0.0, 10.0)).jumped
    assert not watch.update(pose(0.1, 0.05, 10.1)).jumped      # 1 m/s
    assert watch.update(pose(0.2, 1.5, 10.2)).jumped           # 83 deg in 0.1 s
    assert watch.update(pose(0.2, 1.5, 10.0)).jumped           # stamp went back
    assert not watch.update(pose(0.3, 1.5, 10.3)).jumped
    assert [("turned" in s, "went back" in s) for s in lines] == [(True, False), (False, True)]
    now[0] = 0.5
    assert watch.latest() is not None
    now[0] = 1.6
    assert watch.latest() is None and lines[-1].startswith("odometry on /odom stopped")
    assert watch.latest() is None and len(lines) == 3         # once per stop
    watch.update(pose(0.3, 1.5, 11.9))
    assert lines[-1] == "ok: odometry on /odom is back" and watch.latest() is not None


def test_a_failing_dds_write_stops_dds_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from cyclonedds.core import DDSException

    from polo.ros2.bag import read_bag

    lines: list[str] = []
    sink = _sink(_domain(7), lines, bag=tmp_path / "a.mcap")
    assert sink.dds is not None

    def refuse(topic: str, message: object) -> None:
        raise DDSException(DDSException.DDS_RETCODE_TIMEOUT, "while writing")

    monkeypatch.setattr(sink.dds, "publish", refuse)
    sink.fix(FAR)
    sink.fix(NEAR)
    sink.close()
    assert sink.dds is None and len(lines) == 1 and "publishing on /polo/fixes failed" in lines[0]
    assert read_bag(tmp_path / "a.mcap").fixes == [FAR, NEAR]

"""ROS 2 MCAP bags: `polo bag` writes them, a second reader reads them.

The second reader is mcap-ros2-support's CDR decoder, driven by ``.msg`` definitions written here from the
ROS 2 message specifications (not the definitions embedded in the bag, nor polo.ros2's encoder); the embedded
definitions are decoded too and must agree. (rosbags, the reader the issue names, is not installed here.)
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("mcap_ros2")

from mcap.reader import make_reader  # noqa: E402
from mcap.records import Schema  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402

from polo.cli.main import main  # noqa: E402
from polo.errors import PoloError  # noqa: E402
from polo.ros2.sink import add_ros2_options, ros2_options_from  # noqa: E402

SEP = "=" * 80
HEADER = f"{SEP}\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n" \
         f"{SEP}\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
POINT = f"{SEP}\nMSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
QUATERNION = f"{SEP}\nMSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
VECTOR3 = f"{SEP}\nMSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
SPEC = {  # the ROS 2 specifications (common_interfaces, geometry2), comments left out
    "std_msgs/msg/String": "string data\n",
    "geometry_msgs/msg/Vector3Stamped": "std_msgs/Header header\ngeometry_msgs/Vector3 vector\n" + HEADER + VECTOR3,
    "geometry_msgs/msg/PointStamped": "std_msgs/Header header\ngeometry_msgs/Point point\n" + HEADER + POINT,
    "geometry_msgs/msg/PoseWithCovarianceStamped":
        "std_msgs/Header header\ngeometry_msgs/PoseWithCovariance pose\n" + HEADER
        + f"{SEP}\nMSG: geometry_msgs/PoseWithCovariance\ngeometry_msgs/Pose pose\nfloat64[36] covariance\n"
        + f"{SEP}\nMSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"
        + POINT + QUATERNION,
    "tf2_msgs/msg/TFMessage":
        "geometry_msgs/TransformStamped[] transforms\n"
        + f"{SEP}\nMSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
          "geometry_msgs/Transform transform\n" + HEADER
        + f"{SEP}\nMSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\n"
          "geometry_msgs/Quaternion rotation\n" + VECTOR3 + QUATERNION,
    "diagnostic_msgs/msg/DiagnosticArray":
        "std_msgs/Header header\ndiagnostic_msgs/DiagnosticStatus[] status\n" + HEADER
        + f"{SEP}\nMSG: diagnostic_msgs/DiagnosticStatus\nbyte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\n"
          "byte level\nstring name\nstring message\nstring hardware_id\ndiagnostic_msgs/KeyValue[] values\n"
        + f"{SEP}\nMSG: diagnostic_msgs/KeyValue\nstring key\nstring value\n",
}

EPC_FAR, EPC_NEAR = "E2000000000000000000000A", "E2000000000000000000000B"
FAR: dict[str, Any] = {
    "type": "fix", "utc": "2026-12-17T10:00:00.123456Z", "sample": 1234567, "time_s": 0.308642, "epc": EPC_FAR,
    "mode": "far", "frame": "array", "theta_deg": -33.5, "theta_std_deg": 1.2, "paths_deg": [-33.5, 20.0],
    "packets": 8, "channel_hz": 922503700.0, "los": "unknown", "flags": []}
NEAR: dict[str, Any] = {
    "type": "fix", "utc": "2026-12-17T10:00:01.5Z", "sample": 1634567, "time_s": 0.408642, "epc": EPC_NEAR,
    "mode": "near", "frame": "array", "x_m": -0.2, "y_m": 0.75, "cov_m2": [[0.0004, -0.0001], [-0.0001, 0.0009]],
    "packets": 8, "channel_hz": 922503700.0, "los": "los", "flags": ["weak"]}
STAMP_FAR_NS = 1797501600_123456000
STAMP_NEAR_NS = 1797501601_500000000


def _jsonl(tmp_path: Path, records: list[dict]) -> Path:
    path = tmp_path / "fixes.jsonl"
    path.write_text("".join(json.dumps(r, separators=(",", ":")) + "\n" for r in records))
    return path


def _independent(path: Path) -> list[tuple[str, str, int, dict, Any]]:
    """(topic, schema name, log time, channel metadata, message decoded with SPEC) for every message."""
    factory = DecoderFactory()
    schemas = {name: Schema(id=k + 1, name=name, encoding="ros2msg", data=text.encode())
               for k, (name, text) in enumerate(SPEC.items())}
    out: list[tuple[str, str, int, dict, Any]] = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert schema is not None and schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            decode = factory.decoder_for("cdr", schemas[schema.name])
            assert decode is not None
            out.append((channel.topic, schema.name, message.log_time, dict(channel.metadata), decode(message.data)))
    return out


def test_bag_of_json_lines_reads_back_with_independent_definitions(tmp_path: Path) -> None:
    bag = tmp_path / "run.mcap"
    assert main(["bag", str(_jsonl(tmp_path, [FAR, NEAR])), "--out", str(bag), "--mount", "0.2,-0.1,0.45,-90"]) == 0
    assert not (tmp_path / "run.mcap.partial").exists()
    messages = _independent(bag)
    topics = [(topic, name) for topic, name, *_ in messages]
    far, near = f"/polo/tag_{EPC_FAR.lower()}", f"/polo/tag_{EPC_NEAR.lower()}"
    assert topics == [("/tf_static", "tf2_msgs/msg/TFMessage"), ("/polo/fixes", "std_msgs/msg/String"),
                      (f"{far}/bearing", "geometry_msgs/msg/Vector3Stamped"), ("/polo/fixes", "std_msgs/msg/String"),
                      (f"{near}/point", "geometry_msgs/msg/PointStamped"),
                      (f"{near}/pose", "geometry_msgs/msg/PoseWithCovarianceStamped")]
    by_topic = {topic: (stamp, meta, msg) for topic, _, stamp, meta, msg in messages}

    stamp, meta, tf = by_topic["/tf_static"]
    assert stamp == STAMP_FAR_NS  # the mounting is stamped with the first fix, so a player plays it first
    assert "durability: 1" in meta["offered_qos_profiles"] and "depth: 1" in meta["offered_qos_profiles"]
    t = tf.transforms[0]
    assert (t.header.frame_id, t.child_frame_id) == ("base_link", "polo_array")
    assert (t.transform.translation.x, t.transform.translation.y, t.transform.translation.z) == (0.2, -0.1, 0.45)
    assert t.transform.rotation.z == pytest.approx(-math.sqrt(0.5)) and t.transform.rotation.w == pytest.approx(
        math.sqrt(0.5))

    stamp, meta, bearing = by_topic[f"{far}/bearing"]
    assert stamp == STAMP_FAR_NS and "durability: 2" in meta["offered_qos_profiles"]
    assert (bearing.header.stamp.sec, bearing.header.stamp.nanosec) == (1797501600, 123456000)
    assert bearing.header.frame_id == "polo_array"
    theta = math.radians(FAR["theta_deg"])
    assert (bearing.vector.x, bearing.vector.y, bearing.vector.z) == pytest.approx(
        (math.sin(theta), math.cos(theta), 0.0))
    assert math.degrees(math.atan2(bearing.vector.x, bearing.vector.y)) == pytest.approx(FAR["theta_deg"])

    stamp, _, point = by_topic[f"{near}/point"]
    assert stamp == STAMP_NEAR_NS and (point.point.x, point.point.y, point.point.z) == (-0.2, 0.75, 0.0)
    _, _, pose = by_topic[f"{near}/pose"]
    cov = list(pose.pose.covariance)
    assert len(cov) == 36 and (cov[0], cov[1], cov[6], cov[7]) == (0.0004, -0.0001, -0.0001, 0.0009)
    assert min(cov[14], cov[21], cov[28], cov[35]) >= 1e3 and cov[2] == cov[12] == 0.0
    assert [json.loads(msg.data) for topic, _, _, _, msg in messages if topic == "/polo/fixes"] == [FAR, NEAR]


def test_embedded_definitions_decode_alike_and_bag_reads_back(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / "run.mcap"
    lines = _jsonl(tmp_path, [FAR, NEAR, FAR])
    assert main(["bag", str(lines), "--out", str(bag), "--ros2-namespace", "robot1/polo"]) == 0
    capsys.readouterr()
    with open(bag, "rb") as f:
        embedded = [(c.topic, m) for _, c, _, m in make_reader(f, decoder_factories=[DecoderFactory()])
                    .iter_decoded_messages(log_time_order=False)]
    independent = _independent(bag)
    assert [t for t, _ in embedded] == [t for t, *_ in independent]
    assert all(t.startswith("/robot1/polo/") for t, _ in embedded)
    for (_, a), (*_, b) in zip(embedded, independent, strict=True):
        assert repr(a) == repr(b)
    assert main(["bag", "--read", str(bag)]) == 0
    assert capsys.readouterr().out == lines.read_text()
    assert main(["bag", "--read", str(bag), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["fixes"] == [FAR, NEAR, FAR] and report["mount"] is None
    assert report["topics"]["/robot1/polo/fixes"] == {"type": "std_msgs/msg/String", "messages": 3}


def test_health_in_a_bag_is_diagnostics_stamped_with_the_stream(tmp_path: Path) -> None:
    from polo.ros2.bag import read_bag
    from polo.ros2.sink import Ros2Options, Ros2Sink

    sink = Ros2Sink(Ros2Options(bag=str(tmp_path / "h.mcap")), print, clock_ns=lambda: 5)
    sink.health("no reader carrier in the captured band: check the reader is on and --freq")
    sink.fix(FAR)
    sink.health("ok: carrier recovered")
    sink.close()
    diag = [(stamp, msg) for topic, _, stamp, _, msg in _independent(tmp_path / "h.mcap") if topic == "/diagnostics"]
    assert [stamp for stamp, _ in diag] == [STAMP_FAR_NS, STAMP_FAR_NS]
    assert [(s.level, s.message[:10]) for _, m in diag for s in m.status] == [(1, "no reader "), (0, "ok: carrie")]
    assert read_bag(tmp_path / "h.mcap").health[1] == "ok: carrier recovered"


def _options(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_ros2_options(parser)
    return parser.parse_args(list(argv))


def test_bad_ros2_options_are_refused_before_the_run(tmp_path: Path) -> None:
    assert ros2_options_from(_options()) is None
    opts = ros2_options_from(_options("--bag", str(tmp_path / "a.mcap"), "--mount", "0.1,0,0.3,90",
                                      "--ros2-domain", "7", "--ros2-qos", "best-effort", "--ros2-depth", "5"))
    assert opts is not None and not opts.dds and opts.domain_id == 7 and not opts.qos.reliable
    assert opts.mount.yaw_rad == pytest.approx(math.pi / 2) and opts.qos.depth == 5
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    bad = [
        (("--bag", str(tmp_path / "missing" / "a.mcap")), "does not exist"),
        (("--bag", str(tmp_path)), "is a folder"),
        (("--bag", str(tmp_path / "a.bag")), "ending in .mcap"),
        (("--mount", "0,0,0,0"), "add --ros2"),
        (("--ros2", "--mount", "0,0,0"), "X,Y,Z,YAW_DEG"),
        (("--ros2", "--mount", "0,0,0,nan"), "non-finite"),
        (("--ros2", "--ros2-domain", "300"), "0-232"),
        (("--ros2", "--ros2-namespace", "9lives"), "namespace"),
        (("--ros2", "--ros2-depth", "0"), "depth"),
    ]
    if os.geteuid() != 0:
        bad.append((("--bag", str(locked / "a.mcap")), "not writable"))
    for argv, why in bad:
        with pytest.raises(PoloError, match=why):
            ros2_options_from(_options(*argv))
    assert list(tmp_path.glob("**/*.mcap*")) == []


def test_bag_command_refuses_bad_input_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    broken = tmp_path / "broken.jsonl"
    broken.write_text(json.dumps(FAR) + "\n{not json\n")
    assert main(["bag", str(broken), "--out", str(tmp_path / "b.mcap")]) == 2
    assert list(tmp_path.glob("b.mcap*")) == []  # nothing half written
    not_a_bag = tmp_path / "x.mcap"
    not_a_bag.write_text("hello")
    assert main(["bag", "--read", str(not_a_bag)]) == 2
    assert main(["bag", "--read", str(tmp_path / "none.mcap")]) == 2
    assert main(["bag"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all(line.startswith("polo: error: ") for line in err)
    assert "line 2 is not JSON" in err[0] and "not a readable MCAP bag" in err[1]


def test_without_the_ros2_extra_polo_says_what_to_install(tmp_path: Path) -> None:
    """In a fresh process where cyclonedds, mcap and mcap_ros2 cannot be imported."""
    import subprocess
    import sys

    lines, bag = _jsonl(tmp_path, [FAR]), tmp_path / "a.mcap"
    probe = ("import argparse, sys\n"
             "for name in ('cyclonedds', 'mcap', 'mcap_ros2'):\n"
             "    sys.modules[name] = None\n"
             "from polo.cli.main import main\n"
             f"print(main(['bag', {str(lines)!r}, '--out', {str(bag)!r}]), main(['bag', '--read', {str(bag)!r}]))\n"
             "from polo.ros2.sink import add_ros2_options, ros2_options_from\n"
             "p = argparse.ArgumentParser()\n"
             "add_ros2_options(p)\n"
             "try:\n"
             "    ros2_options_from(p.parse_args(['--ros2']))\n"
             "except Exception as exc:\n"
             "    print(type(exc).__name__, exc)\n")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    why = "ROS 2 output needs the Python package 'cyclonedds': install polo-locator[ros2] (pip install " \
          "'polo-locator[ros2]')"
    assert out.stdout.splitlines() == ["2 2", f"PoloError {why}"], out.stderr
    assert out.stderr.strip().splitlines() == [f"polo: error: {why}"] * 2
    assert list(tmp_path.glob("*.mcap*")) == []


def test_a_bag_that_fails_midway_is_a_health_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from polo.ros2.sink import Ros2Options, Ros2Sink

    lines: list[str] = []
    sink = Ros2Sink(Ros2Options(bag=str(tmp_path / "full.mcap")), lines.append)
    sink.fix(FAR)
    assert sink.bag is not None

    def full(*_: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(sink.bag, "write", full)
    sink.fix(NEAR)
    sink.fix(FAR)
    sink.close()
    assert len(lines) == 1 and "No space left on device" in lines[0] and "the fixes go on" in lines[0]
    assert (tmp_path / "full.mcap.partial").exists() and not (tmp_path / "full.mcap").exists()

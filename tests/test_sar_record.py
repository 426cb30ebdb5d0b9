"""``polo sar record``: the real sllurp client path against our LLRP reader emulator on loopback, to a phase log
that ``polo sar locate`` locates; a dropped connection, a reader that never answers, Ctrl-C, bad odometry."""

from __future__ import annotations

import json
import os
import signal
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from polo.cli.main import main
from polo.protocol import llrp_wire as wire
from polo.reader.reports import stream_tag_reports
from polo.sar.logs import PoseLog, read_log, read_pose_log
from polo.sdr.emulator.llrp_reader import LlrpReaderEmulator, ReaderIdentity, ShelfPass
from polo.sdr.gen2.regions import channel_plan

SEED, BOOKS = 1, 4
START_POSE = "-0.5,0,1.5708"


@pytest.fixture
def emulator(request: pytest.FixtureRequest) -> Iterator[LlrpReaderEmulator]:
    shelf = ShelfPass.build(SEED, books=BOOKS)
    emu = LlrpReaderEmulator.standalone("room", shelf.tags, seed=SEED, antenna=shelf.parked,
                                        identity=getattr(request, "param", ReaderIdentity()))
    yield emu
    emu.close()


def _until(condition: Callable[[], bool], timeout_s: float = 10.0) -> None:
    end = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.01)


def _errors(capsys: pytest.CaptureFixture[str]) -> list[str]:
    return [line for line in capsys.readouterr().err.splitlines() if line]


def test_record_emulated_then_locate_finds_the_books(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "shelf.jsonl"
    assert main(["sar", "record", "--reader", "emulated", "--out", str(log), "--seed", str(SEED),
                 "--books", str(BOOKS)]) == 0
    assert _errors(capsys)[-1].endswith(f"reads of {BOOKS} tags written to {log}")
    reports = read_log(log)
    plan = channel_plan("fcc")
    assert set(np.unique(reports.channel_hz)) <= set(plan.centres_hz) and len(np.unique(reports.channel_hz)) > 1
    assert np.all(np.isfinite(reports.cov_xx_m2)) and np.ptp(reports.x_m) > 0.9
    assert main(["sar", "locate", str(log), "--json"]) == 0
    fixes = {t["epc"]: t for t in json.loads(capsys.readouterr().out)["tags"]}
    # Ground truth only this test reads: where the emulator put the books. A 1 m aperture with odometry
    # drifting up to 0.1 m: PEC reports 5 cm lateral / 14 cm radial mean error; guessing the shelf's middle
    # would be off 0.27 m laterally on average.
    truth = dict(ShelfPass.build(SEED, books=BOOKS).tags)
    assert set(fixes) == set(truth)
    err = np.array([[abs(f["x_m"] - truth[e][0]), abs(f["y_m"] - truth[e][1])] for e, f in fixes.items()])
    assert np.all(err[:, 0] < 0.25) and np.all(err[:, 1] < 0.45)
    assert err[:, 0].mean() < 0.15 and err[:, 1].mean() < 0.3


def test_the_stream_reports_phase_channel_and_time_and_stops_cleanly(emulator: LlrpReaderEmulator) -> None:
    with stream_tag_reports("127.0.0.1", port=emulator.port, region="fcc", mode_id=1, power_dbm=27.0) as stream:
        np.testing.assert_allclose(stream.channels_hz, channel_plan("fcc").centres_hz)
        got = [r for batch in stream.batches(0.6) for r in batch]
    assert got and all(0 <= r["ImpinjRFPhaseAngle"] < 4096 and "ChannelIndex" in r and "ImpinjPeakRSSI" in r
                       and "FirstSeenTimestampUTC" in r for r in got)
    assert stream.applied.tx_power_dbm == 27.0 and not stream.dropped
    assert not stream.reader.connected.is_set() and emulator.world.inventorying is False


def test_a_dropped_connection_keeps_the_log_with_one_line(emulator: LlrpReaderEmulator, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "dropped.csv"
    bad = struct.pack("!HH", 240, 60) + b"\x8d" + bytes(12)

    def fault() -> None:
        # Mid-record: an RO_ACCESS_REPORT whose TagReportData claims more bytes than it has, then the drop.
        _until(lambda: emulator.reported > 20)
        emulator.inject(wire.HEADER.pack((1 << 10) | 61, wire.HEADER.size + len(bad), 0) + bad)
        _until(lambda: emulator.reported > 60)
        emulator.drop()

    threading.Thread(target=fault, daemon=True).start()
    code = main(["sar", "record", "--reader", f"127.0.0.1:{emulator.port}", "--out", str(log),
                 f"--static={START_POSE}", "--duration-s", "10"])
    lines = _errors(capsys)
    assert code == 1 and sum("dropped the LLRP connection" in line for line in lines) == 1
    assert sum("malformed" in line for line in lines) == 1
    assert len(lines) == 3 and lines[-1].startswith(f"polo: {emulator.reported} reads")
    reports = read_log(log)
    assert len(reports) == emulator.reported > 20
    np.testing.assert_allclose(reports.heading_rad, 1.5708)


def test_ctrl_c_stops_the_reader_and_keeps_a_valid_log(emulator: LlrpReaderEmulator, tmp_path: Path) -> None:
    log = tmp_path / "interrupted.csv"
    lines: list[str] = []
    emulator.health = lines.append
    on_disk: list[int] = []

    def interrupt() -> None:
        try:
            _until(log.exists)
            on_disk.append(len(read_log(log)))  # the log is on disk while recording, whole at each checkpoint
            _until(lambda: emulator.reported > on_disk[0])
        finally:
            os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=interrupt, daemon=True).start()
    code = main(["sar", "record", "--reader", f"127.0.0.1:{emulator.port}", "--out", str(log),
                 f"--static={START_POSE}"])
    assert code == 130 and on_disk[0] > 10
    assert len(read_log(log)) == emulator.reported > on_disk[0]
    assert not emulator.world.inventorying
    _until(lambda: lines[-1] == "LLRP client disconnected: inventory stopped")


@pytest.mark.parametrize("emulator", [ReaderIdentity(answer=False)], indirect=True)
def test_a_reader_that_never_answers_is_one_line_and_no_log(emulator: LlrpReaderEmulator, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "never.csv"
    assert main(["sar", "record", "--reader", f"127.0.0.1:{emulator.port}", "--out", str(log),
                 f"--static={START_POSE}", "--timeout-s", "0.5"]) == 2
    lines = _errors(capsys)
    assert len(lines) == 1 and "did not get ready within 0.5 s" in lines[0] and not log.exists()


@pytest.mark.parametrize(("text", "message"), [
    ("t_s,x_m,y_m\n0,0,0\n1,1,0\n", "missing column(s) heading_rad"),
    ("t_s,x_m,y_m,heading_rad\n0,0,0,1.57\n0,1,0,1.57\n", "row 2: t_s does not increase"),
    ("t_s,x_m,y_m,heading_rad\n0,0,0,1.57\n1,east,0,1.57\n", "column x_m holds a value that is not a number"),
    ("t_s,x_m,y_m,heading_rad\n0,0,0,1.57\n", "1 pose(s)"),
])
def test_a_bad_odometry_file_is_one_line_before_any_connection(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                               text: str, message: str) -> None:
    odometry = tmp_path / "odo.csv"
    odometry.write_text(text)
    log = tmp_path / "out.csv"
    assert main(["sar", "record", "--reader", "127.0.0.1:1", "--out", str(log), "--odometry", str(odometry)]) == 2
    lines = _errors(capsys)
    assert len(lines) == 1 and message in lines[0] and not log.exists()


def test_reads_outside_the_odometry_are_refused(emulator: LlrpReaderEmulator, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    odometry = tmp_path / "odo.jsonl"
    odometry.write_text('{"t_s": 0.0, "x_m": 0, "y_m": 0, "heading_rad": 1.57}\n'
                        '{"t_s": 10.0, "x_m": 1, "y_m": 0, "heading_rad": 1.57}\n')
    log = tmp_path / "out.csv"
    assert main(["sar", "record", "--reader", f"127.0.0.1:{emulator.port}", "--out", str(log),
                 "--odometry", str(odometry), "--duration-s", "0.5"]) == 2
    lines = _errors(capsys)
    assert len(lines) == 1 and "lies within the odometry's 0.000-10.000 s" in lines[0] and not log.exists()


def test_pose_logs_interpolate_and_a_static_pose_covers_all_time(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "odo.csv"
    path.write_text("t_s,x_m,y_m,heading_rad,cov_xx_m2\n10,0,0,3.1,1e-4\n12,1,2,-3.1,3e-4\n")
    poses = read_pose_log(path)
    pos, heading, cov = poses(np.array([10.5, 11.0, 12.0]))
    np.testing.assert_allclose(pos, [[0.25, 0.5], [0.5, 1.0], [1.0, 2.0]])
    # 3.1 -> -3.1 rad turns 0.083 rad across +-pi, not 6.2 rad the other way round.
    np.testing.assert_allclose(heading[[0, 2]], [3.1 + (2 * np.pi - 6.2) / 4, -3.1], atol=1e-9)
    np.testing.assert_allclose(cov[1:, 0, 0], [2e-4, 3e-4])
    assert np.isnan(cov[0, 1, 1]) and list(poses.covers(np.array([9.9, 10.0, 12.0, 12.1]))) == [0, 1, 1, 0]
    fixed = PoseLog.static(1.0, 2.0, 0.5)
    assert fixed.covers(np.array([-1e9, 1e9])).all() and np.allclose(fixed(np.zeros(3))[0], [1.0, 2.0])
    assert main(["sar", "record", "--reader", "127.0.0.1:1", "--out", str(tmp_path / "o.csv"),
                 "--static", "1,2"]) == 2
    assert "--static '1,2': give X,Y,HEADING" in capsys.readouterr().err

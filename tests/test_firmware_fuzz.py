"""Fuzzing the firmware's frame parser: a native driver (ASan + UBSan) for 10^6 frames, and
hypothesis through the ctypes binding. A rejected frame must never change the running state."""

from __future__ import annotations

import subprocess

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from polo.firmware import build as firmware_build
from polo.link import constants as c
from polo.link.frame import cobs_encode, crc16, decode_reply
from polo.sdr.emulator.board import FirmwareCore

FRAMES = 1_000_000


def test_native_fuzz_a_million_frames_no_crash_no_state_change_on_reject():
    binary = firmware_build.fuzz_binary()
    proc = subprocess.run([str(binary), str(FRAMES), "20261213"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    counts = dict(item.split("=") for item in proc.stdout.split())
    assert int(counts["frames"]) == FRAMES
    assert int(counts["accepted"]) > 10_000 and int(counts["rejected"]) > 10_000
    assert int(counts["accepted"]) + int(counts["rejected"]) >= FRAMES - 100  # the rest: lone delimiters


def _state(core: FirmwareCore) -> tuple:
    return core.mode, core.held_state, core.config_bytes(), core.lines()


frames = st.one_of(
    st.binary(min_size=1, max_size=80).map(lambda b: b.replace(b"\x00", b"\x01") + b"\x00"),
    st.tuples(st.integers(0, 255), st.integers(0, 255), st.integers(0, 15), st.binary(max_size=24)).map(
        lambda t: _framed(bytes([t[0], t[1], t[2]]) + t[3])
    ),
)


def _framed(raw: bytes) -> bytes:
    return cobs_encode(raw + crc16(raw).to_bytes(2, "big")) + b"\x00"


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frame=frames)
def test_every_frame_gets_one_reply_and_rejects_change_nothing(frame):
    core = FirmwareCore()
    core.advance(5000)
    before = _state(core)
    wire = core.feed(frame)
    assert wire.endswith(b"\x00") and wire.count(b"\x00") == 1
    reply = decode_reply(wire[:-1])
    if reply.status != c.ErrorCode.OK:
        assert _state(core) == before

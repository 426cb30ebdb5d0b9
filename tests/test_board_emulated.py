"""The emulated board: the firmware core behind a pty, and its SwitchTimeline for the signal emulator."""

from __future__ import annotations

import numpy as np
import pytest
import serial

from polo.errors import DeviceError
from polo.link import BoardLink, SlotConfig
from polo.link import constants as c
from polo.link.frame import decode_reply, encode_request
from polo.sdr.emulator.board import BoardClock, EmulatedBoard
from polo.sdr.emulator.timeline import SwitchTimeline


def test_pty_speaks_the_protocol_to_plain_pyserial():
    with EmulatedBoard(pace_baud=0) as board:
        port = serial.Serial(board.port, baudrate=c.BAUD, timeout=1.0)
        port.write(encode_request(9, c.Command.VERSION))
        wire = port.read_until(b"\x00")
        port.close()
    reply = decode_reply(wire[:-1])
    assert reply.seq == 9 and reply.payload[:4] == c.MAGIC


def test_default_timeline_is_the_tce_sequence_on_the_mcu_clock():
    clock = BoardClock(ppm=250.0, startup_offset_s=3.2e-4)
    with EmulatedBoard(clock, pace_baud=0) as board:
        tl = board.timeline(duration_s=0.02)
    assert isinstance(tl, SwitchTimeline)
    assert tl.open.shape[1] == c.DEFAULT_COUNT
    assert tl.change_times_s[0] == 0.0 and not tl.open[0].any()  # before the board's start
    edges = tl.change_times_s[1:]
    assert edges[0] == pytest.approx(clock.startup_offset_s)
    slot_s = 50e-6 / (1 + 250e-6)
    np.testing.assert_allclose(np.diff(edges), slot_s, rtol=1e-9, atol=1e-12)
    states = np.where(tl.open[1:].any(axis=1), tl.open[1:].argmax(axis=1) + 1, 0)
    np.testing.assert_array_equal(states, np.arange(len(states)) % 12)
    np.testing.assert_array_equal(tl.slot_index[1:], states)
    assert np.all(tl.open.sum(axis=1) <= 1)
    idx = tl.states_at(np.array([clock.startup_offset_s + 1.5 * slot_s]))
    assert tl.open[idx[0]].tolist() == [True] + [False] * 10


def test_timeline_follows_the_configuration_sent_over_the_link():
    with EmulatedBoard(pace_baud=0) as board, BoardLink(board.port) as link:
        link.configure(SlotConfig(slot_us=100, count=4, order=(4, 3, 2, 1), marker=True))
        link.start()
        tl = board.timeline(duration_s=0.0021, start_s=0.0005)
        assert tl.change_times_s[0] == 0.0005
        assert tl.open.shape[1] == 4
        frame = tl.open[1:7].astype(int)
        np.testing.assert_array_equal(tl.slot_index[1:7], [0, 1, 2, 3, 4, 5])
        np.testing.assert_array_equal(frame, [[0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0], [0, 1, 0, 0],
                                              [1, 0, 0, 0], [1, 1, 1, 1]])
        link.hold(2)
        held = board.timeline(duration_s=1.0)
        assert held.open.tolist() == [[False, True, False, False]] and held.slot_index.tolist() == [2]
        link.stop()
        assert not board.timeline(duration_s=1.0).open.any()


def test_timeline_is_deterministic_and_rejects_bad_duration():
    with EmulatedBoard(BoardClock(ppm=-40.0), pace_baud=0) as board:
        a = board.timeline(0.01)
        b = board.timeline(0.01)
        with pytest.raises(DeviceError, match="positive"):
            board.timeline(0.0)
    np.testing.assert_array_equal(a.change_times_s, b.change_times_s)
    np.testing.assert_array_equal(a.open, b.open)


def test_long_timeline_spans_several_trace_chunks():
    with EmulatedBoard(pace_baud=0) as board:
        tl = board.timeline(duration_s=0.5)
    assert len(tl.change_times_s) == pytest.approx(0.5 / 50e-6, abs=2)
    assert np.all(np.diff(tl.change_times_s) > 0)


def test_paced_round_trip_is_about_the_9600_baud_wire_time():
    with EmulatedBoard() as board, BoardLink(board.port) as link:
        rt = min(link.round_trip_s() for _ in range(3))
    wire_s = (6 + 34) * 10 / c.BAUD
    assert wire_s <= rt < wire_s + 0.05

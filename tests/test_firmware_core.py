"""The portable C core, host build, through its ctypes binding: codec test vectors shared with Python,
sequencer, configuration limits, frame-boundary updates, persistent defaults."""

from __future__ import annotations

import numpy as np
import pytest

from polo.link import constants as c
from polo.link.config import BoardStatus, SlotConfig
from polo.link.frame import cobs_encode, crc16, decode_reply, encode_request
from polo.sdr.emulator.board import FirmwareCore, lines_to_open


def send(core: FirmwareCore, command: int, payload: bytes = b"", seq: int = 1, version: int = c.PROTOCOL_VERSION):
    wire = core.feed(encode_request(seq, command, payload, version=version))
    assert wire.endswith(b"\x00") and wire.count(b"\x00") == 1
    return decode_reply(wire[:-1])


def status(core: FirmwareCore) -> BoardStatus:
    return BoardStatus.from_payload(send(core, c.Command.STATUS).payload)


def slot_states(core: FirmwareCore, slots: int, slot_ticks: int = 800):
    t, p1, p2, slot = core.trace(slots * slot_ticks)
    return t, lines_to_open(p1, p2), slot


def test_crc_check_value_is_shared_by_c_python_and_the_definition():
    core = FirmwareCore()
    assert core.crc16(b"123456789") == crc16(b"123456789") == c.CRC_CHECK == 0x29B1


def test_c_parser_accepts_python_cobs_of_payloads_with_zeros():
    core = FirmwareCore()
    cfg = SlotConfig(slot_us=256, guard_us=0, count=3, order=(3, 1, 2))  # 256 = 0x0100: zero bytes inside
    assert send(core, c.Command.CONFIGURE, cfg.to_bytes()).status == c.ErrorCode.OK
    assert status(core).config == cfg


def test_default_sequence_and_frame_counter():
    core = FirmwareCore()
    t, opened, slot = slot_states(core, 3 * 12)
    assert np.all(np.diff(t) == 800)
    assert np.all(opened.sum(axis=1) == np.where(slot == 0, 0, 1))
    np.testing.assert_array_equal(slot, np.arange(len(slot)) % 12)
    assert status(core).frame_count >= 2


def test_guard_and_marker_slots():
    core = FirmwareCore()
    cfg = SlotConfig(slot_us=40, guard_us=12, count=3, order=(2, 3, 1), marker=True)
    assert send(core, c.Command.CONFIGURE, cfg.to_bytes()).status == c.ErrorCode.OK
    core.trace(20 * 800)  # let the frame boundary pass
    assert send(core, c.Command.START).status == c.ErrorCode.OK
    t, p1, p2, slot = core.trace(2 * 5 * 640)
    opened = lines_to_open(p1, p2)[:, :3]
    # frame: t_0, guard, t_2, guard, t_3, guard, t_1, guard, all-open marker
    first = np.flatnonzero(slot == 0)[0]
    frame = opened[first : first + 9].astype(int)
    expected = [[0, 0, 0], [0, 0, 0], [0, 1, 0], [0, 0, 0], [0, 0, 1], [0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 1, 1]]
    np.testing.assert_array_equal(frame, expected)
    gaps = np.diff(t[first : first + 10])
    np.testing.assert_array_equal(gaps, [640, 192, 448, 192, 448, 192, 448, 192, 448])


def test_configure_while_running_waits_for_the_frame_boundary():
    core = FirmwareCore()
    core.trace(1000)  # mid-frame
    new = SlotConfig(slot_us=100, count=11)
    assert send(core, c.Command.CONFIGURE, new.to_bytes()).status == c.ErrorCode.OK
    assert status(core).pending
    assert send(core, c.Command.CONFIGURE, new.to_bytes()).status == c.ErrorCode.BUSY
    t, _, _, slot = core.trace(12 * 800 + 12 * 1600)
    boundary = np.flatnonzero(slot == 0)[0]
    assert np.all(np.diff(t[: boundary + 1]) <= 800)
    assert np.all(np.diff(t[boundary:]) == 1600)
    assert not status(core).pending


@pytest.mark.parametrize(
    "payload",
    [
        SlotConfig().to_bytes()[:-1],  # one order byte short
        bytes([19, 0, 0, 0, 0, 3, 1, 2, 3]),  # slot below 20 us
        bytes([0xA1, 0x0F, 0, 0, 0, 3, 1, 2, 3]),  # 4001 us
        bytes([50, 0, 45, 0, 0, 3, 1, 2, 3]),  # guard leaves < 12 us
        bytes([50, 0, 4, 0, 0, 3, 1, 2, 3]),  # guard shorter than the ISR
        bytes([50, 0, 0, 0, 0x04, 3, 1, 2, 3]),  # unknown flag
        bytes([50, 0, 0, 0, 0, 3, 1, 1, 3]),  # not a permutation
        bytes([50, 0, 0, 0, 0, 3, 1, 2, 4]),  # element beyond count
        bytes([50, 0, 0, 0, 0, 12]) + bytes(range(1, 13)),  # more than the board has
        bytes([50, 0, 0, 0, 0, 0]),  # no element
    ],
)
def test_out_of_range_configuration_is_nacked_and_changes_nothing(payload):
    core = FirmwareCore()
    before = status(core)
    reply = send(core, c.Command.CONFIGURE, payload)
    assert reply.status in (c.ErrorCode.OUT_OF_RANGE, c.ErrorCode.BAD_LENGTH)
    after = status(core)
    assert after.config == before.config and not after.pending and after.mode == before.mode
    assert after.last_error == reply.status and after.bad_frames == before.bad_frames + 1


def test_hold_stop_start():
    core = FirmwareCore()
    assert send(core, c.Command.HOLD, bytes([4])).status == c.ErrorCode.OK
    assert core.mode == c.Mode.HOLDING
    assert lines_to_open(*map(np.array, zip(core.lines(), strict=True))).tolist() == [
        [i == 3 for i in range(11)]
    ]
    assert core.trace(100_000)[0].size == 0  # frozen: no edges
    assert send(core, c.Command.HOLD, bytes([12])).status == c.ErrorCode.OK  # count + 1 = all open
    assert lines_to_open(*map(np.array, zip(core.lines(), strict=True))).all()
    assert send(core, c.Command.HOLD, bytes([13])).status == c.ErrorCode.OUT_OF_RANGE
    assert send(core, c.Command.STOP).status == c.ErrorCode.OK
    assert not lines_to_open(*map(np.array, zip(core.lines(), strict=True))).any()
    assert send(core, c.Command.START).status == c.ErrorCode.OK
    assert core.trace(800 * 12)[0].size >= 11


def test_version_reply_and_version_mismatch():
    core = FirmwareCore()
    info = send(core, c.Command.VERSION, version=7)  # VERSION answers whatever the host speaks
    assert info.status == c.ErrorCode.OK and info.payload[:4] == c.MAGIC
    assert int.from_bytes(info.payload[7:11], "little") == c.DEFINITION_HASH
    assert send(core, c.Command.START, version=7).status == c.ErrorCode.BAD_VERSION
    assert send(core, 0x55).status == c.ErrorCode.UNKNOWN_COMMAND


def test_garbage_frames_get_seqless_nacks():
    core = FirmwareCore()
    reply = decode_reply(core.feed(b"\x05\x01\x00")[:-1])  # COBS block runs past the end
    assert (reply.seq, reply.status) == (0, c.ErrorCode.BAD_FRAME)
    reply = decode_reply(core.feed(cobs_encode(b"\x01\x02\x02\x00\x00") + b"\x00")[:-1])
    assert reply.status == c.ErrorCode.BAD_CRC
    reply = decode_reply(core.feed(bytes([1]) * 100 + b"\x00")[:-1])  # overlong
    assert reply.status == c.ErrorCode.BAD_FRAME
    assert core.feed(b"\x00\x00\x00") == b""  # idle delimiters are not frames


def test_persistent_defaults_survive_reset_not_power_on_of_erased_chip():
    core = FirmwareCore()
    cfg = SlotConfig(slot_us=75, count=5, order=(5, 4, 3, 2, 1))
    send(core, c.Command.CONFIGURE, cfg.to_bytes())
    assert send(core, c.Command.SAVE_DEFAULTS).status == c.ErrorCode.BAD_STATE  # running
    send(core, c.Command.STOP)
    assert send(core, c.Command.SAVE_DEFAULTS).status == c.ErrorCode.OK
    core.reset()
    st = status(core)
    assert st.config == cfg and st.defaults_from_flash and st.mode == c.Mode.RUNNING and not st.host_configured
    send(core, c.Command.STOP)
    send(core, c.Command.CLEAR_DEFAULTS)
    core.reset()
    assert status(core).config == SlotConfig() and not status(core).defaults_from_flash


def test_reset_command_resets_after_the_reply():
    core = FirmwareCore()
    send(core, c.Command.HOLD, bytes([2]))
    assert send(core, c.Command.RESET).status == c.ErrorCode.OK
    st = status(core)
    assert st.mode == c.Mode.RUNNING and not st.host_configured

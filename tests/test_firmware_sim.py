"""The real cross-built ELF in mspdebug's simulator: TCE sequence and slot timing from reset, and a
command frame through the ELF's own parser (via the receive seam)."""

from __future__ import annotations

import numpy as np
import pytest

from polo.firmware import build as firmware_build
from polo.firmware import sim as firmware_sim
from polo.link import constants as c
from polo.link.config import BoardStatus, SlotConfig
from polo.link.frame import cobs_decode, cobs_encode, crc16, decode_reply, encode_request
from polo.sdr.emulator.board import lines_to_open


@pytest.fixture(scope="module")
def elf():
    return firmware_build.cross_build().elf_path


@pytest.fixture(scope="module")
def sim_module():
    return firmware_sim


def test_default_sequence_from_reset_is_tce_order_with_exact_800_cycle_slots(elf, sim_module):
    trace = sim_module.run(elf, steps=400_000)
    edge_cycles, p1, p2 = trace.slot_edges()
    opened = lines_to_open(p1, p2)
    n = c.DEFAULT_COUNT
    assert len(edge_cycles) > 100 * (n + 1)
    # One element at a time: t_0 (none open), then 1, 2, ..., N, repeating.
    per_slot = opened.sum(axis=1)
    assert set(per_slot.tolist()) <= {0, 1}
    slot_state = np.where(per_slot == 0, 0, opened.argmax(axis=1) + 1)
    expected = np.arange(len(slot_state)) % (n + 1)
    np.testing.assert_array_equal(slot_state, expected)
    # The frame signal (P1.0) is high exactly in t_0.
    np.testing.assert_array_equal((p1 & 0x01) != 0, slot_state == 0)
    # Slot period: the exact 800-cycle grid (50 us at 16 MHz), each edge within a few cycles of it.
    k = np.arange(len(edge_cycles))
    residual = edge_cycles - (edge_cycles[0] + 800 * k)
    jitter = residual - np.median(residual)
    assert np.max(np.abs(jitter)) <= 8
    slope = np.polyfit(k, edge_cycles.astype(float), 1)[0]
    assert abs(slope - 800.0) < 0.01
    assert (edge_cycles[-1] - edge_cycles[0]) / (len(k) - 1) == pytest.approx(800.0, abs=8 / len(k))


def test_status_frame_through_the_elf_parser(elf, sim_module):
    trace = sim_module.run(elf, steps=20_000, rx=encode_request(0x5A, c.Command.STATUS))
    wire = trace.transmitted()
    assert wire.endswith(b"\x00") and wire.count(b"\x00") == 1
    reply = decode_reply(wire[:-1])
    assert (reply.seq, reply.command, reply.status) == (0x5A, c.Command.STATUS, c.ErrorCode.OK)
    status = BoardStatus.from_payload(reply.payload)
    assert status.mode == c.Mode.RUNNING
    assert status.config == SlotConfig()


def test_bad_crc_frame_is_nacked_by_the_elf(elf, sim_module):
    frame = bytearray(encode_request(1, c.Command.START))
    raw = bytearray(cobs_decode(bytes(frame[:-1])))
    raw[-1] ^= 0xFF
    assert crc16(bytes(raw)) != 0
    trace = sim_module.run(elf, steps=20_000, rx=cobs_encode(bytes(raw)) + b"\x00")
    reply = decode_reply(trace.transmitted()[:-1])
    assert reply.status == c.ErrorCode.BAD_CRC


def test_configure_frame_in_the_elf_changes_the_slot_timing(elf, sim_module):
    """CONFIGURE through the seam: 3 elements, order 3,1,2, 25 us slots -> 400-cycle slots."""
    cfg = SlotConfig(slot_us=25, count=3, order=(3, 1, 2))
    trace = sim_module.run(elf, steps=60_000, rx=encode_request(3, c.Command.CONFIGURE, cfg.to_bytes()))
    assert decode_reply(trace.transmitted()[:-1]).status == c.ErrorCode.OK
    edge_cycles, p1, p2 = trace.slot_edges()
    opened = lines_to_open(p1, p2)
    state = np.where(opened.any(axis=1), opened.argmax(axis=1) + 1, 0)
    gaps = np.diff(edge_cycles)
    new = np.flatnonzero(np.abs(gaps - 400) <= 8)
    assert len(new) > 40
    tail = state[new[0] + 1 :]
    first = np.flatnonzero(tail == 0)[0]
    np.testing.assert_array_equal(tail[first : first + 8], [0, 3, 1, 2, 0, 3, 1, 2])
    assert np.all(np.abs(gaps[new[0] :] - 400) <= 8)


def test_shortest_guard_edges_land_on_time(elf, sim_module):
    """24 us slots with the minimum 12 us guard: t_0 lasts 384 cycles, then guard and state edges
    192 cycles apart (t_0 needs no guard), none late or wrapped."""
    cfg = SlotConfig(slot_us=24, guard_us=12, count=3)
    trace = sim_module.run(elf, steps=60_000, rx=encode_request(4, c.Command.CONFIGURE, cfg.to_bytes()))
    assert decode_reply(trace.transmitted()[:-1]).status == c.ErrorCode.OK
    p2_writes = trace.cycle[trace.address == 0x29]
    gaps = np.diff(p2_writes)
    settled = np.flatnonzero(np.abs(gaps - 192) <= 8)
    assert len(settled) > 100
    tail = gaps[settled[0] :]
    nearest = np.where(np.abs(tail - 384) < np.abs(tail - 192), 384, 192)
    assert np.all(np.abs(tail - nearest) <= 8)
    frame_starts = np.flatnonzero(nearest == 384)
    assert np.all(np.diff(frame_starts) == 7)  # t_0, then guard + state for each of 3 elements

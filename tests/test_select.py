"""Gen2 Select: its bits (against the standard's field layout and CRC-16), its decoding from a PIE envelope as
`polo decode` does, and the emulated tags' answers under it over repeated rounds (matching and non-matching
tags, the SL and session flags, dual target, persistence and power loss)."""

from __future__ import annotations

import numpy as np
import pytest

from polo.sdr.emulator.reader import Population, ReaderConfig, TagSpec, inventory
from polo.sdr.gen2.commands import CommandError, Query, Select, ebv_bits, parse_command, read_ebv
from polo.sdr.gen2.crc import crc16_ok, hex_to_bits
from polo.sdr.gen2.pie import PieTiming, decode_commands, pie_envelope

EPCS = tuple(f"E2000000000000000000{k:04X}" for k in range(20))
TAGS = tuple(TagSpec(e, (0.3 * k - 3.0, 2.0, 0.0)) for k, e in enumerate(EPCS))


def test_select_bits_follow_the_standards_layout() -> None:
    cmd = Select.epc(EPCS[3])
    bits = cmd.to_bits()
    # 1010, Target 100 (SL), Action 000, MemBank 01 (EPC), Pointer EBV 0x20, Length 96, mask, Truncate 0, CRC-16.
    assert bits[:12].tolist() == [1, 0, 1, 0, 1, 0, 0, 0, 0, 0, 0, 1]
    assert bits[12:20].tolist() == [0, 0, 1, 0, 0, 0, 0, 0]
    assert bits[20:28].tolist() == [0, 1, 1, 0, 0, 0, 0, 0]
    assert np.array_equal(bits[28:124], hex_to_bits(EPCS[3]))
    assert bits[124] == 0 and bits.size == 4 + 3 + 3 + 2 + 8 + 8 + 96 + 1 + 16
    assert crc16_ok(bits)
    assert parse_command(bits) == (cmd, True)
    flipped = bits.copy()
    flipped[40] ^= 1
    parsed = parse_command(flipped)
    assert parsed is not None and parsed[1] is False


@pytest.mark.parametrize("value", [0, 1, 127, 128, 300, 16383, 16384, 1 << 20])
def test_ebv_round_trips_and_marks_its_extension_blocks(value: int) -> None:
    bits = ebv_bits(value)
    assert bits.size % 8 == 0
    assert all(bits[k] == 1 for k in range(0, bits.size - 8, 8)) and bits[-8] == 0
    assert read_ebv(np.concatenate([bits, [1, 0, 1]]).astype(np.uint8), 0) == (value, bits.size)


def test_select_with_a_long_pointer_and_a_short_mask_parses_back() -> None:
    cmd = Select(target=2, action=5, pointer=300, mask=(1, 0, 1), truncate=True)
    assert Select.from_bits(cmd.to_bits()) == (cmd, True)
    assert parse_command(cmd.to_bits()[:-1]) is None
    with pytest.raises(CommandError):
        Select(target=5)
    with pytest.raises(CommandError):
        Select.epc("not hex")


def test_select_is_decoded_from_its_pie_envelope_without_trcal() -> None:
    tari, rtcal, fs = 12.5e-6, 2.75 * 12.5e-6, 4e6
    select, query = Select.epc(EPCS[7]), Query(dr=64 / 3, m=4, sel=3)
    env = np.concatenate([
        np.ones(400), pie_envelope(select.to_bits(), tari_s=tari, rtcal_s=rtcal, trcal_s=None, sample_rate_hz=fs),
        np.ones(400), pie_envelope(query.to_bits(), tari_s=tari, rtcal_s=rtcal, trcal_s=3 * rtcal,
                                   sample_rate_hz=fs), np.ones(400)])
    frames = decode_commands(env, sample_rate_hz=fs)
    assert [f.name for f in frames] == ["Select", "Query"]
    assert frames[0].command == select and frames[0].trcal_s is None
    assert frames[1].command == query


def test_only_the_matching_tag_answers_round_after_round() -> None:
    rng = np.random.default_rng(1)
    alone = inventory(ReaderConfig(), TAGS[:1], 1.0, rng)
    selected = inventory(ReaderConfig(q=0).selecting((Select.epc(EPCS[3]),)), TAGS, 1.0, rng,
                         population=Population())
    counts = [selected.epc_replies(k) for k in range(len(TAGS))]
    assert counts[3] >= 0.95 * alone.epc_replies(0) and sum(counts) == counts[3]
    sent = [c for c in selected.commands if not c.query and parse_command(c.bits) is not None
            and isinstance(parse_command(c.bits)[0], Select)]
    # The SL Select and the session reset go out once per reselect period, not before every round.
    assert 2 * 4 <= len(sent) <= 2 * 5
    without = inventory(ReaderConfig(q=5), TAGS, 1.0, np.random.default_rng(1))
    assert without.epc_replies(3) < 0.1 * counts[3]


def test_state_aware_select_and_a_non_matching_mask() -> None:
    aware = ReaderConfig(q=0).selecting((Select.epc(EPCS[5], target=2),))
    assert aware.session == 2 and not aware.dual_target
    sched = inventory(aware, TAGS, 0.5, np.random.default_rng(2), population=Population())
    assert sched.epc_replies(5) > 50 and sum(sched.epc_replies(k) for k in range(len(TAGS))) == sched.epc_replies(5)
    nobody = inventory(ReaderConfig(q=0).selecting((Select.epc("E2000000000000000000FFFF"),)), TAGS, 0.3,
                       np.random.default_rng(3), population=Population())
    assert not [r for r in nobody.replies if r.kind == "EPC"]


def test_single_target_without_select_reads_a_tag_once_until_it_loses_power() -> None:
    cfg = ReaderConfig(dual_target=False)
    pop = Population()
    first = inventory(cfg, TAGS[:1], 0.3, np.random.default_rng(4), population=pop)
    assert first.epc_replies(0) == 1          # S0 flag B after the first read: silent under Target A
    again = inventory(cfg, TAGS[:1], 0.6, np.random.default_rng(4), start_s=0.3, population=pop)
    assert again.epc_replies(0) == 0
    pop.state(EPCS[0]).power(False, 0.6)      # out of the field: S0 resets to A
    pop.state(EPCS[0]).power(True, 0.7)
    back = inventory(cfg, TAGS[:1], 1.0, np.random.default_rng(4), start_s=0.7, population=pop)
    assert back.epc_replies(0) == 1


def test_dual_target_reads_every_round_and_s1_flags_decay() -> None:
    pop = Population()
    dual = inventory(ReaderConfig(session=1), TAGS[:1], 0.5, np.random.default_rng(5), population=pop)
    rounds = sum(1 for c in dual.commands if c.query)
    assert dual.epc_replies(0) >= rounds - 1
    state = pop.state(EPCS[0])
    state.set_flag(1, 1, 0.0)
    assert state.flag(1, 1.0) == 1 and state.flag(1, 2.5) == 0


def test_sl_persists_briefly_without_power() -> None:
    pop = Population()
    state = pop.state(EPCS[0])
    state.apply_select(Select.epc(EPCS[0]), True, 0.0)
    assert state.sl
    state.power(False, 1.0)
    state.power(True, 2.0)
    assert state.sl                           # 1 s without power: SL held
    state.power(False, 3.0)
    state.power(True, 6.0)
    assert not state.sl                       # 3 s: beyond the persistence


def test_a_select_on_the_air_is_decoded_with_its_crc16_checked() -> None:
    timing = PieTiming()
    select = Select.epc("E2000000000000000000000A")
    fs = 4e6
    good = pie_envelope(select.to_bits(), tari_s=timing.tari_s, rtcal_s=timing.rtcal_s, trcal_s=None,
                        sample_rate_hz=fs, depth=0.9)
    bad_bits = select.to_bits().copy()
    bad_bits[-1] ^= 1
    bad = pie_envelope(bad_bits, tari_s=timing.tari_s, rtcal_s=timing.rtcal_s, trcal_s=None, sample_rate_hz=fs,
                       depth=0.9)
    gap = np.ones(400)
    frames = decode_commands(np.concatenate([gap, good, gap, bad, gap]), sample_rate_hz=fs)
    assert [f.name for f in frames] == ["Select", "Select"]
    assert frames[0].command == select and [f.crc_ok for f in frames] == [True, False]

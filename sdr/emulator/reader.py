"""The emulated reader's inventory: Gen2 rounds of Query / QueryRep / ACK with T1/T2 timing, and the replies.

Tags draw a slot counter in [0, 2^Q - 1] at each Query; the tag whose counter is 0 answers RN16 after T1; a
lone RN16 is ACKed after T2 and the tag then backscatters PC + EPC + CRC-16 after another T1; two or more
RN16s collide (the reader cannot decode them, as its own receiver would not) and the reader moves on; an
empty slot waits T1 + T3. The schedule is a plain list of timed events; `polo.sdr.emulator.signal` renders
it, with GEN2's encoders (`pie_envelope`, `reply_waveform`) producing the waveforms.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from polo.sdr.gen2.commands import Ack, Query, QueryRep
from polo.sdr.gen2.crc import crc16, hex_to_bits, int_to_bits
from polo.sdr.gen2.pie import PieTiming, pie_segments
from polo.sdr.gen2.tag_encoding import ReplyFormat
from polo.sdr.gen2.timing import t1_nominal_s


@dataclass(frozen=True)
class ReaderConfig:
    """Reader link settings. Defaults: an Impinj-like dense-reader mode, Miller-4 at BLF 250 kHz.

    Tari 12.5 us, RTcal 2.75 Tari, TRcal = DR / BLF with DR = 64/3, modulation depth 90 %. ``t2_tpri``: the
    reader's turnaround after a reply, inside Gen2's 3-20 Tpri. ``t3_s``: extra wait in an empty slot.
    ``round_gap_s``: CW-only time between rounds (the reader's own processing / reporting).
    """

    tari_s: float = 12.5e-6
    rtcal_tari: float = 2.75
    dr: float = 64.0 / 3.0
    blf_hz: float = 250e3
    m: int = 4
    trext: bool = False
    q: int = 0
    depth: float = 0.9
    t2_tpri: float = 10.0
    t3_s: float = 20e-6
    round_gap_s: float = 200e-6

    @property
    def timing(self) -> PieTiming:
        rtcal = self.rtcal_tari * self.tari_s
        return PieTiming(tari_s=self.tari_s, rtcal_s=rtcal, trcal_s=self.dr / self.blf_hz)

    @property
    def reply_format(self) -> ReplyFormat:
        return ReplyFormat(blf_hz=self.blf_hz, m=self.m, trext=self.trext)

    @property
    def query(self) -> Query:
        return Query(dr=self.dr, m=self.m, trext=self.trext, q=self.q)


@dataclass(frozen=True)
class TagSpec:
    """An object tag: EPC (hex), world position, and its BLF error (tags' oscillators are loose in Gen2)."""

    epc_hex: str
    position_m: tuple[float, float, float]
    blf_error: float = 0.0

    @cached_property
    def reply_bits(self) -> np.ndarray:
        """PC + EPC + CRC-16 (PC: EPC length in words, no user memory indicator, no XPC, no UMI)."""
        epc = hex_to_bits(self.epc_hex)
        pc = int_to_bits((epc.size // 16) << 11, 16)
        body = np.concatenate([pc, epc])
        return np.concatenate([body, int_to_bits(crc16(body), 16)]).astype(np.uint8)


@dataclass(frozen=True)
class CommandEvent:
    start_s: float
    bits: np.ndarray
    query: bool
    duration_s: float


@dataclass(frozen=True)
class ReplyEvent:
    start_s: float
    tag: int
    kind: str
    bits: np.ndarray


@dataclass(frozen=True)
class ReaderSchedule:
    commands: tuple[CommandEvent, ...]
    replies: tuple[ReplyEvent, ...]
    duration_s: float

    def epc_replies(self, tag: int) -> int:
        return sum(1 for r in self.replies if r.kind == "EPC" and r.tag == tag)


def _command_s(bits: np.ndarray, timing: PieTiming, query: bool) -> float:
    t = timing if query else PieTiming(tari_s=timing.tari_s, rtcal_s=timing.rtcal_s, trcal_s=None)
    durations, _ = pie_segments(bits, t)
    return float(durations.sum())


def inventory(
    cfg: ReaderConfig,
    tags: tuple[TagSpec, ...],
    duration_s: float,
    rng: np.random.Generator,
    *,
    start_s: float = 0.0,
    stop_s: float | None = None,
) -> ReaderSchedule:
    """Inventory rounds from ``start_s`` until ``duration_s`` (the reader goes silent after ``stop_s``)."""
    timing = cfg.timing
    fmt = cfg.reply_format
    t1 = t1_nominal_s(timing.rtcal_s, cfg.blf_hz)
    t2 = cfg.t2_tpri / cfg.blf_hz
    end = duration_s if stop_s is None else min(duration_s, stop_s)
    commands: list[CommandEvent] = []
    replies: list[ReplyEvent] = []
    t = start_s
    n_slots = 1 << cfg.q
    # The round's commands are the same bits every time: encoded and timed once.
    query_bits, rep_bits = cfg.query.to_bits(), QueryRep(session=cfg.query.session).to_bits()
    query_s, rep_s = _command_s(query_bits, timing, True), _command_s(rep_bits, timing, False)
    while True:
        counters = rng.integers(0, n_slots, size=len(tags))
        for slot in range(n_slots):
            cmd_bits, length = (query_bits, query_s) if slot == 0 else (rep_bits, rep_s)
            if t + length + t1 + 2 * fmt.reply_s(128) + 2 * t1 + 2 * t2 > end:
                return ReaderSchedule(tuple(commands), tuple(replies), duration_s)
            commands.append(CommandEvent(t, cmd_bits, slot == 0, length))
            t += length + t1
            answering = np.flatnonzero(counters == slot)
            rn16s = [rng.integers(0, 2, 16).astype(np.uint8) for _ in answering]
            for j, bits in zip(answering, rn16s, strict=True):
                replies.append(ReplyEvent(t, int(j), "RN16", bits))
            if answering.size == 0:
                t += cfg.t3_s
                continue
            t += fmt.reply_s(16) + t2
            if answering.size > 1:
                continue
            ack = Ack(rn16=int("".join(map(str, rn16s[0].tolist())), 2)).to_bits()
            ack_s = _command_s(ack, timing, False)
            commands.append(CommandEvent(t, ack, False, ack_s))
            t += ack_s + t1
            tag = int(answering[0])
            bits = tags[tag].reply_bits
            replies.append(ReplyEvent(t, tag, "EPC", bits))
            t += fmt.reply_s(bits.size) + t2
        t += cfg.round_gap_s

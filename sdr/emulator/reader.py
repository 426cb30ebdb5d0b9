"""The emulated reader's inventory: Gen2 rounds of [Select] / Query / QueryRep / ACK with T1/T2/T4 timing.

Tags draw a slot counter in [0, 2^Q - 1] at each Query; the tag whose counter is 0 answers RN16 after T1; a
lone RN16 is ACKed after T2 and the tag then backscatters PC + EPC + CRC-16 after another T1; two or more
RN16s collide (the reader cannot decode them, as its own receiver would not) and the reader moves on; an
empty slot waits T1 + T3. The schedule is a plain list of timed events; `polo.sdr.emulator.signal` renders
it, with GEN2's encoders (`pie_envelope`, `reply_waveform`) producing the waveforms.

Every tag keeps its own Gen2 state across rounds (:class:`Population`): the four sessions' inventoried flags
and the SL flag (Gen2 6.3.2.2). A configured Select (frame-sync, no TRcal; T4 = 2 RTcal before the Query)
sets or clears the flag its Target names on the tags whose EPC bank matches its mask, by its Action (Table
6.30); a Query's Sel (Table 6.31: All, ~SL, SL) and Target (A/B of its session) pick the tags that take part;
a tag read in a round inverts its flag of that session at the next QueryRep or Query of that session (Annex
B, acknowledged state). ``dual_target`` alternates the Query's Target from round to round (Impinj's "dual
target" search), so tags read in one round answer in the next; with a fixed Target, a tag read once keeps
silent while its flag persists (S0: while powered; S1: ``S1_PERSISTENCE_S``; S2, S3, SL: while powered and
``PERSISTENCE_S`` after).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from polo.sdr.gen2.commands import Ack, Query, QueryRep, Select
from polo.sdr.gen2.crc import crc16, hex_to_bits, int_to_bits
from polo.sdr.gen2.pie import PieTiming, pie_segments
from polo.sdr.gen2.tag_encoding import ReplyFormat
from polo.sdr.gen2.timing import t1_nominal_s


@dataclass(frozen=True)
class ReaderConfig:
    """Reader link settings. Defaults: an Impinj-like dense-reader mode, Miller-4 at BLF 250 kHz.

    Tari 12.5 us, RTcal 2.75 Tari, TRcal = DR / BLF with DR = 64/3, modulation depth 90 %. ``t2_tpri``: the
    reader's turnaround after a reply, inside Gen2's 3-20 Tpri. ``t3_s``: extra wait in an empty slot.
    ``round_gap_s``: CW-only time between rounds (the reader's own processing / reporting; an assumption, not
    measured on a reader). No jitter is added to it: what Gen2 itself makes vary keeps the rounds off any fixed
    period (see :func:`inventory`).
    ``selects``: the Selects sent before every Query (none: no selection); ``sel``, ``session``, ``target``: the
    Query's fields; ``dual_target``: alternate the Target every round; ``reselect_s``: the Selects go out before
    the first round and again before the first round this long after (the flags they set persist in between);
    ``tx_power_dbm``: conducted transmit power (the link budget's tag chip power is for ``BUDGET_TX_POWER_DBM``).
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
    selects: tuple[Select, ...] = ()
    sel: int = 0
    session: int = 0
    target: int = 0
    dual_target: bool = True
    reselect_s: float = 0.25
    tx_power_dbm: float = 30.0

    @property
    def timing(self) -> PieTiming:
        rtcal = self.rtcal_tari * self.tari_s
        return PieTiming(tari_s=self.tari_s, rtcal_s=rtcal, trcal_s=self.dr / self.blf_hz)

    @property
    def reply_format(self) -> ReplyFormat:
        return ReplyFormat(blf_hz=self.blf_hz, m=self.m, trext=self.trext)

    def tag_reply_format(self, tag: TagSpec) -> ReplyFormat:
        """How ``tag`` answers this reader: the Query's format at the tag's own BLF (Gen2 allows 1 +- FrT)."""
        return ReplyFormat(blf_hz=self.blf_hz * (1.0 + tag.blf_error), m=self.m, trext=self.trext)

    @property
    def query(self) -> Query:
        return Query(dr=self.dr, m=self.m, trext=self.trext, sel=self.sel, session=self.session, target=self.target,
                     q=self.q)

    def selecting(self, selects: tuple[Select, ...]) -> ReaderConfig:
        """These settings with ``selects`` (in order), the selected tags read in every round. Selects on the SL
        flag are followed by a zero-length Select (it matches every tag, Gen2 6.3.2.12.1.1) that sets the
        session's flag to A; the Queries ask SL, dual target from A, and the SL flag persists, so the Selects
        are repeated only every ``reselect_s`` (a tag that came into the field is selected within it). Selects
        on a session's flag (state-aware) must precede every round: the Query asks All in that session, Target
        A, and a tag read in it turns B. No selects: no selection (every tag, dual target)."""
        from dataclasses import replace

        if not selects:
            return replace(self, selects=(), sel=0, target=0, dual_target=True)
        if all(s.target == 4 for s in selects):
            reset = Select(target=self.session, action=0, mask=())
            return replace(self, selects=(*selects, reset), sel=3, target=0, dual_target=True)
        return replace(self, selects=selects, sel=0, session=next(s.target for s in selects if s.target != 4),
                       target=0, dual_target=False, reselect_s=0.0)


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

    @cached_property
    def epc_bank_bits(self) -> np.ndarray:
        """The EPC memory bank as a Select sees it: StoredCRC (0x00), PC (0x10), EPC (from 0x20)."""
        reply = self.reply_bits
        return np.concatenate([reply[-16:], reply[:-16]])


BUDGET_TX_POWER_DBM = 30.0  # the conducted power of `polo.sdr.emulator.measure`'s budget (R420: 30 dBm)
S1_PERSISTENCE_S = 2.0   # Gen2 Table 6.20: S1 persists 0.5-5 s, powered or not; a typical middle value
PERSISTENCE_S = 2.0      # S2, S3 and SL persist more than 2 s without power (Table 6.20's minimum)


@dataclass
class TagState:
    """One tag's Gen2 flags: inventoried (0 = A, 1 = B) per session, SL, and the session of the round it was
    last acknowledged in (its flag inverts at that session's next QueryRep or Query)."""

    inventoried: list[int] = field(default_factory=lambda: [0, 0, 0, 0])
    sl: bool = False
    acknowledged: int | None = None
    s1_set_s: float = 0.0
    unpowered_s: float | None = None

    def flag(self, session: int, t_s: float) -> int:
        if session == 1 and self.inventoried[1] and t_s - self.s1_set_s > S1_PERSISTENCE_S:
            self.inventoried[1] = 0
        return self.inventoried[session]

    def set_flag(self, session: int, value: int, t_s: float) -> None:
        self.inventoried[session] = value
        if session == 1:
            self.s1_set_s = t_s

    def settle_acknowledged(self, session: int, t_s: float) -> None:
        """A QueryRep or Query of ``session``: an acknowledged tag of that session inverts its flag."""
        if self.acknowledged == session:
            self.set_flag(session, 1 - self.flag(session, t_s), t_s)
        self.acknowledged = None

    def apply_select(self, select: Select, matching: bool, t_s: float) -> None:
        """Gen2 Table 6.30: Action -> (what matching tags do, what the others do); 1 = assert SL or set A,
        0 = deassert SL or set B, -1 = negate, None = nothing."""
        self.acknowledged = None
        todo = _SELECT_ACTIONS[select.action][0 if matching else 1]
        if todo is None:
            return
        if select.target == 4:
            self.sl = (not self.sl) if todo == -1 else bool(todo)
            return
        s = select.target
        current = self.flag(s, t_s)
        self.set_flag(s, 1 - current if todo == -1 else (0 if todo == 1 else 1), t_s)

    def power(self, powered: bool, t_s: float) -> None:
        """Power lost: S0 resets to A at once; S2, S3 and SL after ``PERSISTENCE_S`` without power."""
        if not powered:
            if self.unpowered_s is None:
                self.unpowered_s = t_s
            self.inventoried[0] = 0
            self.acknowledged = None
            return
        if self.unpowered_s is not None and t_s - self.unpowered_s > PERSISTENCE_S:
            self.inventoried[2] = self.inventoried[3] = 0
            self.sl = False
        self.unpowered_s = None

    def takes_part(self, query: Query, t_s: float) -> bool:
        """Gen2 Table 6.31: Sel 00/01 all, 10 ~SL, 11 SL; and the session's flag equal to the Target."""
        if (query.sel == 2 and self.sl) or (query.sel == 3 and not self.sl):
            return False
        return self.flag(query.session, t_s) == query.target


_SELECT_ACTIONS: dict[int, tuple[int | None, int | None]] = {
    0: (1, 0), 1: (1, None), 2: (None, 0), 3: (-1, None), 4: (0, 1), 5: (0, None), 6: (None, 1), 7: (None, -1),
}


@dataclass
class Population:
    """The tags' states by EPC and the reader's Target for its next round (dual target), kept across rounds."""

    states: dict[str, TagState] = field(default_factory=dict)
    next_target: int | None = None
    last_select_s: float | None = None

    def state(self, epc_hex: str) -> TagState:
        return self.states.setdefault(epc_hex, TagState())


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
    population: Population | None = None,
) -> ReaderSchedule:
    """Inventory rounds from ``start_s`` until ``duration_s`` (the reader goes silent after ``stop_s``), the
    tags answering by their states in ``population`` (carried from earlier calls; default: fresh tags).

    The rounds follow Gen2's timing, so they do not repeat with a fixed period even with one tag at Q = 0:
    the ACK echoes the tag's random RN16 and a PIE data-1 (RTcal - Tari) is longer than a data-0 (Tari), so
    every round's length moves with the RN16's ones (by (RTcal - 2 Tari) each: 3.1 us at Tari 6.25 us and
    RTcal 2.5 Tari, a standard deviation of 6.25 us over the 16 bits); dual target alternates the Query's Target
    bit and with it its CRC-5. A tag answers T1 = MAX(RTcal, 10 Tpri) after a command on its own clock (its
    Tpri is 1 / its BLF, within Table 6.16's (1 +- FrT) tolerance) and backscatters at its own BLF; the
    reader sends its next command its fixed T2 (``t2_tpri``, within Table 6.16's 3-20 Tpri) after the last
    reply ends. The offsets add up from round to round, so the replies drift over the board's switching frame
    instead of locking to a few of its slots.
    """
    from dataclasses import replace

    timing = cfg.timing
    fmt = cfg.reply_format
    t1 = t1_nominal_s(timing.rtcal_s, cfg.blf_hz)
    t2 = cfg.t2_tpri / cfg.blf_hz
    # Each tag's own link clock: its T1 and the length of its replies.
    tag_fmt = [cfg.tag_reply_format(tag) for tag in tags]
    tag_t1 = [t1_nominal_s(timing.rtcal_s, f.blf_hz) for f in tag_fmt]
    end = duration_s if stop_s is None else min(duration_s, stop_s)
    pop = Population() if population is None else population
    states = [pop.state(t.epc_hex) for t in tags]
    commands: list[CommandEvent] = []
    replies: list[ReplyEvent] = []
    t = start_s
    n_slots = 1 << cfg.q
    session = cfg.session
    # The round's commands are the same bits every time: encoded and timed once.
    queries = {target: replace(cfg.query, target=target) for target in (0, 1)}
    query_bits = {target: q.to_bits() for target, q in queries.items()}
    rep_bits = QueryRep(session=session).to_bits()
    query_s = {target: _command_s(bits, timing, True) for target, bits in query_bits.items()}
    rep_s = _command_s(rep_bits, timing, False)
    select_bits = [sel.to_bits() for sel in cfg.selects]
    select_s = [_command_s(bits, timing, False) for bits in select_bits]
    # T4: at least 2 RTcal from a Select to the next command.
    selects_s = sum(select_s) + 2.0 * timing.rtcal_s * len(select_bits)
    matching = [[sel.matches(tag.epc_bank_bits) for tag in tags] for sel in cfg.selects]
    target = cfg.target if pop.next_target is None or not cfg.dual_target else pop.next_target
    while True:
        due = bool(cfg.selects) and (pop.last_select_s is None or t - pop.last_select_s >= cfg.reselect_s)
        if t + (selects_s if due else 0.0) + query_s[target] + t1 + 2 * fmt.reply_s(128) + 2 * t1 + 2 * t2 > end:
            return ReaderSchedule(tuple(commands), tuple(replies), duration_s)
        if due:
            pop.last_select_s, target = t, cfg.target
            for sel, bits, length, matches in zip(cfg.selects, select_bits, select_s, matching, strict=True):
                commands.append(CommandEvent(t, bits, False, length))
                for state, match in zip(states, matches, strict=True):
                    state.apply_select(sel, match, t)
                t += length + 2.0 * timing.rtcal_s
        query = queries[target]
        for state in states:
            state.settle_acknowledged(session, t)
        taking_part = np.flatnonzero([state.takes_part(query, t) for state in states])
        counters = np.full(len(tags), -1)
        counters[taking_part] = rng.integers(0, n_slots, size=taking_part.size)
        pop.next_target = target = 1 - target if cfg.dual_target else target
        for slot in range(n_slots):
            cmd_bits, length = (query_bits[query.target], query_s[query.target]) if slot == 0 else (rep_bits, rep_s)
            if t + length + t1 + 2 * fmt.reply_s(128) + 2 * t1 + 2 * t2 > end:
                return ReaderSchedule(tuple(commands), tuple(replies), duration_s)
            if slot:
                for state in states:
                    state.settle_acknowledged(session, t)
            commands.append(CommandEvent(t, cmd_bits, slot == 0, length))
            t += length
            answering = np.flatnonzero(counters == slot)
            rn16s = [rng.integers(0, 2, 16).astype(np.uint8) for _ in answering]
            for j, bits in zip(answering, rn16s, strict=True):
                replies.append(ReplyEvent(t + tag_t1[j], int(j), "RN16", bits))
            if answering.size == 0:
                t += t1 + cfg.t3_s
                continue
            t += max(tag_t1[j] + tag_fmt[j].reply_s(16) for j in answering) + t2
            if answering.size > 1:
                continue
            ack = Ack(rn16=int("".join(map(str, rn16s[0].tolist())), 2)).to_bits()
            ack_s = _command_s(ack, timing, False)
            commands.append(CommandEvent(t, ack, False, ack_s))
            tag = int(answering[0])
            t += ack_s + tag_t1[tag]
            states[tag].acknowledged = session
            bits = tags[tag].reply_bits
            replies.append(ReplyEvent(t, tag, "EPC", bits))
            t += tag_fmt[tag].reply_s(bits.size) + t2
        t += cfg.round_gap_s

"""A frequency-hopping reader received by a wideband USRP: the band captured at once, the carrier hopping in it.

The reader (``hw/regions.toml`` through :class:`polo.sdr.emulator.measure.HopSchedule`) visits its plan's channels
in a seeded pseudo-random order, each for ``dwell_s`` (FCC 15.247: pseudo-random, every channel used equally,
<= 0.4 s). At a hop its transmitter is muted while the synthesiser relocks (``gap_s``, with Gen2's power-down
and power-up ramps of ``ramp_s``: a raised cosine), and comes back with a frequency error that decays as the PLL
settles (``settle_hz`` e^{-t / settle_tau_s}) and an arbitrary new carrier phase. The reader does not start an
exchange that would not end before the next hop, and begins again ``resume_s`` after its carrier is back, so no
round crosses a hop (``straddle=True`` is a reader that keeps inventorying through its hops: the fault case).

Each dwell is the emulator's own signal (`polo.sdr.emulator.signal.render`) with the array, scene and reader's
field solved at that channel's frequency (`polo.sdr.emulator.measure.physics_at`: the wires keep their lengths),
rendered over the dwell's time interval on the board's one switch timeline: the board's clock does not hop.
The USRP is centred on the band (or wherever ``center_hz`` says) at ``sample_rate_hz``; each dwell goes through
the N210 DDC's response around its channel (`polo.sdr.emulator.radio.N210Ddc.channel_taps`) and is moved to its
offset at the output rate, where what lies past the output Nyquist folds over; the radio's impairments
(phase noise, DC, IQ imbalance, noise, sc16) then run continuously over the whole capture. The noise is white
at the output: the aliased noise of the halfbands' transition bands fills their roll-off, to within the
halfbands' power complementarity (about 1 dB at the very edge).

Faults: ``stop_hopping_after_s`` (the reader stays on its channel from then on), ``second_reader_db`` (another
reader's carrier and commands in band, that many dB below this one's, hopping on its own sequence).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy import signal as sps

from polo.errors import PoloError
from polo.sdr.emulator.measure import ChannelLevelTce, HopSchedule, physics_at
from polo.sdr.emulator.physics import ArrayPhysics
from polo.sdr.emulator.radio import EmulatedSource, ImpairedReceiver, N210Ddc
from polo.sdr.emulator.reader import ReplyEvent, TagSpec, inventory
from polo.sdr.emulator.scene import Scene
from polo.sdr.emulator.signal import reader_envelope, render
from polo.sdr.emulator.signal_chain import DEFAULT_EPC, SignalChainConfig, board_timeline
from polo.sdr.emulator.timeline import SwitchTimeline
from polo.sdr.frontend import FrontEndConfig, rotator
from polo.sdr.gen2.regions import ChannelPlan, channel_plan
from polo.sdr.receiver import Receiver, ReceiverConfig, ReceiverResult

RENDER_PIECE_S = 0.05  # a dwell is rendered in pieces of at most this (memory stays bounded at 25 MS/s)


@dataclass(frozen=True)
class HopConfig:
    """How the reader hops. ``dwell_s`` None: the plan's longest allowed dwell; ``channels``: the plan's
    channels it uses (None: all of them). ``gap_s``: carrier off at a hop
    (PA muted while the synthesiser relocks: a few hundred us for a COTS reader); ``ramp_s``: Gen2's RF envelope
    fall and rise at the edges of the gap; ``settle_hz``, ``settle_tau_s``: the PLL's frequency error when the
    carrier returns and its decay; ``resume_s``: carrier-only time after the gap before the reader's first
    Query on the new channel."""

    plan: str = "fcc"
    dwell_s: float | None = None
    gap_s: float = 300e-6
    ramp_s: float = 5e-6
    settle_hz: float = 20e3
    settle_tau_s: float = 40e-6
    resume_s: float = 500e-6
    straddle: bool = False
    stop_hopping_after_s: float | None = None
    second_reader_db: float | None = None
    channels: tuple[int, ...] | None = None

    def schedule(self, seed: int) -> HopSchedule:
        """The hop sequence (the plan's channels, or the subset ``channels`` a reader was set to, in the
        seeded pseudo-random order) with this dwell."""
        plan = channel_plan(self.plan)
        base = HopSchedule.from_plan(self.plan, seed)
        if self.channels is not None:
            if not self.channels or not all(0 <= c < plan.count for c in self.channels):
                raise PoloError(f"channels {self.channels} must be indices 0-{plan.count - 1} of plan {self.plan}")
            base = replace(base, order=np.array([c for c in base.order if c in self.channels]))
        dwell = plan.max_dwell_s if self.dwell_s is None else float(self.dwell_s)
        if not 4 * (self.gap_s + self.resume_s) < dwell <= plan.max_dwell_s:
            raise PoloError(f"dwell {dwell:g} s must be within ({4 * (self.gap_s + self.resume_s):g}, "
                            f"{plan.max_dwell_s:g}] s for plan {self.plan}")
        return replace(base, dwell_s=dwell)


@dataclass(frozen=True)
class Dwell:
    """One dwell: [start_s, end_s) on ``freq_hz`` (channel ``channel`` of the plan); the carrier is off over
    [start_s, on_s) (the hop into it), the reader inventories over [inventory_s, end_s)."""

    start_s: float
    end_s: float
    on_s: float
    inventory_s: float
    channel: int
    freq_hz: float


@dataclass(frozen=True)
class HoppingCapture:
    """A wideband capture and what happened in it (ground truth: for tests and evaluations only)."""

    samples: np.ndarray
    sample_rate_hz: float
    center_freq_hz: float
    dwells: tuple[Dwell, ...]
    replies: tuple[tuple[ReplyEvent, float], ...]  # every reply with the duration it lasts
    plan: ChannelPlan
    ddc: N210Ddc
    second_reader_dwells: tuple[Dwell, ...] = field(default=())

    def epc_replies(self, tag: int = 0) -> list[tuple[ReplyEvent, float]]:
        return [(r, d) for r, d in self.replies if r.kind == "EPC" and r.tag == tag]

    def straddles(self, start_s: float, duration_s: float) -> bool:
        """Whether [start, start + duration) reaches into a hop's carrier-off gap (or over a dwell's end)."""
        return any(start_s < d.on_s and start_s + duration_s > d.start_s for d in self.dwells)

    def dwell_at(self, time_s: float) -> Dwell | None:
        return next((d for d in self.dwells if d.start_s <= time_s < d.end_s), None)


def hop_dwells(schedule: HopSchedule, hop: HopConfig, plan: ChannelPlan, duration_s: float,
               phase_s: float) -> tuple[Dwell, ...]:
    """The dwells over [0, duration_s), the first begun ``phase_s`` before the capture; a reader that stops
    hopping stays on the channel it is on at ``hop.stop_hopping_after_s`` to the end."""
    out: list[Dwell] = []
    t = -phase_s
    while t < duration_s:
        if hop.stop_hopping_after_s is not None and out and t >= hop.stop_hopping_after_s:
            out[-1] = replace(out[-1], end_s=duration_s)
            break
        channel = int(schedule.order[len(out) % schedule.order.size])
        out.append(Dwell(t, t + schedule.dwell_s, t + hop.gap_s, t + hop.gap_s + hop.resume_s, channel,
                         float(plan.centres_hz[channel])))
        t += schedule.dwell_s
    return tuple(out)


def _edges(t: np.ndarray, on_s: float, end_s: float, ramp_s: float) -> np.ndarray:
    """The carrier's envelope over a dwell: 0 before ``on_s``, a raised-cosine rise over ``ramp_s`` from it, and
    the fall over ``ramp_s`` before ``end_s`` (the next hop's gap)."""
    rise = np.clip((t - on_s) / ramp_s, 0, 1)
    fall = np.clip((end_s - t) / ramp_s, 0, 1)
    return (0.5 - 0.5 * np.cos(np.pi * np.minimum(rise, fall))).astype(np.float32)


class WidebandReader:
    """Renders a hopping reader's inventory with ``tags`` (positions in the array frame) into a wideband capture."""

    def __init__(self, physics: ArrayPhysics, scene: Scene, config: SignalChainConfig = SignalChainConfig(),
                 hop: HopConfig = HopConfig(), *, sample_rate_hz: float = 25e6, center_hz: float | None = None) -> None:
        self.physics = physics
        self.scene = scene if config.measurement.drift else scene.without_drift()
        self.hop = hop
        self.plan = channel_plan(hop.plan)
        lo, hi = self.plan.span_hz
        self.center_hz = float((lo + hi) / 2 if center_hz is None else center_hz)
        self.ddc = N210Ddc.for_rate(sample_rate_hz)
        self.fs = self.ddc.output_rate_hz
        self.config = replace(config, signal=replace(config.signal, sample_rate_hz=self.fs))
        self._levels: dict[float, ChannelLevelTce] = {}

    def levels(self, freq_hz: float) -> ChannelLevelTce:
        """The link levels with everything solved at ``freq_hz`` (memoised per channel)."""
        if freq_hz not in self._levels:
            self._levels[freq_hz] = ChannelLevelTce(physics_at(self.physics, freq_hz), self.scene,
                                                    self.config.measurement)
        return self._levels[freq_hz]

    def capture(self, tags: tuple[TagSpec, ...], duration_s: float, rng: np.random.Generator) -> HoppingCapture:
        cfg, hop, fs = self.config, self.hop, self.fs
        n = int(round(duration_s * fs))
        schedule = hop.schedule(int(rng.integers(1 << 31)))
        dwells = hop_dwells(schedule, hop, self.plan, duration_s, float(rng.uniform(0, schedule.dwell_s)))
        # One board, one clock for the whole capture: the switch timeline does not hop.
        phase_s = float(rng.uniform(0, 1e-3))
        tl = board_timeline(cfg.plan, cfg.clock_ppm, cfg.board_start_s, duration_s + 1e-3, phase_s)
        timeline = SwitchTimeline(tl.change_times_s - phase_s, tl.open, tl.slot_index)
        out = np.zeros(n, dtype=np.complex64)
        replies: list[tuple[ReplyEvent, float]] = []
        carrier_power = None
        for dw in dwells:
            power, dwell_replies = self._dwell(out, dw, tags, timeline, rng, duration_s)
            carrier_power = power if carrier_power is None else carrier_power
            replies += dwell_replies
        second: tuple[Dwell, ...] = ()
        if hop.second_reader_db is not None and carrier_power is not None:
            second = self._second_reader(out, duration_s, rng, carrier_power)
        if carrier_power is None:
            raise PoloError("the emulated capture holds no carrier: make it longer than one hop gap")
        imp = cfg.impairments.with_(cfo_hz=0.0, channel_offset_hz=0.0,
                                    noise_dbc=cfg.noise_dbc() if cfg.measurement.noise else -300.0)
        radio = ImpairedReceiver(imp, rng, sample_rate_hz=fs, carrier_power=carrier_power)
        piece = int(RENDER_PIECE_S * fs)
        samples = np.concatenate([radio.apply(out[a : a + piece]) for a in range(0, n, piece)]) if n else out
        return HoppingCapture(samples, fs, self.center_hz, dwells, tuple(replies), self.plan, self.ddc, second)

    def _offset_hz(self, freq_hz: float) -> float:
        return freq_hz - self.center_hz + self.config.impairments.cfo_hz

    def _place(self, out: np.ndarray, clean: np.ndarray, i0: int, offset_hz: float, lock_phase: float) -> None:
        """``clean`` (the channel's baseband from output sample ``i0``) through the DDC around ``offset_hz``,
        moved there, added into ``out`` (the filter's tails included)."""
        taps = self.ddc.channel_taps(offset_hz)
        y = sps.oaconvolve(clean, taps, mode="full")[taps.size // 2 :][: clean.size + taps.size // 2]
        a = max(i0, 0)
        b = min(i0 + y.size, out.size)
        if b <= a:
            return
        rot = rotator(b - a, 2 * np.pi * offset_hz / self.fs, start=a) * np.complex64(np.exp(1j * lock_phase))
        out[a:b] += (y[a - i0 : b - i0] * rot).astype(np.complex64)

    def _dwell(self, out: np.ndarray, dw: Dwell, tags: tuple[TagSpec, ...], timeline: SwitchTimeline,
               rng: np.random.Generator, duration_s: float) -> tuple[float, list[tuple[ReplyEvent, float]]]:
        """Render one dwell into ``out``; the clean carrier's power and the replies begun there, each with its
        duration at the BLF its tag answered with."""
        cfg, hop, fs = self.config, self.hop, self.fs
        levels = self.levels(dw.freq_hz)
        physics = levels.physics
        if tags and cfg.measurement.drop_unpowered:
            chip = levels.chip_power_dbm(np.array([t.position_m for t in tags], dtype=float))
            tags = tuple(t for t, p in zip(tags, chip, strict=True) if p >= cfg.measurement.tag_sensitivity_dbm)
        # The reader ends its exchanges before the hop, unless it straddles hops (a fault).
        stop = dw.end_s + (0.02 if hop.straddle else 0.0)
        schedule = inventory(cfg.reader, tags, stop, rng, start_s=dw.inventory_s)
        pos = np.array([t.position_m for t in tags], dtype=float).reshape(-1, 3)
        amps = tuple(complex(a) for a in levels.illumination(pos, self.scene)) if tags else ()
        i_start = int(np.ceil(max(dw.on_s, 0.0) * fs))
        i_end = int(np.ceil(min(dw.end_s, duration_s) * fs))
        power = 0.0
        settled: dict[str, complex] | None = None
        lock_phase = float(rng.uniform(0, 2 * np.pi))
        piece = int(RENDER_PIECE_S * fs)
        for a in range(i_start, i_end, piece):
            m = min(piece, i_end - a)
            t0 = a / fs
            clean = render(physics, self.scene, timeline, cfg.reader, schedule, tags, cfg.signal, n_samples=m,
                           tag_amplitudes=amps, reference_tag=levels.reference_amplitude, t0_s=t0, settled=settled)
            settled = clean.settled
            power = clean.carrier_power
            t = t0 + np.arange(m) / fs
            x = clean.samples * _edges(t, dw.on_s, dw.end_s, hop.ramp_s)
            # The PLL's settling: a decaying frequency error, integrated into the phase.
            since = np.maximum(t - dw.on_s, 0.0)
            x *= np.exp(2j * np.pi * hop.settle_hz * hop.settle_tau_s * (1 - np.exp(-since / hop.settle_tau_s))
                        ).astype(np.complex64)
            self._place(out, x, a, self._offset_hz(dw.freq_hz), lock_phase)
        # What the tags began before the hop (a straddling reader's later exchanges never happened).
        return power, [(r, cfg.reader.tag_reply_format(tags[r.tag]).reply_s(r.bits.size)) for r in schedule.replies
                       if r.start_s < dw.end_s]

    def _second_reader(self, out: np.ndarray, duration_s: float, rng: np.random.Generator,
                       carrier_power: float) -> tuple[Dwell, ...]:
        """Another reader in band: its carrier and commands (its tags far away), on its own hop sequence."""
        hop, fs = self.hop, self.fs
        schedule = hop.schedule(int(rng.integers(1 << 31)))
        dwells = hop_dwells(schedule, replace(hop, stop_hopping_after_s=None), self.plan, duration_s,
                            float(rng.uniform(0, schedule.dwell_s)))
        amp = np.sqrt(carrier_power) * 10 ** (-float(hop.second_reader_db or 0.0) / 20)
        for dw in dwells:
            reads = inventory(self.config.reader, (), dw.end_s, rng, start_s=dw.inventory_s)
            a = int(np.ceil(max(dw.on_s, 0.0) * fs))
            b = int(np.ceil(min(dw.end_s, duration_s) * fs))
            if b <= a:
                continue
            t = np.arange(a, b) / fs
            env = reader_envelope(self.config.reader, reads, b - a, fs, a / fs) * _edges(t, dw.on_s, dw.end_s,
                                                                                          hop.ramp_s)
            self._place(out, (amp * env).astype(np.complex64), a, self._offset_hz(dw.freq_hz) + 1.3e3,
                        float(rng.uniform(0, 2 * np.pi)))
        return dwells


class HoppingTce:
    """TCE of one object tag through a hopping reader and the wideband receiver (``polo eval tce --hop``): the
    capture and the receiver's result, whose snapshots carry their channels."""

    def __init__(self, physics: ArrayPhysics, scene: Scene, hop: HopConfig = HopConfig(), *,
                 sample_rate_hz: float = 25e6, center_hz: float | None = None,
                 config: SignalChainConfig = SignalChainConfig()) -> None:
        self.reader = WidebandReader(physics, scene, config, hop, sample_rate_hz=sample_rate_hz, center_hz=center_hz)

    def receiver_config(self, packets: int, epc: str) -> ReceiverConfig:
        cfg, fs = self.reader.config, self.reader.fs
        return ReceiverConfig(sample_rate_hz=fs, frontend=FrontEndConfig.for_reply(fs, cfg.reader.blf_hz),
                              plan=cfg.plan, reply=cfg.reader.reply_format, epcs=(epc,), packets=packets,
                              channel_plan=self.reader.hop.plan)

    def run(self, tag_position_m: tuple[float, float, float], packets: int, seconds: float,
            rng: np.random.Generator, epc: str = DEFAULT_EPC) -> tuple[HoppingCapture, ReceiverResult]:
        tag = TagSpec(epc, tag_position_m, self.reader.config.tag_blf_error)
        cap = self.reader.capture((tag, *self.reader.config.extra_tags), seconds, rng)
        rx = Receiver(self.receiver_config(packets, epc), keep_replies=True)
        return cap, rx.run(EmulatedSource(cap.samples, sample_rate_hz=cap.sample_rate_hz,
                                          center_freq_hz=cap.center_freq_hz))


def hopping_capture(physics: ArrayPhysics, scene: Scene, tags: tuple[TagSpec, ...], duration_s: float,
                    rng: np.random.Generator, *, hop: HopConfig = HopConfig(), sample_rate_hz: float = 25e6,
                    center_hz: float | None = None, config: SignalChainConfig = SignalChainConfig()) -> HoppingCapture:
    """``duration_s`` of a hopping reader inventorying ``tags``, as a wideband USRP captures it (for ``polo bench
    rx --hop PLAN`` and ``polo eval tce --hop PLAN``)."""
    return WidebandReader(physics, scene, config, hop, sample_rate_hz=sample_rate_hz,
                          center_hz=center_hz).capture(tags, duration_s, rng)


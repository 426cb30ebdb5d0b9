"""TCE through the whole signal chain: IQ generation, USRP impairments, front end, decoding, slot alignment.

:class:`SignalChainTce` has the interface of `polo.sdr.emulator.measure.ChannelLevelTce`, so evaluations can
swap one for the other (``polo eval far --signal``). The levels follow the same link budget: the carrier
stands ``MeasurementConfig.cw_over_reference_tag_db`` above the reference tag, the tags' illumination is the
channel-level model's (reader panel pattern included; a tag below the chip sensitivity does not reply), and
the receiver noise is set so the per-sample SNR at the reference point is ``MeasurementConfig.snr_db``.

A reader held on another channel (``channel_hz``, or :meth:`SignalChainTce.at_channel`: what a calibration over a
hopping reader's channels measures with) is solved at that carrier as the channel-level model does: the array
(same wires), the scene and the reader's field at its wavelength, the noise and the carrier level those of the
array's own carrier (the budget is not re-referenced per channel). The USRP is tuned to the channel and the
receiver names the channel it measures (snapped to the grid of the ``hw/regions.toml`` plan the channel is on,
as a receiver told the reader's region does: the USRP's own carrier offset is kHz).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from polo.link.client import BoardLink
from polo.link.config import SlotConfig
from polo.sdr.emulator.board import BoardClock, EmulatedBoard
from polo.sdr.emulator.measure import ChannelLevelTce, MeasurementConfig, physics_at
from polo.sdr.emulator.physics import ArrayPhysics
from polo.sdr.emulator.radio import UsrpImpairments, apply_impairments
from polo.sdr.emulator.reader import ReaderConfig, TagSpec, inventory
from polo.sdr.emulator.scene import Scene
from polo.sdr.emulator.signal import SignalConfig, render
from polo.sdr.emulator.timeline import SwitchTimeline
from polo.sdr.frontend import FrontEndConfig
from polo.sdr.gen2.regions import channel_plans
from polo.sdr.hops import grid_residual_hz
from polo.sdr.receiver import Receiver, ReceiverConfig, ReceiverResult
from polo.sdr.slots import SlotPlan
from polo.sdr.snapshot import ChannelSnapshot

DEFAULT_EPC = "E2000000000000000000000A"
_BOARDS: dict[tuple[float, float, int, int, bool], EmulatedBoard] = {}


def board_timeline(plan: SlotPlan, clock_ppm: float, board_start_s: float, duration_s: float,
                   start_s: float) -> SwitchTimeline:
    """Switch states from the emulated board (the real firmware core), configured over its serial link with
    ``plan`` and started; one board per configuration is kept for the process."""
    key = (float(clock_ppm), float(board_start_s), plan.elements, int(plan.slot_us), plan.marker)
    board = _BOARDS.get(key)
    if board is None:
        board = EmulatedBoard(BoardClock(ppm=clock_ppm, startup_offset_s=-board_start_s), pace_baud=0)
        order = plan.order or None
        with BoardLink(board.port) as link:
            link.configure(SlotConfig(slot_us=int(plan.slot_us), count=plan.elements, order=order,
                                      marker=plan.marker is not False))
            link.start()
        _BOARDS[key] = board
    return board.timeline(duration_s, start_s)


@dataclass(frozen=True)
class SignalChainConfig:
    """Everything the signal-level measurement needs; defaults are the documented realistic ones.

    ``clock_ppm``: the MCU slot clock's error (a calibrated MSP430 DCO is within about 1 %: 3000 ppm is a
    typical draw); ``board_start_s``: when the board's first frame starts relative to the radio's sample 0;
    ``tag_blf_error``: the object tag's BLF offset (tags' oscillators: a few percent). ``learn_link``: the
    receiver reads the link (M, TRext, BLF) off the reader's Queries, as a live receiver does, instead of being
    told the reader's settings.
    """

    measurement: MeasurementConfig = MeasurementConfig()
    reader: ReaderConfig = ReaderConfig()
    signal: SignalConfig = SignalConfig()
    impairments: UsrpImpairments = UsrpImpairments()
    plan: SlotPlan = SlotPlan()
    clock_ppm: float = 3000.0
    board_start_s: float = 0.37e-3
    tag_blf_error: float = 0.02
    extra_tags: tuple[TagSpec, ...] = field(default=())
    learn_link: bool = False

    def noise_dbc(self) -> float:
        """Noise per sample relative to the carrier that gives ``measurement.snr_db`` at the reference (at the
        budget's sample rate; the noise density stays, so a faster capture has more noise per sample)."""
        wider_db = 10 * np.log10(self.signal.sample_rate_hz / self.measurement.sample_rate_hz)
        return -(self.measurement.snr_db + self.measurement.cw_over_reference_tag_db) + float(wider_db)


class SignalChainTce:
    """Snapshots of object tags measured by the emulated receiver, like ``ChannelLevelTce``."""

    def __init__(self, physics: ArrayPhysics, scene: Scene, config: SignalChainConfig = SignalChainConfig(),
                 channel_hz: float | None = None) -> None:
        self.physics = physics
        self.scene = scene if config.measurement.drift else scene.without_drift()
        self.config = config
        self.channel_hz = None if channel_hz is None else float(channel_hz)
        self.solved = physics if self.channel_hz is None else physics_at(physics, self.channel_hz)
        self._at_channel: dict[float, SignalChainTce] = {}
        fs = config.signal.sample_rate_hz
        rx = ReceiverConfig(
            sample_rate_hz=fs,
            frontend=None if config.learn_link else FrontEndConfig.for_reply(fs, config.reader.blf_hz),
            plan=config.plan,
            reply=None if config.learn_link else config.reader.reply_format,
            channel_plan=None if self.channel_hz is None else plan_holding(self.channel_hz),
        )
        self.receiver_config = rx
        # The link levels of the channel-level model, so both measurements face the same budget.
        self.levels = ChannelLevelTce(physics, scene, config.measurement)
        self.reference_tag = self.levels.reference_amplitude
        self.last_result: ReceiverResult | None = None  # of the last snapshot, for evaluations
        self.last_sent = 0  # EPC replies the first tag sent in the last capture (ground truth, for eval only)

    def at_channel(self, channel_hz: float) -> SignalChainTce:
        """This measurement (physics, scene, config) with the reader held on ``channel_hz``; memoised."""
        f = float(channel_hz)
        if f not in self._at_channel:
            self._at_channel[f] = SignalChainTce(self.physics, self.scene, self.config, channel_hz=f)
        return self._at_channel[f]

    def capture(
        self, tags: tuple[TagSpec, ...], duration_s: float, rng: np.random.Generator, time_s: float = 0.0
    ) -> np.ndarray:
        """The USRP's complex64 samples of ``duration_s`` of inventory with ``tags``, from ``time_s``."""
        cfg = self.config
        fs = cfg.signal.sample_rate_hz
        n = int(round(duration_s * fs))
        # The board runs on its own clock: a random frame phase for every capture, shifted onto radio time.
        phase_s = float(rng.uniform(0, 1e-3))
        tl = board_timeline(cfg.plan, cfg.clock_ppm, cfg.board_start_s, duration_s + 1e-4, phase_s)
        timeline = SwitchTimeline(tl.change_times_s - phase_s + time_s, tl.open, tl.slot_index)
        if tags and cfg.measurement.drop_unpowered:
            # A tag whose chip gets less than its sensitivity does not answer (it stays in the field, silent).
            at = np.array([t.position_m for t in tags], dtype=float)
            chip = self.levels.chip_power_dbm(at)
            if self.solved is not self.physics:  # the field at this carrier over the budget's (the array's)
                chip = chip + 20.0 * np.log10(np.abs(self.levels.illumination(at, self.scene, self.solved))
                                              / np.abs(self.levels.illumination(at, self.scene)))
            powered = tuple(t for t, p in zip(tags, chip, strict=True) if p >= cfg.measurement.tag_sensitivity_dbm)
            tags = powered
        schedule = inventory(cfg.reader, tags, time_s + duration_s, rng, start_s=time_s + 0.2e-3)
        self.last_sent = schedule.epc_replies(0)
        pos = np.array([t.position_m for t in tags], dtype=float).reshape(-1, 3)
        amps = tuple(complex(a) for a in self.levels.illumination(pos, self.scene, self.solved)) if tags else ()
        clean = render(self.solved, self.scene, timeline, cfg.reader, schedule, tags, cfg.signal,
                       n_samples=n, tag_amplitudes=amps, reference_tag=self.reference_tag, t0_s=time_s)
        imp = cfg.impairments
        if cfg.measurement.noise:
            imp = imp.with_(noise_dbc=cfg.noise_dbc())
        else:
            imp = imp.with_(noise_dbc=-300.0)
        return apply_impairments(clean.samples, imp, rng, sample_rate_hz=fs, carrier_power=clean.carrier_power)

    def packet_s(self) -> float:
        """Time of one inventory exchange (Query, RN16, ACK, EPC) with one tag in the field."""
        r = self.config.reader
        fmt = r.reply_format
        return 1.9e-3 + fmt.reply_s(16) + fmt.reply_s(128) + r.round_gap_s

    def snapshot(self, tag_position_m: np.ndarray, packets: int, rng: np.random.Generator,
                 time_s: float = 0.0, epc: str = DEFAULT_EPC) -> ChannelSnapshot:
        """TCE of the tag at ``tag_position_m`` (3,) from ``packets`` EPC replies through the signal chain."""
        if packets < 1:
            raise ValueError("packets must be >= 1")
        pos = tuple(float(v) for v in np.asarray(tag_position_m, float).ravel()[:3])
        if len(pos) == 2:
            pos = (pos[0], pos[1], 0.0)
        tag = TagSpec(epc, (pos[0], pos[1], pos[2]), self.config.tag_blf_error)
        duration = (packets + 1.5) * self.packet_s() + 2e-3
        samples = self.capture((tag, *self.config.extra_tags), duration, rng, time_s)
        rx = Receiver(replace(self.receiver_config, epcs=(epc,), packets=packets))
        result = rx.process(samples, center_freq_hz=self.channel_hz)
        self.last_result = result
        if result.snapshots:
            return result.snapshots[0]
        flags = ("invalid", *(p.split(":")[0] for p in result.status.problems))
        n = self.physics.array.count
        return ChannelSnapshot(epc=epc, h=np.zeros(n, complex), time_s=time_s, packets=0,
                               noise_std=np.full(n, np.inf), flags=tuple(flags) or ("invalid",),
                               channel_hz=self.channel_hz)

    def snapshots(self, tag_positions_m: np.ndarray, packets: int, rng: np.random.Generator,
                  time_s: float = 0.0, epc: str = DEFAULT_EPC) -> list[ChannelSnapshot]:
        """One snapshot per position (B, 3); snapshot b starts at time_s + b * (capture length)."""
        pos = np.atleast_2d(np.asarray(tag_positions_m, dtype=float))
        if pos.shape[-1] == 2:
            pos = np.column_stack([pos, np.zeros(len(pos))])
        step = (packets + 1.5) * self.packet_s() + 2e-3
        return [self.snapshot(p, packets, rng, time_s + b * step, epc) for b, p in enumerate(pos)]


def plan_holding(channel_hz: float) -> str | None:
    """The key of the first ``hw/regions.toml`` plan with a channel centred on ``channel_hz`` (within 1 kHz)."""
    return next((key for key, plan in channel_plans().items()
                 if plan.channel_of(channel_hz) is not None and abs(grid_residual_hz(plan, channel_hz)) <= 1e3), None)

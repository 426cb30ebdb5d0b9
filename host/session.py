"""One live session: the board over its serial link, the radio on its own thread, the streaming receiver.

`polo run` and the calibration procedure run on it. It is the only place that knows whether the board and the
radio are real (a LaunchPad on a serial port, a USRP through UHD) or emulated (the firmware core on a
pseudo-terminal, the signal-level world); everything after it sees a serial port and a sample stream.

Opening it: the link's VERSION handshake checks the firmware's protocol version and definition hash; the
board is configured from the array and the calibration's switch configuration (frame marker on), the
configuration is read back and the receiver is given the slot plan the board REPORTS; the reader's link
parameters are read off its Queries by the receiver. With reader control (`polo.reader.control`, LLRP) the
radio streams from then on while the reader is set up (its mode, power, channels and the Select on the tag to
follow, found by a survey when not given), and the receiver follows the tag the reader selected. A watchdog
polls the board: a reset is seen (the link restores the configuration and restarts the sequence; the receiver
searches the slot grid again) and a board that stops answering is reported. Closing it stops the reader's
inventory, the sequencer and the radio, Ctrl-C included.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

import numpy as np

from polo.array import ArrayDefinition
from polo.errors import DeviceError
from polo.health import HealthMonitor
from polo.link.client import BoardLink
from polo.link.config import SlotConfig
from polo.sdr.receiver import BlockReport, Receiver, ReceiverConfig
from polo.sdr.slots import SlotPlan
from polo.sdr.snapshot import ChannelSnapshot
from polo.sdr.sources.base import Chunk, SampleSource
from polo.sdr.sources.sigmf_io import SigmfWriter
from polo.sdr.sources.threaded import ThreadedSource

if TYPE_CHECKING:
    from polo.reader.control import ReaderControl, ReaderRequest

# The receiver drops this much of every slot after its start beyond the firmware's own guard: the switch
# settles within about 1 us and the channel filter's half length adds 4 us (SlotPlan.guard_us).
RECEIVER_GUARD_US = 5.0


@dataclass(frozen=True)
class SessionConfig:
    """How a session runs. ``switch``: the board configuration it sets (the calibration's, frame marker on);
    ``epcs``: the tags to follow (empty: every tag that answers); ``packets``: EPC replies per snapshot;
    ``block_s``: the receiver's processing block (a packet waits half a block on average for its block's
    end, then for the block's processing; `polo bench e2e --block-s` measures the trade against CPU);
    ``queue_s``: radio samples queued before the oldest are dropped; ``watch_s``: board status poll period;
    ``decode_commands``: decode every reader command too (a recording's annotations)."""

    switch: SlotConfig = field(default_factory=lambda: SlotConfig(marker=True))
    epcs: tuple[str, ...] = ()
    packets: int = 8
    # 12 ms: with the compiled decoder and slot alignment, `polo bench e2e --json --seconds 4 --block-s B` on this
    # project's 2-core machine, otherwise idle, gave a fix latency of 17.0-18.5 ms median and 26.5-28 ms p99 at
    # 12 ms blocks (3 runs; 0.73-0.87 s of CPU per second of capture, the emulator's rendering included, no queue
    # drops), against 21.7-22.5 / 32 ms at 15 ms and 17.7 / 32.7 ms at 10 ms (0.88 s of CPU).
    block_s: float = 0.012
    queue_s: float = 1.0
    watch_s: float = 1.0
    decode_commands: bool = False


def slot_plan(config: SlotConfig) -> SlotPlan:
    """The receiver's slot plan from the configuration the board reports."""
    order = config.element_order
    return SlotPlan(elements=config.count, slot_us=float(config.slot_us),
                    order=() if order == tuple(range(1, config.count + 1)) else order, marker=config.marker,
                    guard_us=RECEIVER_GUARD_US + config.guard_us)


class _Tee:
    """The receiver's source, every chunk it reads also written to a recording (the samples it processed, with
    the gaps it saw)."""

    def __init__(self, source: SampleSource, writer: SigmfWriter) -> None:
        self.source, self.writer = source, writer

    @property
    def sample_rate_hz(self) -> float:
        return self.source.sample_rate_hz

    @property
    def center_freq_hz(self) -> float:
        return self.source.center_freq_hz

    @property
    def metadata(self) -> dict[str, Any]:
        return self.source.metadata

    def read(self, n: int) -> Chunk:
        chunk = self.source.read(n)
        if chunk.samples.size:
            self.writer.write(chunk.samples, start_sample=chunk.start_sample, overflow_before=chunk.overflow_before)
        return chunk


class LiveSession:
    """A started board, a streaming radio and the receiver. Build with :meth:`hardware` or :meth:`emulated`.

    ``health`` gets one line per health event; ``emulator`` holds the emulated world's handles (the board and
    the world) for the emulator's own drivers (the robot's approach, fault injection), None on hardware.
    """

    def __init__(self, link: BoardLink, radio: SampleSource, array: ArrayDefinition, config: SessionConfig, *,
                 health: Callable[[str], None] | None = None, emulator: Any = None,
                 reader: ReaderRequest | None = None, reader_address: str | None = None) -> None:
        self.link = link
        self.radio = radio
        self.array = array
        self.config = config
        self.emulator = emulator
        self.health = HealthMonitor(health or (lambda _line: None), epcs=config.epcs)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._closed = False
        self.board_config = self._configure()
        self._opened_utc = datetime.now(UTC)
        # A radio with no real-time pace (the emulator as fast as processed) waits for the processing instead.
        self.queue = ThreadedSource(radio, queue_s=config.queue_s, lossless=not getattr(radio, "realtime", True))
        receiver_config = ReceiverConfig(sample_rate_hz=radio.sample_rate_hz, plan=slot_plan(self.board_config),
                                         reply=None, epcs=config.epcs, packets=config.packets,
                                         block_s=config.block_s, decode_commands=config.decode_commands)
        # The compiled kernels load now, before the radio streams, not behind its first blocks.
        Receiver(receiver_config).warm_up()
        self.reader: ReaderControl | None = None
        if reader is not None:
            config = self._control_reader(reader, reader_address)
            self.config = config
            self.health.epcs = config.epcs
        self.receiver = Receiver(replace(receiver_config, epcs=config.epcs), observer=self._observe)
        self.recorder: SigmfWriter | None = None
        self._watchdog = threading.Thread(target=self._watch, name="polo-board-watchdog", daemon=True)
        self._watchdog.start()

    def _control_reader(self, request: ReaderRequest, address: str | None) -> SessionConfig:
        """Set the reader up while the radio streams (a survey needs the reader's rounds to go on); the
        configuration with the EPCs the reader selected to follow."""
        from polo.reader.control import ReaderControl

        self.reader = ReaderControl(request, health=self.health.emit)
        self.queue.start()
        try:
            epcs = self.reader.open(address)
        except BaseException:
            self.queue.close()
            self.reader.close()
            raise
        return replace(self.config, epcs=tuple(e.upper() for e in epcs))

    @property
    def start_utc(self) -> datetime:
        """UTC of the stream's first sample (until it arrives, of the session's opening)."""
        return self.queue.first_sample_utc or self._opened_utc

    # -- construction ---------------------------------------------------------------------------------------
    @classmethod
    def hardware(cls, port: str, usrp: Any, array: ArrayDefinition, config: SessionConfig, *,
                 health: Callable[[str], None] | None = None, reader: ReaderRequest | None = None) -> LiveSession:
        """The LaunchPad on ``port`` and a USRP (``usrp``: a :class:`polo.sdr.sources.usrp.UsrpConfig`); the
        reader controlled over LLRP when ``reader`` is given."""
        from polo.sdr.sources.usrp import UsrpSource

        link = BoardLink(port)
        try:
            radio = UsrpSource(usrp)
        except BaseException:
            _stop_and_close(link)
            raise
        for warning in radio.warnings:
            (health or (lambda _line: None))(warning)
        try:
            return cls(link, radio, array, config, health=health, reader=reader)
        except BaseException:
            radio.close()
            _stop_and_close(link)
            raise

    @classmethod
    def emulated(cls, array: ArrayDefinition, scene: str, config: SessionConfig, *, seed: int = 0,
                 tags: tuple[tuple[str, tuple[float, float, float]], ...] = (), realtime: bool = True,
                 health: Callable[[str], None] | None = None, reader: ReaderRequest | None = None,
                 **radio_options: Any) -> LiveSession:
        """The emulated board on its pseudo-terminal and the signal-level world of ``scene`` with ``tags``
        (EPC, world position) in it; ``realtime=False`` delivers samples as fast as they are processed.
        ``reader`` at address "emulated": the world's reader behind its own LLRP server on loopback
        (`polo.sdr.emulator.llrp_reader`), so reader control takes the same path as on hardware."""
        from polo.sdr.emulator.board import BoardClock, EmulatedBoard
        from polo.sdr.emulator.live import EmulatedRadio, EmulatedWorld
        from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
        from polo.sdr.emulator.scene import make_scene
        from polo.sdr.emulator.signal_chain import SignalChainConfig

        chain = SignalChainConfig()
        physics = ArrayPhysics.build(array, seed=UNIT_SEED)
        world = EmulatedWorld(make_scene(scene, seed=seed))
        for epc, position in tags:
            world.place_tag(epc, position, chain.tag_blf_error)
        board = EmulatedBoard(BoardClock(ppm=chain.clock_ppm), driven=True)
        radio = EmulatedRadio(physics, world, board, np.random.default_rng([seed, 11]), chain, realtime=realtime,
                              **radio_options)
        try:
            link = BoardLink(board.port)
        except BaseException:
            board.close()
            raise
        llrp = None
        if reader is not None and reader.address == "emulated":
            from polo.sdr.emulator.llrp_reader import LlrpReaderEmulator

            llrp = LlrpReaderEmulator(world, radio.levels, clock=lambda: radio.time_s,
                                      channel_hz=radio.center_freq_hz)
        emulator = EmulatedHandles(board=board, world=world, radio=radio, physics=physics, llrp=llrp)
        try:
            return cls(link, radio, array, config, health=health, emulator=emulator, reader=reader,
                       reader_address=None if llrp is None else f"127.0.0.1:{llrp.port}")
        except BaseException:
            link.close()
            board.close()
            if llrp is not None:
                llrp.close()
            raise

    def _configure(self) -> SlotConfig:
        """Configure and start the board; the configuration it reports back."""
        want = self.config.switch
        if want.count != self.array.count:
            raise DeviceError(f"the switch configuration drives {want.count} elements but array '{self.array.name}' "
                              f"has {self.array.count}: use the calibration made for this array")
        with self._lock:
            self.link.stop()
            self.link.configure(want)
            reported = self.link.status().config
            if reported != want:
                raise DeviceError(f"the board reports configuration {reported} after being set to {want}: "
                                  "reflash it with `polo flash`")
            self.link.start()
        return reported

    # -- running --------------------------------------------------------------------------------------------
    def record(self, writer: SigmfWriter) -> None:
        """Write every sample the receiver processes, and an annotation per reader command and tag reply."""
        self.recorder = writer

    def snapshots(self, stop: Callable[[], bool] | None = None) -> Iterator[ChannelSnapshot]:
        """Snapshots as they complete, until the radio ends, ``stop()`` is true or the session is closed."""
        source: SampleSource = self.queue if self.recorder is None else _Tee(self.queue, self.recorder)

        def stopped() -> bool:
            return self._stop.is_set() or (stop is not None and stop())

        yield from self.receiver.stream(source, stop=stopped)

    def _observe(self, report: BlockReport) -> None:
        fs = self.radio.sample_rate_hz
        self.health.block(report, self.receiver.status, fs)
        counters = self.queue.counters
        radio = getattr(self.radio, "counters", {})
        dropped = radio.get("dropped_samples", 0) + counters["queue_dropped_samples"]
        self.health.set("overflow", f"samples dropped: {dropped} so far (radio {radio.get('overflow', 0)} overflows, "
                        f"{counters['queue_drops']} chunks at the processing queue): frames re-aligned"
                        if self.health.grew("dropped", dropped) else None)
        late = float(radio.get("late_s", 0.0))
        self.health.set("pace", f"the emulator renders slower than real time ({late:.1f} s behind): use --fast"
                        if late > 1.0 else None)
        level = getattr(self.radio, "level_report", None)
        if callable(level):
            self.health.set("gain", level())
        if self.recorder is not None:
            self._annotate(self.recorder, report)

    @staticmethod
    def _annotate(writer: SigmfWriter, report: BlockReport) -> None:
        for frame in report.commands:
            writer.annotate(writer.file_position(int(frame.start_sample)), int(frame.end_sample - frame.start_sample),
                            f"reader {frame.name}", **{"polo:crc_ok": frame.crc_ok})
        for reply in report.replies:
            writer.annotate(writer.file_position(reply.start_sample), reply.n_samples, "tag EPC",
                            **{"polo:epc": reply.epc_hex, "polo:crc_ok": reply.crc_ok})

    def _watch(self) -> None:
        """Poll the board: a reset is restored by the link (configuration, then START); silence is reported."""
        restores = self.link.restore_count
        while not self._stop.wait(self.config.watch_s):
            try:
                with self._lock:
                    if self._stop.is_set():
                        return
                    self.link.status()
            except DeviceError as exc:
                self.health.set("board", f"board not answering on {self.link.port}: {exc}")
                continue
            if self.link.restore_count != restores:
                restores = self.link.restore_count
                self.health.emit("board reset seen: configuration restored and sequence restarted")
            self.health.set("board", None)

    def close(self) -> None:
        """Stop the board's sequencer and the radio, close the link (safe to call twice)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._watchdog.join(timeout=5.0)
        if self.reader is not None:
            self.reader.close()
        self.queue.close()
        close = getattr(self.radio, "close", None)
        if callable(close):
            close()
        with self._lock:
            _stop_and_close(self.link)
        if self.emulator is not None:
            self.emulator.board.close()
            if self.emulator.llrp is not None:
                self.emulator.llrp.close()

    def __enter__(self) -> LiveSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _stop_and_close(link: BoardLink) -> None:
    """Leave the board's sequencer stopped (best effort: a board that is gone has nothing to stop)."""
    try:
        link.stop()
    except DeviceError:
        pass
    finally:
        link.close()


@dataclass(frozen=True)
class EmulatedHandles:
    """The emulated world behind an emulated session (only the emulator's drivers and evaluations use it)."""

    board: Any
    world: Any
    radio: Any
    physics: Any
    llrp: Any = None



class SessionMeter:
    """The calibration's :class:`polo.calibration.meter.Meter` on a live session: the tag is wherever the
    positioner put it; a measurement is the first snapshot of ``packets`` packets that all came after it was
    asked for (the queue's backlog, from before the tag moved, is skipped)."""

    def __init__(self, session: LiveSession, timeout_s: float = 30.0) -> None:
        self.session = session
        self.timeout_s = timeout_s

    def close(self) -> None:
        self.session.close()

    def measure(self, position_m: np.ndarray, packets: int, rng: np.random.Generator) -> Any:
        """The first valid snapshot of ``packets`` packets that all came after the call, on any channel."""
        return self._first_snapshot(None, packets)

    def measure_on(self, channel_hz: float, position_m: np.ndarray, packets: int, rng: np.random.Generator) -> Any:
        """:meth:`measure` on one channel of a hopping reader: snapshots on other channels (farther than the
        calibration's ``CHANNEL_MATCH_HZ``) are skipped, so the wait is up to a hop cycle of the reader."""
        return self._first_snapshot(channel_hz, packets)

    def _first_snapshot(self, channel_hz: float | None, packets: int) -> Any:
        from polo.calibration.meter import Measurement
        from polo.calibration.model import CHANNEL_MATCH_HZ

        s = self.session
        fs = s.radio.sample_rate_hz
        rx = s.receiver
        rx.config = replace(rx.config, packets=packets)
        rx.reset_accumulators()
        status = rx.status
        start_s = status.samples / fs + s.config.queue_s
        seen, bad = status.epc_replies, status.crc_failures

        def too_long() -> bool:
            return status.samples / fs > start_s + self.timeout_s

        def wanted(x: ChannelSnapshot) -> bool:
            if not x.valid or x.time_s < start_s:
                return False
            return channel_hz is None or (x.channel_hz is not None and abs(x.channel_hz - channel_hz)
                                          <= CHANNEL_MATCH_HZ)

        snap = next((x for x in s.snapshots(stop=too_long) if wanted(x)), None)
        if snap is None:
            where = "" if channel_hz is None else f" on {channel_hz / 1e6:.3f} MHz"
            hint = ("" if channel_hz is None else
                    "does the reader hop over that channel (its region and channel list), and ")
            raise DeviceError(f"no snapshot of the tag{where} within {self.timeout_s:g} s: {hint}is it in the "
                              "reader's field (and --epc right)? The journal keeps every placement measured so far")
        replies = status.epc_replies - seen
        return Measurement(snap, (replies - (status.crc_failures - bad)) / replies if replies else None)

def calibration_meter(array: ArrayDefinition, args: Any) -> tuple[SessionMeter, Any, str]:
    """`polo calibrate --live`: a session on the board at ``args.port`` and the USRP of the USRP options; the
    meter, the board's configuration as the calibration records it, and the firmware's definition hash."""
    from polo.calibration.model import SwitchConfiguration, protocol_hash_text
    from polo.cli.usrp_args import usrp_config_from

    if not getattr(args, "port", None):
        raise DeviceError("polo calibrate --live needs the board's serial port: --port /dev/ttyACM0")
    config = SessionConfig(switch=SlotConfig(count=array.count, marker=True),
                           epcs=tuple(e.upper() for e in (args.epc or ())))
    session = LiveSession.hardware(args.port, usrp_config_from(args, array.frequency_hz), array, config,
                                   health=lambda line: print(f"polo: health: {line}", flush=True))
    return (SessionMeter(session), SwitchConfiguration.from_slot_config(session.board_config),
            protocol_hash_text(session.link.info.definition_hash))

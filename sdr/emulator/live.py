"""The emulated world as a live radio: a USRP stream rendered block after block, for `polo run --emulated`.

The same physics, reader and radio models as the one-shot signal chain (`polo.sdr.emulator.signal_chain`),
rendered as an unbounded stream: the board is an :class:`EmulatedBoard` driven on the radio's clock (the
host configures and starts it over its pseudo-terminal, exactly as a LaunchPad, and a reset or a new
configuration takes effect where the radio has got to); the reader inventories whatever object tags are in
the world, scheduled one segment ahead; the robot (the locator's pose) and the tags can move between blocks;
the USRP's carrier offset, phase noise, DC, IQ imbalance, noise and sc16 quantisation go on from block to
block. The stream is paced in real time, or delivered as fast as it is read (``realtime=False``).

The reader's settings (``EmulatedWorld.reader``: RF mode, Select, session) and whether it inventories at all
(``inventorying``: a reader under LLRP control transmits only while a ROSpec runs) are the world's; every tag
keeps its Gen2 flags from segment to segment (``EmulatedWorld.population``), and whoever listens to the
reader's own view (`polo.sdr.emulator.llrp_reader`) gets each segment's schedule with the tags in it.

Only the emulator and the evaluations read :class:`EmulatedWorld`; the receiver sees samples.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from polo.sdr.emulator.board import EmulatedBoard
from polo.sdr.emulator.physics import ArrayPhysics
from polo.sdr.emulator.radio import ImpairedReceiver
from polo.sdr.emulator.reader import BUDGET_TX_POWER_DBM, Population, ReaderConfig, ReaderSchedule, TagSpec, inventory
from polo.sdr.emulator.robot import scene_seen_from
from polo.sdr.emulator.scene import Scene
from polo.sdr.emulator.signal import render
from polo.sdr.emulator.signal_chain import SignalChainConfig
from polo.sdr.sources.base import Chunk


@dataclass
class EmulatedWorld:
    """What stands around the locator: the scene (defined around the robot's start), the object tags (world
    positions), the robot's position and the reader's settings. Changes take effect at the next block; the
    tags and the reader's link settings at the next inventory segment."""

    scene: Scene
    tags: dict[str, TagSpec] = field(default_factory=dict)
    robot_xy_m: tuple[float, float] = (0.0, 0.0)
    reader: ReaderConfig = field(default_factory=ReaderConfig)
    inventorying: bool = True
    version: int = 0
    population: Population = field(default_factory=Population)
    listeners: list[Callable[[float, ReaderSchedule, tuple[TagSpec, ...], ReaderConfig], None]] = field(
        default_factory=list, repr=False)
    moves: list[tuple[float, tuple[float, float]]] = field(default_factory=list)  # (stream time, robot xy)
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def place_tag(self, epc_hex: str, position_m: tuple[float, float, float], blf_error: float = 0.02) -> None:
        with self.lock:
            self.tags[epc_hex] = TagSpec(epc_hex, position_m, blf_error)

    def remove_tag(self, epc_hex: str) -> None:
        with self.lock:
            self.tags.pop(epc_hex, None)

    def move_robot(self, xy_m: tuple[float, float], at_s: float | None = None) -> None:
        """Put the robot at ``xy_m``: from the next block, or from the first block that starts at stream time
        ``at_s`` or later (a change at a stated stream time renders the same stream however far ahead the
        radio runs)."""
        with self.lock:
            if at_s is None:
                self.robot_xy_m = (float(xy_m[0]), float(xy_m[1]))
            else:
                self.moves.append((float(at_s), (float(xy_m[0]), float(xy_m[1]))))

    def configure_reader(self, reader: ReaderConfig | None = None, inventorying: bool | None = None) -> None:
        """New reader settings and / or start (True) or stop (False) its inventory, from the radio's next chunk."""
        with self.lock:
            if reader is not None:
                self.reader = reader
            if inventorying is not None:
                self.inventorying = inventorying
            self.version += 1

    def plan(self, t0_s: float, end_s: float, tags: tuple[TagSpec, ...], powered: np.ndarray,
             rng: np.random.Generator) -> tuple[ReaderSchedule, ReaderConfig, bool]:
        """The reader's rounds over [t0, end) with ``tags`` (robot-relative; ``powered``: whose chip the reader
        powers), their states carried on, and whether the reader transmits at all; the listeners hear the
        schedule (its tag indices refer to the powered tags, in order)."""
        with self.lock:
            reader, on = self.reader, self.inventorying
        for tag, p in zip(tags, powered, strict=True):
            self.population.state(tag.epc_hex).power(bool(p) and on, t0_s)
        live = tuple(t for t, p in zip(tags, powered, strict=True) if p)
        # A reader's Q algorithm (Gen2 Annex D) settles where the rounds have about one slot per answering tag:
        # with Q = 0 two tags would collide in every round.
        answering = sum(all(s.matches(t.epc_bank_bits) for s in reader.selects if s.target == 4) for t in live)
        reader = replace(reader, q=max(reader.q, int(np.ceil(np.log2(max(answering, 1))))))
        stop = None if on else t0_s
        schedule = inventory(reader, live, end_s, rng, start_s=t0_s + reader.round_gap_s, stop_s=stop,
                             population=self.population)
        for listener in list(self.listeners):
            listener(t0_s, schedule, live, reader)
        return schedule, reader, on

    def apply_due(self, time_s: float) -> None:
        """Carry out the moves due by stream time ``time_s`` (the radio calls this at every block)."""
        with self.lock:
            due = [m for m in self.moves if m[0] <= time_s]
            if due:
                self.robot_xy_m = due[-1][1]
                self.moves = [m for m in self.moves if m[0] > time_s]


@dataclass(frozen=True)
class _Segment:
    """Inventory rounds over [start, end) with one set of tags (positions relative to the robot)."""

    end_s: float
    schedule: ReaderSchedule
    tags: tuple[TagSpec, ...]
    reader: ReaderConfig
    on_until_s: float | None  # the reader's carrier goes off here (None: on throughout)
    version: int


class EmulatedRadio:
    """A :class:`polo.sdr.sources.SampleSource` receiving the emulated world through a driven board.

    ``chunk_s``: samples rendered per read (UHD-like chunks; the robot's pose is held over one);
    ``segment_s``: inventory scheduled ahead with a fixed set of tags (rounded to whole chunks; a round that
    would not end before a segment's end waits for the next, as a reader's gap between inventory cycles);
    ``drop_at_s``: inject radio overflows (``drop_samples`` lost before the chunk at each time).
    """

    def __init__(self, physics: ArrayPhysics, world: EmulatedWorld, board: EmulatedBoard, rng: np.random.Generator,
                 config: SignalChainConfig = SignalChainConfig(), *, center_freq_hz: float | None = None,
                 realtime: bool = True, chunk_s: float = 0.02, segment_s: float = 0.2,
                 drop_at_s: tuple[float, ...] = (), drop_samples: int = 20000) -> None:
        from polo.sdr.emulator.measure import ChannelLevelTce

        if not board.driven:
            raise ValueError("the emulated radio drives the board's clock: create it with driven=True")
        self.physics = physics
        self.world = world
        self.board = board
        self.rng = rng
        self.config = config
        self.realtime = realtime
        fs = config.signal.sample_rate_hz
        self._fs = fs
        self._fc = float(physics.array.frequency_hz if center_freq_hz is None else center_freq_hz)
        self._chunk = max(1, int(round(chunk_s * fs)))
        self._segment_chunks = max(1, int(round(segment_s / chunk_s)))
        self.levels = ChannelLevelTce(physics, world.scene, config.measurement)
        imp = config.impairments.with_(noise_dbc=config.noise_dbc() if config.measurement.noise else -300.0)
        self._imp = imp
        self._receiver: ImpairedReceiver | None = None
        self._settled: dict[str, complex] = {}
        self._illumination: tuple[tuple[bytes, Scene], tuple[complex, ...]] | None = None
        self._segment: _Segment | None = None
        self._chunks = 0
        self._next = 0  # next sample index on the radio's clock
        self._pending = np.zeros(0, dtype=np.complex64)
        self._pending_start = 0
        self._drops = sorted(int(round(t * fs)) for t in drop_at_s)
        self._drop_samples = int(drop_samples)
        self._overflow = False
        self._wall0: float | None = None
        self.counters = {"overflow": 0, "dropped_samples": 0, "clipped_samples": 0, "late_s": 0.0}

    @property
    def sample_rate_hz(self) -> float:
        return self._fs

    @property
    def center_freq_hz(self) -> float:
        return self._fc

    @property
    def metadata(self) -> dict[str, Any]:
        return {"source": "emulator", "hw": "POLO emulator (signal level)", "counters": dict(self.counters)}

    @property
    def time_s(self) -> float:
        """Radio time reached (seconds since the stream began)."""
        return self._next / self._fs

    def read(self, n: int) -> Chunk:
        """Up to ``n`` samples (one rendered chunk at most)."""
        if self._pending.size == 0:
            self._pending_start = self._next
            self._pending = self._render_chunk()
        take = self._pending[:n]
        chunk = Chunk(take, self._pending_start, overflow_before=self._overflow)
        self._overflow = False
        self._pending = self._pending[n:]
        self._pending_start += take.size
        return chunk

    def _render_chunk(self) -> np.ndarray:
        while self._drops and self._drops[0] <= self._next:
            self._drops.pop(0)
            lost = self._drop_samples
            self._next_block(lost)  # rendered, never delivered: the world goes on while the host misses it
            self._pending_start = self._next
            self.counters["overflow"] += 1
            self.counters["dropped_samples"] += lost
            self._overflow = True
        x = self._next_block(self._chunk)
        self.counters["clipped_samples"] += int(np.count_nonzero(np.abs(x.view(np.float32)) >= 0.999))
        if self.realtime:
            if self._wall0 is None:
                self._wall0 = time.monotonic() - self._next / self._fs
            wait = self._wall0 + self._next / self._fs - time.monotonic()
            # How far behind real time the rendering is now (0 when it keeps up).
            self.counters["late_s"] = max(0.0, -wait)
            if wait > 0:
                time.sleep(wait)
        return x

    def _next_block(self, n: int) -> np.ndarray:
        cfg = self.config
        t0 = self._next / self._fs
        duration = n / self._fs
        if (self._segment is None or t0 >= self._segment.end_s - 0.5 / self._fs
                or self._segment.version != self.world.version):
            self._segment = self._plan_segment(t0)
        timeline = self.board.advance(duration)
        self.world.apply_due(t0)
        seg = self._segment
        with self.world.lock:
            robot = np.array(self.world.robot_xy_m, dtype=float)
            # The segment's tags answer where they are now, seen from where the robot is now.
            tags = tuple(replace(t, position_m=_relative(self.world.tags.get(t.epc_hex, t).position_m, robot))
                         for t in seg.tags)
        scene = scene_seen_from(self.world.scene, robot)
        pos = np.array([t.position_m for t in tags], dtype=float).reshape(-1, 3)
        key = (pos.tobytes(), scene)
        if self._illumination is None or self._illumination[0] != key:
            # The reader's static field at the tags changes only when something moves: kept between chunks.
            amps = tuple(complex(a) for a in self.levels.illumination(pos, scene)) if tags else ()
            self._illumination = (key, amps)
        amps = self._illumination[1]
        clean = render(self.physics, scene, timeline, seg.reader, seg.schedule, tags, cfg.signal, n_samples=n,
                       tag_amplitudes=amps, reference_tag=self.levels.reference_amplitude, t0_s=t0,
                       reader_on_until_s=seg.on_until_s, settled=self._settled)
        self._settled = clean.settled
        if self._receiver is None:
            self._receiver = ImpairedReceiver(self._imp, self.rng, sample_rate_hz=self._fs,
                                              carrier_power=clean.carrier_power)
        self._next += n
        self._chunks += 1
        return self._receiver.apply(clean.samples)

    def _plan_segment(self, t0: float) -> _Segment:
        """The reader's inventory rounds over the next segment, with the tags the reader powers now; only the
        tags that reply in it are rendered (a silent tag's unmodulated reflection is part of the background)."""
        with self.world.lock:
            robot = np.array(self.world.robot_xy_m, dtype=float)
            tags = tuple(replace(t, position_m=_relative(t.position_m, robot)) for t in self.world.tags.values())
            version = self.world.version
        end = t0 + self._segment_chunks * self._chunk / self._fs
        powered = np.ones(len(tags), dtype=bool)
        if tags and self.config.measurement.drop_unpowered:
            scene = scene_seen_from(self.world.scene, robot)
            chip = self.levels.chip_power_dbm(np.array([t.position_m for t in tags]), scene)
            chip += self.world.reader.tx_power_dbm - BUDGET_TX_POWER_DBM
            powered = chip >= self.config.measurement.tag_sensitivity_dbm
        schedule, reader, on = self.world.plan(t0, end, tags, powered, self.rng)
        live = tuple(t for t, p in zip(tags, powered, strict=True) if p)
        replying = sorted({r.tag for r in schedule.replies})
        index = {old: new for new, old in enumerate(replying)}
        schedule = replace(schedule, replies=tuple(replace(r, tag=index[r.tag]) for r in schedule.replies))
        return _Segment(end, schedule, tuple(live[k] for k in replying), reader, None if on else t0, version)


def _relative(position_m: tuple[float, float, float], robot_xy_m: np.ndarray) -> tuple[float, float, float]:
    """A world position seen from the robot (the array's frame moves with it; translation only)."""
    return (float(position_m[0] - robot_xy_m[0]), float(position_m[1] - robot_xy_m[1]), float(position_m[2]))

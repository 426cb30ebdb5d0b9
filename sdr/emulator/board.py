"""The emulated tag-array board: the firmware's own portable C core behind a pseudo-terminal.

The core (``firmware/core``, the same sources as the MSP430 build) is compiled for the host with
the host HAL (``firmware/host/polo_host.c``) and loaded with ctypes. The host opens :attr:`port`
with pyserial exactly like a LaunchPad's ``/dev/ttyACM0``; a thread feeds the bytes to the core,
runs its slot timer with the wall clock and writes the replies back, paced at 9600 baud. No firmware
logic lives here: Python only converts MCU ticks to seconds and port lines to switch states.

For the signal-level emulator, :meth:`EmulatedBoard.timeline` gives the switch states on the radio's
time axis, from the board's current configuration and mode.
"""

from __future__ import annotations

import ctypes
import math
import os
import pty
import select
import threading
import time
import tty
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from polo.errors import DeviceError
from polo.firmware import build as firmware_build
from polo.link import constants as c
from polo.sdr.emulator.timeline import SwitchTimeline

_TRACE_CHUNK = 1 << 16
_MIN_EDGE_TICKS = c.TICKS_PER_US  # guard and slot are whole microseconds, so edges are >= 1 us apart
_CONFIG_BYTES = 6 + c.MAX_ELEMENTS


@dataclass(frozen=True)
class BoardClock:
    """The MCU clock against the radio clock.

    ``ppm``: frequency error of the calibrated 16 MHz DCO (the MSP430G2553 data sheet allows about
    +-1 % over temperature, so hundreds to thousands of ppm are realistic). ``startup_offset_s``: radio
    time at which the board's frame starts (it powers up and starts independently of the radio).
    """

    ppm: float = 0.0
    startup_offset_s: float = 0.0

    @property
    def mcu_hz(self) -> float:
        return c.MCU_HZ * (1.0 + self.ppm * 1e-6)


@lru_cache(maxsize=1)
def _library() -> ctypes.CDLL:
    path = firmware_build.host_library()
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        raise DeviceError(f"cannot load the emulated board's core {path}: {exc}; delete it to rebuild") from None
    u8p = ctypes.POINTER(ctypes.c_uint8)
    u64p = ctypes.POINTER(ctypes.c_uint64)
    lib.polo_host_size.restype = ctypes.c_size_t
    lib.polo_host_power_on.argtypes = [ctypes.c_void_p]
    lib.polo_host_reset.argtypes = [ctypes.c_void_p]
    lib.polo_host_advance.argtypes = [ctypes.c_void_p, ctypes.c_uint64, ctypes.c_size_t, u64p, u8p, u8p, u8p]
    lib.polo_host_advance.restype = ctypes.c_uint64
    lib.polo_host_rx.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t]
    lib.polo_host_tx.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t]
    lib.polo_host_tx.restype = ctypes.c_size_t
    lib.polo_host_lines.argtypes = [ctypes.c_void_p, u8p, u8p]
    lib.polo_host_now.argtypes = [ctypes.c_void_p]
    lib.polo_host_now.restype = ctypes.c_uint64
    lib.polo_host_mode.argtypes = [ctypes.c_void_p]
    lib.polo_host_mode.restype = ctypes.c_uint8
    lib.polo_host_held_state.argtypes = [ctypes.c_void_p]
    lib.polo_host_held_state.restype = ctypes.c_uint8
    lib.polo_host_copy.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    lib.polo_host_restart_frame.argtypes = [ctypes.c_void_p]
    lib.polo_host_crc16.argtypes = [ctypes.c_char_p, ctypes.c_uint8]
    lib.polo_host_crc16.restype = ctypes.c_uint16
    lib.polo_host_config_bytes.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
    lib.polo_host_config_bytes.restype = ctypes.c_uint8
    return lib


def lines_to_open(p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """Port 1/2 output bytes, shape (K,), -> switch open per element, shape (K, MAX_ELEMENTS), by the pin map."""
    ports = np.stack([np.asarray(p1, dtype=np.uint8), np.asarray(p2, dtype=np.uint8)], axis=-1)
    port_index = np.asarray(c.ELEMENT_PORT) - 1
    bits = np.asarray(c.ELEMENT_BIT, dtype=np.uint8)
    level = (ports[:, port_index] >> bits) & 1
    return level == c.OPEN_LEVEL


class FirmwareCore:
    """One instance of the firmware core in host memory (no port, no thread): the ctypes binding."""

    def __init__(self) -> None:
        self._lib = _library()
        self._mem = ctypes.create_string_buffer(self._lib.polo_host_size())
        self._lib.polo_host_power_on(self._mem)

    def copy(self) -> FirmwareCore:
        clone = FirmwareCore.__new__(FirmwareCore)
        clone._lib = self._lib
        clone._mem = ctypes.create_string_buffer(self._lib.polo_host_size())
        self._lib.polo_host_copy(clone._mem, self._mem)
        return clone

    def reset(self) -> None:
        self._lib.polo_host_reset(self._mem)

    def power_on(self) -> None:
        self._lib.polo_host_power_on(self._mem)

    def feed(self, data: bytes) -> bytes:
        """Bytes received by the UART; returns the reply bytes the firmware transmits."""
        self._lib.polo_host_rx(self._mem, data, len(data))
        out = ctypes.create_string_buffer(256)
        n = self._lib.polo_host_tx(self._mem, out, len(out))
        return out.raw[:n]

    def advance(self, ticks: int) -> int:
        return int(self._lib.polo_host_advance(self._mem, ticks, 0, None, None, None, None))

    def trace(self, ticks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Edges during the next ``ticks``: (tick since now, port 1, port 2, frame position), shape (K,)."""
        times: list[np.ndarray] = []
        p1s: list[np.ndarray] = []
        p2s: list[np.ndarray] = []
        slots: list[np.ndarray] = []
        offset = 0
        # A chunk this long holds at most _TRACE_CHUNK edges, so none is lost.
        chunk_ticks = _TRACE_CHUNK * _MIN_EDGE_TICKS
        while offset < ticks:
            step = min(chunk_ticks, ticks - offset)
            t = np.zeros(_TRACE_CHUNK, dtype=np.uint64)
            p1 = np.zeros(_TRACE_CHUNK, dtype=np.uint8)
            p2 = np.zeros(_TRACE_CHUNK, dtype=np.uint8)
            slot = np.zeros(_TRACE_CHUNK, dtype=np.uint8)
            before = int(self._lib.polo_host_now(self._mem))
            n = int(self._lib.polo_host_advance(self._mem, step, _TRACE_CHUNK, _u64(t), _u8(p1), _u8(p2), _u8(slot)))
            if n > _TRACE_CHUNK:
                raise RuntimeError(f"{n} edges in {step} ticks: faster than the firmware's 1 us limit")
            times.append(t[:n].astype(np.int64) - before + offset)
            p1s.append(p1[:n])
            p2s.append(p2[:n])
            slots.append(slot[:n])
            offset += step
        if not times:
            empty = np.zeros(0, dtype=np.uint8)
            return np.zeros(0, dtype=np.int64), empty, empty, empty
        return np.concatenate(times), np.concatenate(p1s), np.concatenate(p2s), np.concatenate(slots)

    def restart_frame(self) -> None:
        self._lib.polo_host_restart_frame(self._mem)

    def lines(self) -> tuple[int, int]:
        p1, p2 = ctypes.c_uint8(), ctypes.c_uint8()
        self._lib.polo_host_lines(self._mem, ctypes.byref(p1), ctypes.byref(p2))
        return p1.value, p2.value

    @property
    def mode(self) -> c.Mode:
        return c.Mode(self._lib.polo_host_mode(self._mem))

    @property
    def held_state(self) -> int:
        return int(self._lib.polo_host_held_state(self._mem))

    def config_bytes(self) -> bytes:
        out = ctypes.create_string_buffer(_CONFIG_BYTES)
        n = self._lib.polo_host_config_bytes(self._mem, out)
        return out.raw[:n]

    def crc16(self, data: bytes) -> int:
        return int(self._lib.polo_host_crc16(data, len(data)))


def _u64(a: np.ndarray) -> ctypes._Pointer:
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_uint64))


def _u8(a: np.ndarray) -> ctypes._Pointer:
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_uint8))


class EmulatedBoard:
    """The board on a pseudo-terminal: open :attr:`port` with pyserial (or :class:`polo.link.BoardLink`).

    ``pace_baud``: hold each reply back for the time its request and reply take on a 9600 baud UART,
    so round trips look like the LaunchPad's (0 = answer at once). ``driven``: the board's clock is the
    emulated radio's, not the wall clock: it runs only when :meth:`advance` is called (a live emulated
    session, where the radio may run faster or slower than real time), and a command takes effect at the
    radio time the board has reached.
    """

    def __init__(self, clock: BoardClock | None = None, *, pace_baud: int = c.BAUD, driven: bool = False) -> None:
        self.clock = clock or BoardClock()
        self.pace_baud = pace_baud
        self._core = FirmwareCore()
        self._lock = threading.Lock()
        self._master, self._slave = pty.openpty()
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self._running = True
        self._tick_debt = 0.0
        self._last_s = time.monotonic()
        self.driven = driven
        self._radio_s = 0.0  # driven: the radio time the core has reached
        self._slot = 0
        self._thread = threading.Thread(target=self._serve, name="polo-emulated-board", daemon=True)
        self._thread.start()

    def __enter__(self) -> EmulatedBoard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if not self._running:
            return
        self._running = False
        os.write(self._wake_w, b"x")
        self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            os.close(fd)

    def reset(self) -> None:
        """Press the reset button: RAM and timer clear, the defaults in information memory stay."""
        with self._lock:
            self._core.reset()

    def power_cycle(self) -> None:
        """Unplug and replug a board whose information memory was never written."""
        with self._lock:
            self._core.power_on()

    @property
    def mode(self) -> c.Mode:
        with self._lock:
            return self._core.mode

    def open_elements(self) -> np.ndarray:
        """Which elements' switches are open right now, shape (MAX_ELEMENTS,)."""
        with self._lock:
            p1, p2 = self._core.lines()
        return lines_to_open(np.array([p1]), np.array([p2]))[0]

    def timeline(self, duration_s: float, start_s: float = 0.0) -> SwitchTimeline:
        """Switch states for radio times [start_s, start_s + duration_s), from the current configuration.

        Running: the frame (re)starts at ``clock.startup_offset_s`` and the slot edges follow on the
        MCU clock (``clock.ppm``); before that no element is open. Holding or stopped: one state.
        ``open`` has one column per configured element (the array's N).
        """
        if duration_s <= 0:
            raise DeviceError(f"timeline duration {duration_s} s must be positive")
        with self._lock:
            core = self._core.copy()
        count = core.config_bytes()[5]
        end_s = start_s + duration_s
        if core.mode != c.Mode.RUNNING:
            line1, line2 = core.lines()
            return SwitchTimeline(
                change_times_s=np.array([start_s]),
                open=lines_to_open(np.array([line1]), np.array([line2]))[:, :count],
                slot_index=np.array([core.held_state if core.mode == c.Mode.HOLDING else 0]),
            )
        core.restart_frame()
        f = self.clock.mcu_hz
        ticks = max(0, math.ceil((end_s - self.clock.startup_offset_s) * f)) + c.TICKS_PER_US * 8
        t, p1, p2, slot = core.trace(ticks)
        times_s = self.clock.startup_offset_s + (t - (t[0] if len(t) else 0)) / f
        opened = lines_to_open(p1, p2)[:, :count]
        keep = (times_s > start_s) & (times_s < end_s)
        before = np.flatnonzero(times_s <= start_s)
        if len(before):
            first_open, first_slot = opened[before[-1]][None, :], slot[before[-1]][None]
        else:
            first_open, first_slot = np.zeros((1, count), dtype=bool), np.zeros(1, dtype=np.uint8)
        return SwitchTimeline(
            change_times_s=np.concatenate([[start_s], times_s[keep]]),
            open=np.concatenate([first_open, opened[keep]]),
            slot_index=np.concatenate([first_slot, slot[keep]]).astype(np.int64),
        )

    def advance(self, duration_s: float) -> SwitchTimeline:
        """Driven board: run the firmware core over the next ``duration_s`` of radio time; the switch states over
        that time (on the radio's time axis, ``open`` with one column per configured element)."""
        if not self.driven:
            raise DeviceError("advance() drives a board created with driven=True")
        with self._lock:
            start = self._radio_s
            count = self._core.config_bytes()[5]
            line1, line2 = self._core.lines()
            self._tick_debt += duration_s * self.clock.mcu_hz
            ticks = int(self._tick_debt)
            self._tick_debt -= ticks
            t, p1, p2, slot = self._core.trace(ticks)
            self._radio_s = start + duration_s
            first_slot = self._slot
            if slot.size:
                self._slot = int(slot[-1])
        times = start + t / self.clock.mcu_hz
        opened = lines_to_open(p1, p2)[:, :count]
        later = times > start
        head_open = lines_to_open(np.array([line1]), np.array([line2]))[:, :count]
        head_slot = np.array([first_slot])
        if np.any(~later):
            # Edges at the very start replace the state held before it.
            last = int(np.flatnonzero(~later)[-1])
            head_open, head_slot = opened[last : last + 1], slot[last : last + 1].astype(np.int64)
        return SwitchTimeline(
            change_times_s=np.concatenate([[start], times[later]]),
            open=np.concatenate([head_open, opened[later]]),
            slot_index=np.concatenate([head_slot, slot[later]]).astype(np.int64),
        )

    def _advance_to_now(self) -> None:
        now = time.monotonic()
        self._tick_debt += (now - self._last_s) * self.clock.mcu_hz
        self._last_s = now
        whole = int(self._tick_debt)
        self._tick_debt -= whole
        self._core.advance(whole)

    def _serve(self) -> None:
        while self._running:
            readable, _, _ = select.select([self._master, self._wake_r], [], [], 0.02)
            if not self.driven:
                with self._lock:
                    self._advance_to_now()
            if self._master not in readable:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                continue
            with self._lock:
                reply = self._core.feed(data)
            if reply:
                if self.pace_baud:
                    time.sleep((len(data) + len(reply)) * 10.0 / self.pace_baud)
                os.write(self._master, reply)

"""Reader-to-tag PIE signalling (Gen2 section 6.3.1.2.3-6.3.1.2.8): encoder and decoder of the envelope.

Every PIE symbol is a high part followed by a low pulse of width PW; data-0 lasts Tari, data-1 lasts
RTcal - Tari. A frame starts with a delimiter (12.5 us low), data-0 and RTcal; a Query adds TRcal
(the preamble), every other command uses the frame-sync without it. The envelope is the reader's
amplitude: 1 = full CW, 1 - depth during low pulses. Symbol lengths are measured between rising edges,
so the decoder does not depend on PW, and a bit is 1 when its symbol is longer than RTcal / 2 (the
tag's own pivot, Gen2 6.3.1.2.3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from polo.errors import PoloError
from polo.sdr.gen2.commands import Command, Query, Select, command_name, parse_command
from polo.sdr.gen2.timing import DELIMITER_S, blf_hz


class PieError(PoloError):
    """PIE timing parameters outside the Gen2 ranges."""


@dataclass(frozen=True)
class PieTiming:
    """Reader timing: Tari 6.25-25 us, RTcal 2.5-3 Tari, TRcal 1.1-3 RTcal (None: frame-sync)."""

    tari_s: float = 12.5e-6
    rtcal_s: float = 2.75 * 12.5e-6
    trcal_s: float | None = None
    pw_s: float | None = None
    delimiter_s: float = DELIMITER_S

    def __post_init__(self) -> None:
        if not 6.0e-6 <= self.tari_s <= 26.0e-6:
            raise PieError(f"tari_s={self.tari_s:g} is outside Gen2's 6.25-25 us")
        if not 2.45 <= self.rtcal_s / self.tari_s <= 3.05:
            raise PieError(f"rtcal_s={self.rtcal_s:g} must be 2.5-3 Tari")
        if self.trcal_s is not None and not 1.05 <= self.trcal_s / self.rtcal_s <= 3.05:
            raise PieError(f"trcal_s={self.trcal_s:g} must be 1.1-3 RTcal")
        if not 0.0 < self.pulse_width_s <= 0.53 * self.tari_s:
            raise PieError(f"pw_s={self.pulse_width_s:g} must be at most 0.525 Tari")

    @property
    def pulse_width_s(self) -> float:
        """PW: defaults to Tari / 2, inside Gen2's max(0.265 Tari, 2 us) .. 0.525 Tari."""
        return self.pw_s if self.pw_s is not None else 0.5 * self.tari_s

    @property
    def data1_s(self) -> float:
        return self.rtcal_s - self.tari_s


def pie_segments(bits: np.ndarray, timing: PieTiming) -> tuple[np.ndarray, np.ndarray]:
    """(durations_s, low) of the frame's constant pieces: delimiter, data-0, RTcal, [TRcal], bits."""
    bits = np.asarray(bits, dtype=np.uint8).ravel()
    lead = [timing.tari_s, timing.rtcal_s] + ([timing.trcal_s] if timing.trcal_s is not None else [])
    symbols = np.concatenate([np.array(lead), np.where(bits == 1, timing.data1_s, timing.tari_s)])
    pw = timing.pulse_width_s
    durations = np.empty(1 + 2 * symbols.size)
    durations[0] = timing.delimiter_s
    durations[1::2] = symbols - pw
    durations[2::2] = pw
    low = np.zeros(durations.size, dtype=bool)
    low[0] = True
    low[2::2] = True
    return durations, low


def pie_envelope(
    bits: np.ndarray,
    *,
    tari_s: float,
    rtcal_s: float,
    trcal_s: float | None,
    sample_rate_hz: float,
    depth: float = 0.9,
    pw_s: float | None = None,
    time_offset_s: float = 0.0,
) -> np.ndarray:
    """Reader amplitude envelope of one command, sampled at ``sample_rate_hz``.

    Sample k is at time k / fs - ``time_offset_s`` after the delimiter's falling edge; the array ends at the
    last rising edge (the reader's CW follows). Pass ``trcal_s`` for a Query (preamble), None otherwise.
    """
    if not 0.0 < depth <= 1.0:
        raise PieError(f"depth={depth} must be in (0, 1] (Gen2 asks 0.8-1)")
    timing = PieTiming(tari_s=tari_s, rtcal_s=rtcal_s, trcal_s=trcal_s, pw_s=pw_s)
    durations, low = pie_segments(bits, timing)
    edges_s = np.concatenate([[0.0], np.cumsum(durations)])
    n = int(np.ceil((edges_s[-1] + time_offset_s) * sample_rate_hz - 1e-9))
    t = np.arange(n) / sample_rate_hz - time_offset_s
    piece = np.clip(np.searchsorted(edges_s, t, side="right") - 1, 0, low.size - 1)
    return np.where(low[piece] & (t >= 0.0), 1.0 - depth, 1.0)


def command_envelope(
    cmd: Command, *, timing: PieTiming, sample_rate_hz: float, depth: float = 0.9
) -> np.ndarray:
    """Envelope of a command; a Query gets the preamble (``timing.trcal_s`` is required for it)."""
    trcal = timing.trcal_s if isinstance(cmd, Query) else None
    if isinstance(cmd, Query) and trcal is None:
        raise PieError("a Query needs trcal_s (it sets the tags' BLF = DR / TRcal)")
    return pie_envelope(
        cmd.to_bits(),
        tari_s=timing.tari_s,
        rtcal_s=timing.rtcal_s,
        trcal_s=trcal,
        sample_rate_hz=sample_rate_hz,
        depth=depth,
        pw_s=timing.pw_s,
    )


@dataclass(frozen=True)
class ReaderFrame:
    """One decoded reader command. Samples are of the envelope given to :func:`decode_commands`.

    ``start_sample`` is the delimiter's falling edge, ``end_sample`` the last rising edge (T1 counts from it).
    ``name`` is the command's name, or "unknown" when the bits match none (then ``command`` is None).
    """

    start_sample: float
    end_sample: float
    bits: np.ndarray
    tari_s: float
    rtcal_s: float
    trcal_s: float | None
    name: str
    command: Command | None
    crc_ok: bool | None

    @property
    def blf_hz(self) -> float | None:
        """The BLF a Query sets (DR / TRcal), None for other commands."""
        if isinstance(self.command, Query) and self.trcal_s is not None:
            return blf_hz(self.command.dr, self.trcal_s)
        return None


def _crossings(below: np.ndarray, env: np.ndarray, threshold: float, going_low: bool) -> np.ndarray:
    step = np.diff(below.astype(np.int8))
    idx = np.flatnonzero(step == (1 if going_low else -1)) + 1
    before, after = env[idx - 1], env[idx]
    frac = (before - threshold) / np.where(before != after, before - after, 1.0)
    return idx - 1 + np.clip(frac, 0.0, 1.0)


def decode_commands(envelope: np.ndarray, *, sample_rate_hz: float) -> list[ReaderFrame]:
    """Reader commands in a real amplitude envelope (for example |IQ| of a capture), in time order.

    Levels come from the envelope itself (CW = 90th percentile, low = 0.5th percentile), so the scale is
    arbitrary; edges are located to a fraction of a sample by linear interpolation at mid level.

    Parameters
    ----------
    envelope : ndarray, float, shape (n,)
        The carrier's amplitude at ``sample_rate_hz`` (any scale).
    sample_rate_hz : float
        The envelope's rate, in Hz.

    Returns
    -------
    list of ReaderFrame
        The commands found (times in seconds from the envelope's first sample), in time order.
    """
    env = np.asarray(envelope, dtype=np.float64).ravel()
    if env.size < 3:
        return []
    high, low_level = np.percentile(env, [90.0, 0.5])
    if high <= 0.0 or (high - low_level) < 0.3 * high:
        return []
    threshold = 0.5 * (high + low_level)
    below = env < threshold
    falls = _crossings(below, env, threshold, going_low=True)
    rises = _crossings(below, env, threshold, going_low=False)
    if falls.size == 0:
        return []
    # Pair every falling edge with the first rising edge after it.
    pair = np.searchsorted(rises, falls)
    keep = pair < rises.size
    falls, rises = falls[keep], rises[pair[keep]]
    return _parse_pulses(falls / sample_rate_hz, rises / sample_rate_hz, sample_rate_hz)


def _parse_pulses(falls_s: np.ndarray, rises_s: np.ndarray, fs: float) -> list[ReaderFrame]:
    frames: list[ReaderFrame] = []
    low_s = rises_s - falls_s
    n = falls_s.size
    i = 0
    # One iteration per low pulse (tens per command), not per sample.
    while i + 2 < n:
        if not 0.5 * DELIMITER_S <= low_s[i] <= 2.0 * DELIMITER_S:
            i += 1
            continue
        tari = rises_s[i + 1] - rises_s[i]
        rtcal = rises_s[i + 2] - rises_s[i + 1]
        if not (5.0e-6 <= tari <= 30.0e-6 and 2.2 <= rtcal / tari <= 3.3):
            i += 1
            continue
        j = i + 2
        trcal: float | None = None
        if j + 1 < n:
            nxt = rises_s[j + 1] - rises_s[j]
            if 1.05 * rtcal < nxt <= 3.3 * rtcal:
                trcal = nxt
                j += 1
        symbols = np.diff(rises_s[j:])
        lows = low_s[j + 1 :]
        ok = (symbols <= 0.9 * rtcal) & (lows <= 0.7 * tari)
        count = int(np.argmin(ok)) if not ok.all() else ok.size
        bits = (symbols[:count] > 0.5 * rtcal).astype(np.uint8)
        last = j + count
        parsed = parse_command(bits)
        cmd, crc_ok = parsed if parsed is not None else (None, None)
        if isinstance(cmd, Query) != (trcal is not None):
            cmd, crc_ok = None, None
        frames.append(
            ReaderFrame(
                start_sample=float(falls_s[i] * fs),
                end_sample=float(rises_s[last] * fs),
                bits=bits,
                tari_s=float(tari),
                rtcal_s=float(rtcal),
                trcal_s=None if trcal is None else float(trcal),
                name=command_name(cmd) if cmd is not None else "unknown",
                command=cmd,
                crc_ok=None if cmd is None or not isinstance(cmd, Query | Select) else bool(crc_ok),
            )
        )
        i = last + 1
    return frames

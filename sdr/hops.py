"""Frequency hops of the reader's carrier within a block: where the carrier is off, and which channel is which.

A hopping reader mutes its transmitter while its synthesiser relocks onto the next channel (tens to hundreds
of us; Gen2 bounds the RF envelope's fall and rise, and no reader transmits while its PLL is out of lock), so a
hop shows in the capture as the reader's carrier, the strongest thing in the band by tens of dB, falling to the
receiver's floor and coming back. Its commands' PIE low pulses also drop the envelope, but for at most half a
Tari plus the delimiter (< 20 us), so an off-run is taken as a hop gap only when it lasts ``min_gap_s``.

:func:`carrier_segments` finds the runs with the carrier on, from the mean power over short windows, then
places each edge to the sample where the envelope crosses half the carrier's amplitude (the middle of the
reader's ramp). Each run is then one channel for the receiver: its own carrier estimate, its own channel
frequency. :func:`other_carrier` looks for a second reader's carrier in a run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft

from polo.sdr.gen2.regions import ChannelPlan

OFF_DB = 13.0        # below the carrier's level: off (a 90 % ASK low pulse is 20 dB down, a switching step < 1)
WINDOW_S = 2e-6      # power windows of the coarse search
MIN_GAP_S = 40e-6    # an off-run this long is a hop gap, not a PIE low pulse (< 20 us)
MIN_SEGMENT_S = 1e-3  # a carrier-on run shorter than this holds no inventory exchange: left out
OTHER_READER_DBC = -30.0  # a line this close to the carrier, away from it, is another reader's carrier


@dataclass(frozen=True)
class CarrierSegment:
    """Samples [start, end) of a block with the carrier on; ``cut_before`` / ``cut_after``: the run begins /
    ends at a carrier-off gap inside the block (not at the block's own edge)."""

    start: int
    end: int
    cut_before: bool
    cut_after: bool


def carrier_segments(x: np.ndarray, sample_rate_hz: float, on_level: float | None = None, *,
                     min_gap_s: float = MIN_GAP_S, window_s: float = WINDOW_S,
                     min_segment_s: float = MIN_SEGMENT_S) -> tuple[list[CarrierSegment], float]:
    """The carrier-on runs of ``x`` and the carrier's power level (``on_level``: the level known from earlier
    blocks; the larger of it and this block's is used, so a block the reader spends mostly off is read right)."""
    w = max(1, int(round(window_s * sample_rate_hz)))
    n = x.size // w
    if n < 4:
        return ([CarrierSegment(0, x.size, False, False)] if x.size else []), on_level or 0.0
    # I and Q side by side: one contiguous pass for the windows' power.
    v = np.ascontiguousarray(x[: n * w], dtype=np.complex64).view(np.float32).reshape(n, 2 * w)
    p = np.einsum("ij,ij->i", v, v)
    p /= w
    sample = p[:: max(1, n // 8192)]
    level = max(float(np.partition(sample, int(0.99 * (sample.size - 1)))[int(0.99 * (sample.size - 1))]),
                on_level or 0.0)
    on = p > level * 10 ** (-OFF_DB / 10)
    # Runs of off windows long enough to be gaps (a PIE low pulse is shorter).
    edges = np.flatnonzero(np.diff(np.concatenate([[1], on.astype(np.int8), [1]])))
    offs, off_ends = edges[::2], edges[1::2]
    long_gap = (off_ends - offs) * w >= min_gap_s * sample_rate_hz
    offs, off_ends = offs[long_gap], off_ends[long_gap]
    segs: list[CarrierSegment] = []
    starts = np.concatenate([[0], off_ends])
    ends = np.concatenate([offs, [n]])
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        cut_before, cut_after = a > 0, b < n
        if b <= a:
            continue
        # Each channel's own level (the DDC's roll-off lowers an edge channel's), where an edge is placed.
        amp = float(np.sqrt(np.median(p[a:b:max(1, (b - a) // 4096)]))) if cut_before or cut_after else 0.0
        i0 = _edge(x, a * w, w, amp, rising=True) if cut_before else 0
        i1 = _edge(x, b * w, w, amp, rising=False) if cut_after else x.size
        if i1 - i0 >= min_segment_s * sample_rate_hz:
            segs.append(CarrierSegment(i0, i1, cut_before, cut_after))
    return segs, level


def _edge(x: np.ndarray, at: int, w: int, amp: float, *, rising: bool) -> int:
    """The sample where the envelope crosses half the carrier's amplitude near window boundary ``at``: the
    first sample above it after a gap (rising), one past the last above it before a gap (falling)."""
    k = max(1, w // 8)
    a, b = max(at - 2 * w, 0), min(at + 2 * w, x.size)
    lo = max(a - k // 2, 0)
    smooth = np.convolve(np.abs(x[lo : b + k]), np.ones(k) / k, mode="valid")[a - lo : a - lo + b - a]
    below = np.flatnonzero(smooth <= 0.5 * amp)
    if rising:
        return a + (int(below[-1]) + 1 if below.size else 0)
    return a + (int(below[0]) if below.size else b - a)


def other_carrier(x: np.ndarray, sample_rate_hz: float, carrier_hz: float, exclude_hz: float,
                  n_fft: int = 8192) -> tuple[float, float] | None:
    """(frequency, level in dBc) of the strongest line in ``x`` besides the followed carrier at ``carrier_hz``
    (its modulation within ``exclude_hz``), the receiver's DC and the carrier's IQ image, when it is within
    ``OTHER_READER_DBC`` of the carrier: another reader's carrier."""
    if x.size < 4 * n_fft:
        return None
    seg = np.stack([x[i * (x.size // 4) : i * (x.size // 4) + n_fft] for i in range(4)])
    mag2 = np.mean(np.abs(sfft.fft(seg * np.hanning(n_fft).astype(np.float32), axis=1)) ** 2, axis=0)
    f = sfft.fftfreq(n_fft, 1 / sample_rate_hz)
    bin_hz = sample_rate_hz / n_fft
    # Distances on the circle of the sampled band: a carrier near its edge has its modulation on both sides.
    def apart(g: float) -> np.ndarray:
        return np.abs((f - g + sample_rate_hz / 2) % sample_rate_hz - sample_rate_hz / 2)

    keep = (apart(carrier_hz) > exclude_hz) & (apart(0.0) > 4 * bin_hz) & (apart(-carrier_hz) > 4 * bin_hz)
    main = float(np.max(mag2[apart(carrier_hz) <= 2 * bin_hz]))
    if not keep.any() or main <= 0:
        return None
    k = int(np.flatnonzero(keep)[np.argmax(mag2[keep])])
    dbc = float(10 * np.log10(mag2[k] / main))
    return (float(f[k]), dbc) if dbc >= OTHER_READER_DBC else None


def channel_centre(plan: ChannelPlan | None, freq_hz: float) -> float:
    """The plan's channel centre nearest ``freq_hz`` (within half a spacing), else ``freq_hz`` itself."""
    k = None if plan is None else plan.channel_of(freq_hz)
    return freq_hz if k is None or plan is None else float(plan.centres_hz[k])


def grid_residual_hz(plan: ChannelPlan, freq_hz: float) -> float:
    """How far ``freq_hz`` is from the plan's nearest channel centre (signed)."""
    k = np.clip(np.round((freq_hz - plan.first_hz) / plan.spacing_hz), 0, plan.count - 1)
    return float(freq_hz - (plan.first_hz + k * plan.spacing_hz))


# The share of the unblanked samples the noise floor is read from: a reader inventorying through its hops leaves
# only its T1, T2 and round gaps quiet, under a tenth of the time for Miller-4 at 250 kHz (T1 and T2 of 10 Tpri
# around 2.2 ms EPC replies), and over 2 % of it.
FLOOR_QUANTILE = 0.02


def cut_reply(x: np.ndarray, blank: np.ndarray, window: int, guard: int) -> bool:
    """Whether a tag was replying when the carrier fell at the end of ``x`` (the decoder's input: the carrier
    model removed, the reader's commands and the fall itself blanked): the mean power of the ``window``
    unblanked samples before the last ``guard`` ones (the fall's own residue) is that of the replies in ``x``
    (a quarter of the 90th percentile of the unblanked samples' power, which replies fill), and replies stand
    10 dB clear of the noise at all. The noise's mean power comes from the ``FLOOR_QUANTILE`` quantile of the
    power, which the quiet samples hold (complex Gaussian noise of mean power s has the quantile -s ln(1 - q)),
    so a reader that leaves little time quiet does not lift it. The decoder reports only whole replies; this is
    how one cut by a hop is still counted."""
    free = np.flatnonzero(~blank)
    if free.size < 4 * (window + guard):
        return False
    p = np.abs(x[free]) ** 2
    low, replies = np.percentile(p, [100 * FLOOR_QUANTILE, 90])
    noise = low / -np.log1p(-FLOOR_QUANTILE)
    tail = float(np.mean(p[-window - guard : -guard or None]))
    return bool(replies > 10 * noise and tail > 0.25 * replies)

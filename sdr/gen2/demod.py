"""The second, independent tag-reply demodulator: zero crossings (the first is :mod:`.batch`).

Clock from the zero crossings (self-clocking run lengths, least-squares line through the crossing
times against their chip index), chips sampled over their central half as hard signs, preamble by
hard-chip correlation, bits by the codes' symbol rule. It shares nothing with the matched-filter
decoder but the chip bookkeeping, so their agreement checks real captures where no CRC exists (RN16).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from polo.sdr.gen2.chips import half_symbol_sums, moving_sum
from polo.sdr.gen2.tag_encoding import ReplyFormat, preamble_chips
from polo.sdr.gen2.trellis import hard_bits


@dataclass(frozen=True)
class Demodulated:
    """One demodulated reply. Times are in samples of the window given to the demodulator.

    ``start`` is the reply's first chip edge (pilot or preamble), ``chip_samples`` the measured chip
    length (BLF = fs / (2 chip_samples)), ``quality`` the normalised preamble correlation (0..1),
    ``polarity`` the sign of the signal relative to :func:`reply_chips`.
    """

    bits: np.ndarray
    start: float
    chip_samples: float
    quality: float
    polarity: float

    def blf_hz(self, sample_rate_hz: float) -> float:
        return sample_rate_hz / (2.0 * self.chip_samples)


def _best_preamble(
    chips: np.ndarray, soft: np.ndarray, pre: np.ndarray, limit: int, accept: float
) -> tuple[int, float, float]:
    """(chip offset, normalised correlation, signed correlation) of the preamble in hard ``chips``.

    The first offset whose correlation reaches ``accept`` and whose ``soft`` chip values carry at least
    0.35 of the window's high (90th percentile) energy (the preamble lies inside the reply, though a real
    tag's pilot may start weaker) wins (refined to its local peak), so a window holding two
    replies decodes the earlier one and noise before the reply cannot match a short (FM0) preamble.
    """
    n = pre.size
    if chips.size < n:
        return -1, 0.0, 0.0
    corr = np.correlate(chips, pre.astype(np.float64), mode="valid")
    norm = np.abs(corr) / n
    strength = moving_sum(soft * soft, n)[n - 1 :]
    norm = norm[: max(min(limit, norm.size), 1)]
    strength = strength[: norm.size]
    hits = np.flatnonzero((norm >= accept) & (strength >= 0.35 * np.percentile(strength, 90)))
    if hits.size:
        lo = int(hits[0])
        k = lo + int(np.argmax(norm[lo : lo + max(n // 4, 1)]))
    else:
        k = int(np.argmax(norm))
    return k, float(norm[k]), float(corr[k])


def demodulate_zc(
    r: np.ndarray,
    *,
    fmt: ReplyFormat,
    sample_rate_hz: float,
    n_bits: int,
    blf_tolerance: float = 0.12,
    preamble_before: int | None = None,
    accept: float = 0.6,
) -> Demodulated | None:
    """Zero-crossing demodulator (see module doc).

    Parameters
    ----------
    r : ndarray, float, shape (n,)
        The window projected on the modulation's axis (:func:`polo.sdr.gen2.chips.project_real`).
    fmt : ReplyFormat
        The tags' encoding, BLF and pilot.
    sample_rate_hz : float
        The window's rate, in Hz.
    n_bits : int
        Data bits the reply carries (16 for an RN16; PC + EPC + CRC-16 for an EPC reply).
    blf_tolerance : float
        Relative BLF error searched for the clock.
    preamble_before : int, optional
        The preamble must start before this sample (the window may hold a second reply).
    accept : float
        Normalised hard-chip preamble correlation (0-1) a reply must reach.

    Returns
    -------
    Demodulated or None
        The reply (times in samples of ``r``), None when the window holds no complete reply.
    """
    nominal = sample_rate_hz / (2.0 * fmt.blf_hz)
    width = max(int(round(0.8 * nominal)), 1)
    # Moving average over most of a chip (the chip's matched filter) before looking for sign changes;
    # a boxcar keeps the crossings of a +/-1 chip train at the chip edges, delayed by half its width.
    smooth = moving_sum(r, width) / width
    delay = 0.5 * (width - 1)
    s = np.signbit(smooth)
    idx = np.flatnonzero(s[1:] != s[:-1])
    if idx.size < 8:
        return None
    frac = smooth[idx] / (smooth[idx] - smooth[idx + 1])
    t = idx + frac - delay
    # Keep crossings inside the reply: the signal around them must be strong, not noise near zero.
    size = max(int(round(nominal)), 1)
    padded = np.pad(np.abs(smooth), (size // 2, size - 1 - size // 2), mode="edge")
    envelope = np.lib.stride_tricks.sliding_window_view(padded, size).max(axis=1)
    t = t[envelope[idx] > 0.4 * np.percentile(np.abs(smooth), 90)]
    if t.size < 8:
        return None
    gaps = np.diff(t)
    near_one = gaps[(gaps > (1 - blf_tolerance) * nominal) & (gaps < (1 + blf_tolerance) * nominal)]
    if near_one.size < 4:
        return None
    period = float(np.median(near_one))
    # Drop glitches (runs much shorter than a chip), count chips per run, then fit a line through the
    # crossing times against their chip index, re-indexing against the line each pass.
    t = t[np.concatenate([[True], gaps > 0.4 * period])]
    k = np.concatenate([[0.0], np.cumsum(np.maximum(np.rint(np.diff(t) / period), 1))])
    intercept = float(t[0])
    for _ in range(3):
        slope, intercept = np.polyfit(k, t, 1)
        k = np.rint((t - intercept) / slope)
        good = np.abs(t - (intercept + slope * k)) < 0.3 * slope
        if good.sum() < 4:
            return None
        k, t = k[good], t[good]
        period = float(slope)
    slope, intercept = np.polyfit(k, t, 1)
    period = float(slope)
    first = float(intercept) % period
    count = int((r.size - first) // period) - 1
    # Hard chip = sign of the chip's central half (away from edges the clock may misplace slightly).
    centre = first + (np.arange(count) + 0.5) * period
    cs = np.concatenate([[0.0], np.cumsum(r, dtype=np.float64)])
    grid = np.arange(cs.size) - 0.5
    central = np.interp(centre + 0.25 * period, grid, cs) - np.interp(centre - 0.25 * period, grid, cs)
    hard = np.where(central >= 0, 1.0, -1.0)
    pre = preamble_chips(m=fmt.m, trext=fmt.trext)
    limit = count if preamble_before is None else int((preamble_before - first) // period) + 1
    k0, quality, signed = _best_preamble(hard, central, pre, limit, accept)
    n_total = pre.size + (n_bits + 1) * 2 * fmt.m
    if k0 < 0 or k0 + n_total > count:
        return None
    polarity = 1.0 if signed >= 0 else -1.0
    data = polarity * hard[k0 + pre.size : k0 + n_total]
    bits = hard_bits(half_symbol_sums(data, fmt.m), fmt.m)
    start = first + k0 * period
    return Demodulated(bits[:n_bits], start, period, quality, polarity)

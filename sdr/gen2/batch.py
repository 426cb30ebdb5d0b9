"""The matched-filter tag-reply demodulator, run on many reply windows at once (the receiver's hot path).

Per window: a high-pass and the projection on the modulation's axis; the clock (chip length and phase)
from the spectral line of the squared derivative at the chip rate; chip integrals (the chip matched
filter) correlated with the pilot + preamble to find the reply and its polarity; the kind (RN16 or EPC,
from a quiet T2 after 17 symbols) and the EPC length from the PC; start and chip length refined over
the whole reply by an early-late gate at every decided edge; bits by Viterbi (maximum-likelihood
sequence). Every step is one numpy operation over all windows of a chunk, so the Python overhead is
paid per chunk, not per reply. Windows are first block-averaged to about 4 samples per chip.

Time convention as in :mod:`polo.sdr.gen2.chips`: sample n stands for [n - 0.5, n + 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft

from polo.sdr.gen2.chips import block_any, block_mean, fast_len
from polo.sdr.gen2.crc import crc16_ok
from polo.sdr.gen2.tag_encoding import ReplyFormat, preamble_chips, reply_chips_rows
from polo.sdr.gen2.trellis import initial_state, viterbi_rows

RN16_BITS = 16
PC_LENGTH_BITS = 5


@dataclass(frozen=True)
class WindowDecode:
    """One reply decoded in a window. Times are in samples of the window (at its own rate).

    ``amplitude`` is the complex modulation constant of the raw window (samples ~ DC + amplitude x
    waveform), by least squares against the decoded waveform (NaN when not asked for); ``noise`` the
    noise power per sample.
    """

    kind: str
    bits: np.ndarray
    start: float
    chip_samples: float
    quality: float
    amplitude: complex
    noise: float


class _Rows:
    """Running integrals of the rows of a (B, L) real array, evaluated at fractional times per row."""

    def __init__(self, r: np.ndarray) -> None:
        b, n = r.shape
        self.stride = n + 2
        cs = np.zeros((b, n + 2))
        np.cumsum(r, axis=1, out=cs[:, 1 : n + 1])
        cs[:, n + 1] = cs[:, n]
        # Row b's integral at time t (samples) is cs[b, t + 0.5], linear in between: on a uniform grid the
        # interpolation is a gather, no search.
        self.fp = cs.ravel()
        self.fp_next = self.fp[1:]
        self.n = n

    def at(self, rows: np.ndarray, t: np.ndarray) -> np.ndarray:
        shape = (-1,) + (1,) * (t.ndim - 1)
        u = np.clip(t, -0.5, self.n + 0.5)
        u += 0.5
        i = u.astype(np.int64)
        np.minimum(i, self.n, out=i)
        u -= i
        i += (rows * self.stride).reshape(shape)
        lo = self.fp.take(i)
        out = self.fp_next.take(i)
        out -= lo
        out *= u
        out += lo
        return out

    def chips(self, rows: np.ndarray, start: np.ndarray, period: np.ndarray, count: int) -> np.ndarray:
        """Chip integrals (G, ..., count) for rows (G,), start and period broadcasting to (G, ...)."""
        bounds = start[..., None] + period[..., None] * np.arange(count + 1)
        return np.diff(self.at(rows, bounds), axis=-1)


def _highpass_rows(x: np.ndarray, width: int) -> np.ndarray:
    """Each row minus its centred moving mean over ``width`` samples (zeros beyond the row's ends)."""
    width = max(int(width), 1)
    b, n = x.shape
    if n <= width:
        return x - x.mean(axis=1, keepdims=True)
    pad = width // 2
    c = np.zeros((b, n + 1), dtype=x.dtype)
    np.cumsum(x, axis=1, out=c[:, 1:])
    # Sum over [j - pad, j - pad + width) clipped to the row: the interior by slices, then both ends.
    total = np.empty_like(x)
    total[:, pad : n - width + pad + 1] = c[:, width:] - c[:, : n + 1 - width]
    total[:, :pad] = c[:, width - pad : width]
    total[:, n - width + pad + 1 :] = c[:, n : n + 1] - c[:, n - width + 1 : n - pad]
    total *= 1.0 / width
    return x - total


def _spectral_clock_rows(r: np.ndarray, valid: np.ndarray, nominal: float, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """(chip length, first chip edge) per row from the chip-rate line of the squared derivative."""
    p = np.diff(r, axis=1) ** 2
    p *= valid[:, 1:]
    weight = np.maximum(p.sum(axis=1), 1e-300)
    # Centroid of the transitions: the phase of the line is referred to it, which keeps the phase right
    # between FFT bins (the reply need not fill the window).
    centre = (p @ (np.arange(p.shape[1]) + 0.5)) / weight
    p -= (weight / np.maximum(valid[:, 1:].sum(axis=1), 1))[:, None]
    p *= valid[:, 1:]
    n_fft = fast_len(2 * p.shape[1])
    spec = sfft.rfft(p, n_fft, axis=1)
    f0 = 1.0 / nominal
    lo = max(int(np.floor(f0 * (1.0 - tol) * n_fft)), 1)
    hi = min(int(np.ceil(f0 * (1.0 + tol) * n_fft)), spec.shape[1] - 2)
    # Magnitudes of the searched bins and their neighbours only (column j is bin lo - 1 + j).
    mag = np.abs(spec[:, lo - 1 : hi + 2])
    k = lo + np.argmax(mag[:, 1:-1], axis=1)
    rows = np.arange(r.shape[0])
    a, b, c = (np.log(mag[rows, k - lo + 1 + j] + 1e-300) for j in (-1, 0, 1))
    denom = a - 2 * b + c
    delta = np.where(denom < 0, np.clip(0.5 * (a - c) / np.where(denom < 0, denom, -1.0), -0.5, 0.5), 0.0)
    f = (k + delta) / n_fft
    # DTFT phase at f, with p[n] at time n + 0.5, from the bin at k: shift by the frequency step times
    # the centroid time.
    phase = np.angle(spec[rows, k]) - 2 * np.pi * (f - k / n_fft) * centre - np.pi * f
    period = 1.0 / f
    first = np.mod(-phase / (2 * np.pi * f), period)
    return period, first


def _half_sums(chips: np.ndarray, m: int) -> np.ndarray:
    """(G, n_chips) -> (G, n_symbols, 2): chips correlated with the subcarrier per half symbol."""
    g, n = chips.shape
    sub = np.tile(np.array([1.0, -1.0]), m // 2) if m > 1 else np.ones(1)
    halves = (chips[:, : n // m * m].reshape(g, -1, m) * sub).sum(axis=2)
    n_sym = halves.shape[1] // 2
    return halves[:, : 2 * n_sym].reshape(g, n_sym, 2)


def _hard_rows(u: np.ndarray, m: int) -> np.ndarray:
    same = np.signbit(u[:, :, 0]) == np.signbit(u[:, :, 1])
    return (same if m == 1 else ~same).astype(np.uint8)


def _bits_to_int_rows(bits: np.ndarray) -> np.ndarray:
    return bits.astype(np.int64) @ (1 << np.arange(bits.shape[1] - 1, -1, -1))


def _refine_timing(
    integ: _Rows, sel: np.ndarray, start: np.ndarray, period: np.ndarray, template: np.ndarray, polarity: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Decision-directed start and chip length over the whole reply (early-late gate at every edge).

    At an edge between chips of the template, the integrals over the half chips either side measure
    how late the true edge is: tau = (left x t[k-1] - right x t[k]) / (2 A). A straight line through
    tau against the edge index corrects start (offset) and chip length (slope); twice, since the gate
    is linear only within half a chip.
    """
    n_t = template.shape[1]
    k = np.arange(1, n_t, dtype=np.float64)
    edge = template[:, 1:] != template[:, :-1]
    w = edge.astype(np.float64)
    s0 = np.maximum(w.sum(axis=1), 2.0)
    s1, s2 = w @ k, w @ (k * k)
    det = np.maximum(s0 * s2 - s1 * s1, 1e-9)
    halves = 0.5 * np.arange(2 * n_t + 1)
    for _ in range(2):
        # The integral at every half chip, once: the chip bounds are the even points, each gate's outer
        # points the odd ones either side of its edge.
        g = integ.at(sel, start[:, None] + period[:, None] * halves)
        chips = polarity[:, None] * np.diff(g[:, 0::2], axis=1)
        amp = np.maximum(np.einsum("gt,gt->g", chips, template) / (n_t * period), 1e-300)
        half = 0.5 * period[:, None]
        mid = g[:, 2:-1:2]
        left = polarity[:, None] * (mid - g[:, 1:-2:2])
        right = polarity[:, None] * (g[:, 3::2] - mid)
        tau = np.clip((left * template[:, :-1] - right * template[:, 1:]) / (2.0 * amp[:, None]), -half, half)
        t0, t1 = (w * tau).sum(axis=1), (w * tau) @ k
        slope = (s0 * t1 - s1 * t0) / det
        offset = (t0 - slope * s1) / s0
        start = start + offset
        period = period + slope
    return start, period


def _amplitudes(
    windows: list[np.ndarray], sel: np.ndarray, start: np.ndarray, period: np.ndarray, template: np.ndarray
) -> np.ndarray:
    """Complex modulation constant per row: least squares of the raw samples on [waveform, 1].

    The waveform is the decoded chips point-sampled on the windows' own sample grid (as the tag's
    reflection is), so no chip edge is smeared over a sample.
    """
    n_t = template.shape[1]
    span = int(np.ceil(float(np.max(period)) * n_t)) + 2
    first = np.ceil(start).astype(np.int64)
    raw = np.zeros((sel.size, span), dtype=np.complex128)
    for j, i in enumerate(sel.tolist()):
        seg = windows[i][first[j] : first[j] + span]
        raw[j, : seg.size] = seg
    n = first[:, None] + np.arange(span)[None, :]
    idx = np.floor((n - start[:, None]) / period[:, None]).astype(np.int64)
    inside = (idx >= 0) & (idx < n_t) & (n < np.array([windows[i].size for i in sel.tolist()])[:, None])
    model = np.take_along_axis(template, np.clip(idx, 0, n_t - 1), axis=1) * inside
    count = np.maximum(inside.sum(axis=1), 1)
    mean_m = model.sum(axis=1) / count
    mean_x = (raw * inside).sum(axis=1) / count
    centred = (model - mean_m[:, None]) * inside
    power = np.maximum(np.einsum("gt,gt->g", centred, centred), 1e-300)
    return np.einsum("gt,gt->g", raw - mean_x[:, None], centred) / power


def decode_windows(
    windows: list[np.ndarray],
    *,
    fmt: ReplyFormat,
    sample_rate_hz: float,
    expect: str | None = None,
    blank: list[np.ndarray] | None = None,
    blf_tolerance: float = 0.12,
    accept: float = 0.6,
    with_amplitude: bool = True,
) -> list[WindowDecode | None]:
    """Decode the first reply of every window (complex samples, DC allowed); None where there is none.

    ``with_amplitude`` adds the complex modulation constant of each reply (one more pass over it).
    """
    if not windows:
        return []
    fs = sample_rate_hz
    chip = fs / (2.0 * fmt.blf_hz)
    q = max(int(chip // 4), 1)
    lengths = np.array([w.size // q for w in windows])
    n = int(lengths.max())
    b = len(windows)
    # Single precision up to the projection (memory traffic dominates); running sums in double after it.
    raw = np.zeros((b, n), dtype=np.complex64)
    for i, w in enumerate(windows):
        raw[i, : lengths[i]] = block_mean(w, q)
    valid = np.arange(n)[None, :] < lengths[:, None]
    chip_q = chip / q
    symbol_q = fmt.m * 2 * chip_q
    # High-pass over a symbol (Miller, which has no content below the subcarrier) or four (FM0): takes out
    # the carrier (also a slowly rotating one, under CFO), its settling after a command and the slot steps.
    # Blanked samples are zeroed after it: zeroing first would turn the carrier into steps at their edges.
    level = (raw.sum(axis=1, dtype=np.complex128) / np.maximum(lengths, 1)).astype(np.complex64)
    hp = _highpass_rows((raw - level[:, None]) * valid, int(round(symbol_q * (1 if fmt.m > 1 else 4))))
    if blank is not None:
        for i, mask in enumerate(blank):
            valid[i, : lengths[i]] &= ~block_any(mask, q)
    hp *= valid
    lag = max(int(round(chip_q)), 1)
    d = hp[:, lag:] - hp[:, :-lag]
    m2 = (d * d).sum(axis=1, dtype=np.complex128)
    direction = np.exp(0.5j * np.angle(m2)).astype(np.complex64)
    rotated = hp * np.conj(direction)[:, None]
    r = rotated.real.astype(np.float64)
    noise = (rotated.imag.astype(np.float64) ** 2).sum(axis=1) / np.maximum(lengths, 1)
    if n < 8 * chip_q:
        return [None] * b
    period, first = _spectral_clock_rows(r, valid, chip_q, blf_tolerance)
    integ = _Rows(r)
    rows = np.arange(b)
    pre = preamble_chips(m=fmt.m, trext=fmt.trext)
    n_pre = pre.size
    counts = np.floor((lengths - first) / period).astype(np.int64) - 1
    total_chips = int(max(counts.max(), 0))
    if total_chips < n_pre:
        return [None] * b
    c = integ.chips(rows, first, period, total_chips)
    c *= np.arange(total_chips)[None, :] < counts[:, None]
    # Correlation with the preamble template by FFT, all rows at once ("valid" part only).
    n_corr = fast_len(total_chips + n_pre)
    corr = sfft.irfft(
        sfft.rfft(c, n_corr, axis=1) * np.conj(sfft.rfft(pre.astype(np.float64), n_corr)), n_corr, axis=1
    )[:, : total_chips - n_pre + 1]
    cs2 = np.zeros((b, total_chips + 1))
    np.cumsum(c * c, axis=1, out=cs2[:, 1:])
    energy = cs2[:, n_pre:] - cs2[:, :-n_pre]
    norm = np.abs(corr) / np.sqrt(np.maximum(energy, 1e-300) * n_pre)
    norm *= np.arange(norm.shape[1])[None, :] <= (counts - n_pre)[:, None]
    # Also demand 0.6 of the window's high (90th percentile) chip energy (the preamble lies inside the
    # reply): noise just before the reply must not match a short (FM0) preamble by chance.
    high = np.percentile(energy, 90, axis=1, keepdims=True)
    hits = (norm >= accept) & (energy >= 0.6 * high)
    k_first = np.where(hits.any(axis=1), np.argmax(hits, axis=1), np.argmax(norm, axis=1))
    span = max(n_pre // 4, 1)
    look = np.minimum(k_first[:, None] + np.arange(span), norm.shape[1] - 1)
    k0 = np.take_along_axis(look, np.argmax(np.take_along_axis(norm, look, axis=1), axis=1)[:, None], axis=1)[:, 0]
    quality = norm[rows, k0]
    polarity = np.where(corr[rows, k0] >= 0, 1.0, -1.0)
    start = first + k0 * period
    chips_per_symbol = 2 * fmt.m

    def data_chips(sel: np.ndarray, st: np.ndarray, per: np.ndarray, n_bits: int, pol: np.ndarray) -> np.ndarray:
        return pol[:, None] * integ.chips(sel, st + n_pre * per, per, n_bits * chips_per_symbol)

    def fit(sel: np.ndarray, b: np.ndarray, st: np.ndarray, per: np.ndarray, pol: np.ndarray) -> np.ndarray:
        """Correlation of each row's window with its decoded reply (pilot and preamble included)."""
        t = reply_chips_rows(b, m=fmt.m, trext=fmt.trext).astype(np.float64)
        return pol * np.einsum("gt,gt->g", integ.chips(sel, st, per, t.shape[1]), t)

    def decode_at(
        sel: np.ndarray, st: np.ndarray, per: np.ndarray, pol: np.ndarray, n_bits: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Refined timing and Viterbi bits for the rows ``sel`` from a first timing and polarity."""
        guess = _hard_rows(_half_sums(data_chips(sel, st, per, n_bits, pol), fmt.m), fmt.m)
        template = reply_chips_rows(guess, m=fmt.m, trext=fmt.trext).astype(np.float64)
        st, per = _refine_timing(integ, sel, st, per, template, pol)
        u = _half_sums(data_chips(sel, st, per, n_bits + 1, pol), fmt.m)
        return viterbi_rows(u, fmt.m, state0)[:, :n_bits], st, per

    ok = quality >= accept
    ok &= start + (n_pre + (RN16_BITS + 1) * chips_per_symbol) * period <= lengths
    head = _hard_rows(_half_sums(data_chips(rows, start, period, RN16_BITS, polarity), fmt.m), fmt.m)
    if expect is None:
        # An RN16 ends with its dummy 1 and the tag stays quiet for T2 >= 3 Tpri (6 chips); an EPC reply goes
        # on. The window follows the detected burst, so it must also hold at least the shortest EPC reply
        # (PC + one word + CRC-16, then the dummy 1); in such a window only a clearly quiet tail is an RN16.
        # Energies per chip from the running sum of squared chip integrals (noise adds noise x period).
        k_end = k0 + n_pre + (RN16_BITS + 1) * chips_per_symbol
        top = cs2.shape[1] - 1
        body = (cs2[rows, np.minimum(k_end, top)] - cs2[rows, k0]) / np.maximum(k_end - k0, 1)
        tail = (cs2[rows, np.minimum(k_end + 6, top)] - cs2[rows, np.minimum(k_end + 1, top)]) / 5.0
        chip_noise = noise * period
        shortest_epc = start + (n_pre + 49 * chips_per_symbol) * period
        is_epc = (tail - chip_noise > 0.1 * (body - chip_noise)) & (shortest_epc <= lengths)
    else:
        is_epc = np.full(b, expect == "EPC")
    words = _bits_to_int_rows(head[:, :PC_LENGTH_BITS])
    n_bits_rows = np.where(is_epc, 16 + 16 * words + 16, RN16_BITS)
    results: list[WindowDecode | None] = [None] * b
    state0 = initial_state(float(_half_sums(pre[None, :].astype(np.float64), fmt.m)[0, -1, 1]))
    for n_bits in np.unique(n_bits_rows[ok]).tolist():
        sel = rows[ok & (n_bits_rows == n_bits)]
        n_total = n_pre + (n_bits + 1) * chips_per_symbol
        fits = start[sel] + n_total * period[sel] * 1.005 <= lengths[sel]
        sel = sel[fits]
        if sel.size == 0:
            continue
        bits, st, per = decode_at(sel, start[sel], period[sel], polarity[sel], n_bits)
        if n_bits == RN16_BITS:
            # No CRC: keep, of the acquired alignment and the two inverted ones a chip either side (where
            # a Miller preamble also matches), the one whose decoded reply explains the window best.
            score = fit(sel, bits, st, per, polarity[sel])
            for shift in (-1.0, 1.0):
                pol = -polarity[sel]
                b2, st2, per2 = decode_at(sel, start[sel] + shift * period[sel], period[sel], pol, n_bits)
                s2 = fit(sel, b2, st2, per2, pol)
                better = s2 > score
                bits[better], st[better], per[better], score[better] = b2[better], st2[better], per2[better], s2[better]
        else:
            # A Miller preamble also matches, inverted, one chip off (the subcarrier's period): where the
            # CRC fails, try those alignments before giving up.
            bad = np.flatnonzero([not crc16_ok(b) for b in bits])
            for shift, flip in ((-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)):
                if bad.size == 0:
                    break
                rows_b = sel[bad]
                b2, st2, per2 = decode_at(
                    rows_b, start[rows_b] + shift * period[rows_b], period[rows_b], flip * polarity[rows_b], n_bits
                )
                good = np.array([crc16_ok(b) for b in b2], dtype=bool)
                bits[bad[good]], st[bad[good]], per[bad[good]] = b2[good], st2[good], per2[good]
                bad = bad[~good]
        final = reply_chips_rows(bits, m=fmt.m, trext=fmt.trext).astype(np.float64)
        amplitude = (
            _amplitudes(windows, sel, st * q + 0.5 * (q - 1), per * q, final)
            if with_amplitude
            else np.full(sel.size, np.nan + 0j)
        )
        kind = "EPC" if bool(is_epc[sel[0]]) else "RN16"
        for j, i in enumerate(sel.tolist()):
            results[i] = WindowDecode(
                kind=kind,
                bits=bits[j].copy(),
                # back to the windows' own sample rate: block j stands for raw samples jq .. jq + q - 1
                start=float(st[j] * q + 0.5 * (q - 1)),
                chip_samples=float(per[j] * q),
                quality=float(quality[i]),
                amplitude=complex(amplitude[j]),
                noise=float(noise[i] * q),
            )
    return results

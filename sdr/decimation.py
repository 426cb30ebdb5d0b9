"""The front end's decimator (correction, mixing and a polyphase FIR fused in one compiled pass) and the
half-band design of its taps at the N210's top rates.

The channel filter is a low-pass whose output is kept at one sample in ``decimation``: a polyphase (direct,
decimating) FIR computes only those outputs, each a dot product of the taps with the input window around it,
so its cost is taps / decimation products per input sample whatever the decimation. The samples are
corrected (DC, IQ) and mixed to 0 Hz in cache-sized chunks just before the products, so the input is read
once and no full-rate array is written. Timed alone on the shared 2-core machine (CPU time, 4 M samples of
an emulated capture), it takes 2.3 ns per input sample at 25 MS/s and 3.3 ns at 4 MS/s, where the
half-band passes and an overlap-save FFT after them took 7.3 ns at 25 MS/s and the overlap-save FFT alone
11 ns at 4 MS/s.

Where the decimation is even and the halved rate stays ``HALFBAND_MARGIN`` times over the band, the taps are
those of half-band stages followed by a shorter channel filter (the noble identities: H2(z) after decimation
by 2 is H2(z^2) before it, :func:`cascade_taps`): at 25 MS/s they reach 78 dB of alias rejection where a
windowed sinc of the same span stops near 53 dB. :func:`predecimate` runs the stages themselves, as
separate passes."""

from __future__ import annotations

import numba
import numpy as np
from scipy import signal

# Half-band taps (Kaiser window, beta 8): nonzero at the centre and the odd offsets up to 7, so 4.5 products per
# output; 78 dB down over the alias band below. The compiled stages below are unrolled for exactly this length.
HALFBAND_TAPS = 15
HALFBAND_BETA = 8.0
# A half-band stage is used while its output rate stays this many times over the channel's one-sided band: what
# aliases onto the band then comes from within output rate / 2 +- band of the input rate / 4 mirror, at least
# 78 dB down (the single channel filter it replaces, a Hamming-windowed sinc, stops at about 53 dB).
HALFBAND_MARGIN = 8.0


def halfband_taps(n: int = HALFBAND_TAPS) -> np.ndarray:
    """A windowed-sinc half-band low-pass (cutoff at a quarter of the rate, unity DC gain): the taps at even
    nonzero offsets from the centre are exactly zero."""
    taps = signal.firwin(n, 0.5, window=("kaiser", HALFBAND_BETA))
    centre = (n - 1) // 2
    off = np.abs(np.arange(n) - centre)
    taps[(off % 2 == 0) & (off > 0)] = 0.0
    return taps / taps.sum()


def halfband_stages(sample_rate_hz: float, decimation: int, bandwidth_hz: float) -> int:
    """How many half-band stages (each halving the rate) go before the channel filter: while the decimation
    is even and the halved rate stays ``HALFBAND_MARGIN`` times over the channel's band."""
    stages = 0
    rate, d = sample_rate_hz, decimation
    while d % 2 == 0 and rate / 2 >= HALFBAND_MARGIN * bandwidth_hz:
        stages += 1
        rate /= 2
        d //= 2
    return stages


def cascade_taps(stages: int, final: np.ndarray) -> np.ndarray:
    """The input-rate filter equal to ``stages`` half-band stages followed by ``final`` (at the reduced rate):
    stage i's taps spread by 2^i (zeros between them), all convolved; symmetric, centred, unity DC gain."""
    taps = np.ones(1)
    hb = halfband_taps()
    for i in range(stages):
        spread = np.zeros((hb.size - 1) * (1 << i) + 1)
        spread[:: 1 << i] = hb
        taps = np.convolve(taps, spread)
    spread = np.zeros((final.size - 1) * (1 << stages) + 1)
    spread[:: 1 << stages] = final
    return np.convolve(taps, spread)


# Input samples per pass of the fused first stage: its corrected and mixed input stays in the CPU's cache.
CHUNK_SAMPLES = 4096


@numba.njit(cache=True, nogil=True)
def _halfband_edge(z: np.ndarray, j: int, h: np.ndarray) -> np.float32:
    """Output j of :func:`_halfband` on one real part near the ends (zeros beyond them)."""
    n = z.size
    acc = np.float32(0.0)
    for m in range(15):
        i = 2 * j + 7 - m
        if 0 <= i < n:
            acc += h[m] * z[i]
    return acc


@numba.njit(cache=True, nogil=True, fastmath=True)
def _halfband(zr: np.ndarray, zi: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Output j = sum_m h[m] z[2 j + 7 - m] (zeros beyond z's ends) of z = zr + j zi (float32 parts), over the
    15 taps' nonzero ones (the centre and the odd offsets), written out on split parts: a loop over the taps,
    interleaved (re, im) samples or an output array passed in (which the compiler cannot tell from the input)
    each kept it from vectorising (4-20 times slower)."""
    n = zr.size
    n_out = (n + 1) // 2
    outr = np.empty(n_out, dtype=np.float32)
    outi = np.empty(n_out, dtype=np.float32)
    h0, h1, h3, h5, h7 = h[7], h[8], h[10], h[12], h[14]
    j0, j1 = min(4, n_out), max(min(4, n_out), (n - 8) // 2 + 1)
    for j in range(j0, j1):
        i = 2 * j
        outr[j] = (h0 * zr[i] + h1 * (zr[i - 1] + zr[i + 1]) + h3 * (zr[i - 3] + zr[i + 3])
                   + h5 * (zr[i - 5] + zr[i + 5]) + h7 * (zr[i - 7] + zr[i + 7]))
        outi[j] = (h0 * zi[i] + h1 * (zi[i - 1] + zi[i + 1]) + h3 * (zi[i - 3] + zi[i + 3])
                   + h5 * (zi[i - 5] + zi[i + 5]) + h7 * (zi[i - 7] + zi[i + 7]))
    for j in range(n_out):
        if j0 <= j < j1:
            continue
        outr[j] = _halfband_edge(zr, j, h)
        outi[j] = _halfband_edge(zi, j, h)
    return outr, outi


@numba.njit(cache=True, nogil=True, fastmath=True)
def _mix_halfband(x: np.ndarray, dc_re: float, dc_im: float, cross: float, scale: float, omega: float,
                  start: float, pad: int, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The first half-band stage of z = (x - dc, Q' = scale (Q - cross I)) exp(-j omega (start + n)), with
    ``pad`` zeros either side of x (``x`` interleaved float32): output j = sum_m h[m] z[2 j + 7 - m], as its
    real and imaginary parts.

    In chunks: each chunk's z (with the taps' reach either side) is built in a small buffer, its phasor the
    chunk's own (from its absolute sample count) times a table of the tone over a chunk, so no loop carries a
    recurrence; the input is read once and no full-rate array is written.
    """
    n = x.size // 2
    total = n + 2 * pad
    n_out = (total + 1) // 2
    outr = np.empty(n_out, dtype=np.float32)
    outi = np.empty(n_out, dtype=np.float32)
    width = CHUNK_SAMPLES + 16
    tab_re = np.empty(width, dtype=np.float32)
    tab_im = np.empty(width, dtype=np.float32)
    for t in range(width):
        tab_re[t] = np.cos(omega * t)
        tab_im[t] = -np.sin(omega * t)
    br = np.zeros(width, dtype=np.float32)
    bi = np.zeros(width, dtype=np.float32)
    dr, di = np.float32(dc_re), np.float32(dc_im)
    cr, sc = np.float32(cross), np.float32(scale)
    h0, h1, h3, h5, h7 = h[7], h[8], h[10], h[12], h[14]
    two_pi = 2.0 * np.pi
    for a in range(0, total, CHUNK_SAMPLES):
        # Buffer entry t is z at padded index a - 7 + t, i.e. x[a - 7 + t - pad], zero outside x.
        first = a - 7 - pad
        phase = np.mod(omega * (start + first), two_pi)
        ar, ai = np.float32(np.cos(phase)), np.float32(-np.sin(phase))
        lo, hi = max(0, -first), max(0, min(width, n - first))
        br[:lo] = 0
        bi[:lo] = 0
        br[hi:] = 0
        bi[hi:] = 0
        for t in range(lo, hi):
            re = x[2 * (first + t)] - dr
            im = sc * ((x[2 * (first + t) + 1] - di) - cr * re)
            pr = ar * tab_re[t] - ai * tab_im[t]
            pi = ar * tab_im[t] + ai * tab_re[t]
            br[t] = re * pr - im * pi
            bi[t] = re * pi + im * pr
        j0 = a // 2
        for j in range(j0, min((a + CHUNK_SAMPLES) // 2, n_out)):
            # The centre, padded index 2 j, is buffer entry 2 j - a + 7.
            i = 2 * (j - j0) + 7
            outr[j] = (h0 * br[i] + h1 * (br[i - 1] + br[i + 1]) + h3 * (br[i - 3] + br[i + 3])
                       + h5 * (br[i - 5] + br[i + 5]) + h7 * (br[i - 7] + br[i + 7]))
            outi[j] = (h0 * bi[i] + h1 * (bi[i - 1] + bi[i + 1]) + h3 * (bi[i - 3] + bi[i + 3])
                       + h5 * (bi[i - 5] + bi[i + 5]) + h7 * (bi[i - 7] + bi[i + 7]))
    return outr, outi


@numba.njit(cache=True, nogil=True)
def _joined(zr: np.ndarray, zi: np.ndarray) -> np.ndarray:
    out = np.empty(zr.size, dtype=np.complex64)
    for i in range(zr.size):
        out[i] = complex(zr[i], zi[i])
    return out


def predecimate(x: np.ndarray, stages: int, dc: complex = 0j, cross: float = 0.0, scale: float = 1.0,
                omega: float = 0.0, start: float = 0.0, pad: int = 0) -> np.ndarray:
    """``x`` corrected (DC, IQ), mixed by exp(-j omega (start + n)), ``pad`` zeros put either side (a multiple
    of 2^stages: the stages' tails past the block's ends, which the filters after them need to equal the
    cascade) and through ``stages`` half-band stages: output j is padded input sample j 2^stages
    (complex64)."""
    hb = halfband_taps().astype(np.float32)
    xf = np.ascontiguousarray(x, dtype=np.complex64).view(np.float32)
    zr, zi = _mix_halfband(xf, float(np.real(dc)), float(np.imag(dc)), float(cross), float(scale), float(omega),
                           float(start), int(pad), hb)
    for _ in range(stages - 1):
        zr, zi = _halfband(zr, zi, hb)
    return _joined(zr, zi)


# Outputs per chunk of :func:`_mix_decimate`: its corrected and mixed input, (chunk - 1) decimation + taps
# samples, stays in the CPU's cache.
CHUNK_OUTPUTS = 256


@numba.njit(cache=True, nogil=True, fastmath=True)
def _mix_decimate(x: np.ndarray, dc_re: float, dc_im: float, cross: float, scale: float, omega: float,
                  start: float, taps_reversed: np.ndarray, d: int, y: np.ndarray) -> None:
    """y[j] = sum_m h[m] z[j d + c - m] (c = (taps - 1) / 2, z zero outside x) for z the corrected input
    (x - dc, Q' = scale (Q - cross I)) times exp(-j omega (start + n)); ``x`` interleaved float32.

    Per chunk of outputs, z over the chunk's input window is built in two small split buffers (its phasor
    the chunk's own, from its absolute sample count, times a table of the tone), then each output is the dot
    product of the reversed taps with a contiguous window (a vector reduction: a loop over outputs with
    strided input, or the taps' symmetry read backwards, each ran 2.5-6 times slower; four outputs per pass
    on indices instead of views did not vectorise)."""
    n = x.size // 2
    taps = taps_reversed.size
    c = (taps - 1) // 2
    n_out = y.size
    width = (CHUNK_OUTPUTS - 1) * d + taps
    br = np.zeros(width, dtype=np.float32)
    bi = np.zeros(width, dtype=np.float32)
    tab_re = np.empty(width, dtype=np.float32)
    tab_im = np.empty(width, dtype=np.float32)
    for t in range(width):
        tab_re[t] = np.cos(omega * t)
        tab_im[t] = -np.sin(omega * t)
    dr, di = np.float32(dc_re), np.float32(dc_im)
    cr, sc = np.float32(cross), np.float32(scale)
    two_pi = 2.0 * np.pi
    for j0 in range(0, n_out, CHUNK_OUTPUTS):
        # Buffer entry t is z at input index first + t.
        first = j0 * d - c
        phase = np.mod(omega * (start + first), two_pi)
        ar, ai = np.float32(np.cos(phase)), np.float32(-np.sin(phase))
        lo, hi = max(0, -first), max(0, min(width, n - first))
        br[:lo] = 0
        bi[:lo] = 0
        br[hi:] = 0
        bi[hi:] = 0
        # On views: flat loops over distinct arrays, which the compiler vectorises.
        xs = x[2 * (first + lo) : 2 * (first + hi)]
        zr, zi = br[lo:hi], bi[lo:hi]
        tr, ti = tab_re[lo:hi], tab_im[lo:hi]
        for t in range(hi - lo):
            re = xs[2 * t] - dr
            im = sc * ((xs[2 * t + 1] - di) - cr * re)
            pr = ar * tr[t] - ai * ti[t]
            pi = ar * ti[t] + ai * tr[t]
            zr[t] = re * pr - im * pi
            zi[t] = re * pi + im * pr
        outputs = min(CHUNK_OUTPUTS, n_out - j0)
        for j in range(0, outputs - 1, 2):
            # Two outputs per pass share the taps' loads (a quarter faster than one).
            ur, ui = br[j * d : j * d + taps], bi[j * d : j * d + taps]
            vr, vi = br[j * d + d : j * d + d + taps], bi[j * d + d : j * d + d + taps]
            s0r = s0i = s1r = s1i = np.float32(0.0)
            for m in range(taps):
                h = taps_reversed[m]
                s0r += h * ur[m]
                s0i += h * ui[m]
                s1r += h * vr[m]
                s1i += h * vi[m]
            y[j0 + j] = complex(s0r, s0i)
            y[j0 + j + 1] = complex(s1r, s1i)
        if outputs % 2:
            j = outputs - 1
            ur, ui = br[j * d : j * d + taps], bi[j * d : j * d + taps]
            s0r = s0i = np.float32(0.0)
            for m in range(taps):
                s0r += taps_reversed[m] * ur[m]
                s0i += taps_reversed[m] * ui[m]
            y[j0 + j] = complex(s0r, s0i)


def mix_decimate(x: np.ndarray, taps: np.ndarray, decimation: int, dc: complex = 0j, cross: float = 0.0,
                 scale: float = 1.0, omega: float = 0.0, start: float = 0.0) -> np.ndarray:
    """``x`` corrected (DC, IQ: :meth:`polo.sdr.frontend.FrontEnd.correct`), mixed by exp(-j omega (start + n)),
    filtered by the odd-length ``taps`` about their centre (zeros beyond the ends of x) and decimated: output
    j is input sample j ``decimation`` (complex64, ceil(len(x) / decimation) samples)."""
    h = np.ascontiguousarray(np.asarray(taps, dtype=np.float32)[::-1])
    xf = np.ascontiguousarray(x, dtype=np.complex64).view(np.float32)
    # Allocated here, not in the compiled loop: numpy asks the kernel for huge pages on large arrays, where
    # the compiled runtime's own 4 kB pages cost a page fault each on first write.
    y = np.empty(-(-xf.size // 2 // decimation), dtype=np.complex64)
    _mix_decimate(xf, float(np.real(dc)), float(np.imag(dc)), float(cross), float(scale), float(omega),
                  float(start), h, int(decimation), y)
    return y

"""The receiver's passes for the DC offset and IQ imbalance and the decoder's baseband: the front end's first
DC and IQ estimates (block moments), the residual DC offset and IQ image fitted against the slot levels and
subtracted, and the decoder's baseband (the carrier model removed, each slot's phase undone)."""

from __future__ import annotations

import numba
import numpy as np

from polo.sdr.carrier_transient import carrier_model
from polo.sdr.slots import SlotAlignment

# Samples per entry of the tone's coarse table: exp(j omega n) = outer[n // ROTATOR_BLOCK] inner[n % ROTATOR_BLOCK].
ROTATOR_BLOCK = 4096


@numba.njit(cache=True, nogil=True, fastmath={"reassoc"})
def dc_and_iq_moments(x: np.ndarray, whole: int, stride: int) -> tuple[complex, float, float, float]:
    """(mean of x[:whole]; sum I^2, sum I Q, sum Q^2 of x[::stride] less that mean), in double precision
    (``x`` complex64; the block's moments in two flat passes, no corrected copy)."""
    sr = si = 0.0
    for i in range(whole):
        sr += x[i].real
        si += x[i].imag
    dr, di = sr / max(whole, 1), si / max(whole, 1)
    a = c = b = 0.0
    for i in range(0, x.size, stride):
        re = x[i].real - dr
        im = x[i].imag - di
        a += re * re
        c += re * im
        b += im * im
    return complex(dr, di), a, c, b


@numba.njit(cache=True, nogil=True, fastmath=True)
def _residual(y: np.ndarray, model: np.ndarray, starts: np.ndarray, gain: np.ndarray, busy: np.ndarray,
              x: np.ndarray, blank: np.ndarray) -> None:
    """x = (y - model) gain[k] over slot k, 0 elsewhere; blank: busy or off the slots (both written whole)."""
    n = y.size
    lo, hi = min(max(starts[0], 0), n), min(max(starts[gain.size], 0), n)
    x[:lo] = 0
    x[hi:] = 0
    blank[:lo] = True
    blank[hi:] = True
    for k in range(gain.size):
        lo, hi = min(max(starts[k], 0), n), min(max(starts[k + 1], 0), n)
        gr, gi = np.float32(gain[k].real), np.float32(gain[k].imag)
        # On views of one slot: flat loops over distinct arrays, which the compiler vectorises.
        ys, ms, bs, xs, bl = y[lo:hi], model[lo:hi], busy[lo:hi], x[lo:hi], blank[lo:hi]
        for i in range(hi - lo):
            keep = np.float32(1.0) - np.float32(bs[i])
            dr = (ys[i].real - ms[i].real) * keep
            di = (ys[i].imag - ms[i].imag) * keep
            xs[i] = complex(dr * gr - di * gi, dr * gi + di * gr)
            bl[i] = bs[i]


def decoder_baseband(y: np.ndarray, al: SlotAlignment, busy: np.ndarray, span: int) -> tuple[np.ndarray,
                                                                                           np.ndarray]:
    """The decoder's input: the modelled carrier (slot levels and their transients) removed and each slot's
    common phase undone; reader commands and samples outside the slot grid blanked (``blank`` True).

    A slot the reader's commands mostly cover (not ``valid``) keeps its samples outside the commands: its level
    and phase come from its neighbours (:func:`polo.sdr.slots.align_slots`). A reply starts T1 after a command,
    15.6 us with FM0 640 kHz at Tari 6.25 us, so inside the slot the command ended in: blanking that slot whole
    would cut the reply's preamble."""
    # The outputs allocated by numpy, which asks the kernel for huge pages on large arrays (the compiled
    # runtime's 4 kB pages cost a page fault each on first write).
    x = np.empty(y.size, dtype=np.complex64)
    blank = np.empty(y.size, dtype=bool)
    _residual(y, carrier_model(al, y, span), al.starts, np.conj(al.carrier_phase).astype(np.complex64), busy, x,
              blank)
    return x, blank


@numba.njit(cache=True, nogil=True, fastmath={"reassoc"})
def _tone_fit(y: np.ndarray, busy: np.ndarray, starts: np.ndarray, slots: np.ndarray, levels: np.ndarray, span: int,
              block: int, inner: np.ndarray, outer: np.ndarray, centre: complex, dirichlet: np.ndarray,
              terms: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Normal equations (gram, right-hand side, blocks used) of the DC (term 1) and image (term 2) fit on the
    means of ``block`` samples of each slot in ``slots`` (``span`` in from both ends, clear of ``busy``): the
    regressors' means over a slot's blocks removed, as its level absorbed them."""
    n = y.size
    width = inner.size
    longest = 0
    for k in slots:
        longest = max(longest, (min(max(starts[k + 1] - span, 0), n - 1) - min(max(starts[k] + span, 0), n - 1))
                      // block)
    g = np.empty((terms, max(longest, 1)), dtype=np.complex128)
    r = np.empty(max(longest, 1), dtype=np.complex128)
    gram = np.zeros((terms, terms), dtype=np.complex128)
    rhs = np.zeros(terms, dtype=np.complex128)
    used = 0
    for k in slots:
        first = min(max(starts[k] + span, 0), n - 1)
        count = (min(max(starts[k + 1] - span, 0), n - 1) - first) // block
        level = levels[k]
        m = 0
        for j in range(max(count, 0)):
            a = first + j * block
            ys = y[a : a + block]
            bs = busy[a : a + block]
            re = 0.0
            im = 0.0
            hits = 0
            for i in range(block):
                re += ys[i].real
                im += ys[i].imag
                hits += bs[i]
            if hits:
                continue
            rot = complex(outer[a // width] * inner[a % width]) * centre
            g[0, m] = rot * dirichlet[0]
            if terms == 2:
                g[1, m] = np.conj(level) * rot * rot * dirichlet[1]
            r[m] = complex(re, im) / block - level
            m += 1
        if m == 0:
            continue
        used += m
        for t in range(terms):
            mean = 0j
            for i in range(m):
                mean += g[t, i]
            mean /= m
            for i in range(m):
                g[t, i] -= mean
        for t in range(terms):
            for i in range(m):
                c = np.conj(g[t, i])
                for u in range(terms):
                    gram[t, u] += c * g[u, i]
                rhs[t] += c * r[i]
    return gram, rhs, used


@numba.njit(cache=True, nogil=True)
def _subtract_tones(y: np.ndarray, inner: np.ndarray, outer: np.ndarray, dc: np.complex64,
                    image: np.complex64) -> None:
    """y[n] -= (dc + image conj(y[n]) r[n]) r[n] with r[n] = outer[n // B] inner[n % B], in place."""
    block = inner.size
    r = np.empty(block, dtype=np.complex64)
    for j in range(outer.size):
        m = min(block, y.size - j * block)
        for i in range(m):
            r[i] = outer[j] * inner[i]
        # On a view of the block: flat loops over distinct arrays, which the compiler vectorises.
        seg = y[j * block : j * block + m]
        for i in range(m):
            seg[i] -= (dc + image * np.conj(seg[i]) * r[i]) * r[i]


def _dirichlet(w: float, n: int) -> float:
    """The mean of exp(j w k) over n consecutive k, over its value at their centre (real)."""
    return float(np.sinc(w * n / (2 * np.pi)) / np.sinc(w / (2 * np.pi)))


def subtract_dc_and_image(y: np.ndarray, busy: np.ndarray, omega: float, al: SlotAlignment, span: int, block: int,
                          passband: float) -> None:
    """The receiver's residual DC offset and IQ image, fitted jointly against the slot levels and subtracted
    from ``y`` (complex64, in place).

    After mixing, the DC offset is a tone at -f (``omega`` rad per sample) and the IQ image of the signal is
    its conjugate at -2f; a term beyond the channel filter's ``passband`` (rad per sample) is not in ``y``.
    Their first estimates (block means, moments) are biased by the carrier's own modulation sidebands at
    those offsets; here they are least-squares fitted to ``y`` less the slot levels, with the levels'
    conjugate as the image's regressor, which removes that bias. The fit runs on means over up to
    ``block`` samples (two subcarrier periods: the tag's reply, the strongest thing left, averages out of
    them; halved for a fast tone, and below 4 samples on every fourth slot only) of the slots' settled parts,
    away from the reader's commands (``busy``).
    """
    terms = [t for t in (1, 2) if t * abs(omega) < passband]
    if not terms:
        return
    while block > 1 and _dirichlet(terms[-1] * omega, block) < 0.9:
        block //= 2
    slots = np.flatnonzero(al.valid) if block >= 4 else np.flatnonzero(al.valid[::4]) * 4
    # The tone -omega from two short tables (no per-sample exp), the same in the fit and the subtraction.
    inner = np.exp(-1j * omega * np.arange(ROTATOR_BLOCK)).astype(np.complex64)
    outer = np.exp(-1j * omega * ROTATOR_BLOCK * np.arange(-(-y.size // ROTATOR_BLOCK))).astype(np.complex64)
    # A tone's mean over a block is its value at the block's centre times the Dirichlet kernel (real).
    gram, rhs, used = _tone_fit(y, busy, al.starts, slots, al.levels.astype(np.complex128), span, block, inner, outer,
                                complex(np.exp(-0.5j * omega * (block - 1))),
                                np.array([_dirichlet(omega, block), _dirichlet(2 * omega, block)]), len(terms))
    if used < 8 * len(terms):
        return
    # Least squares by its normal equations (two unknowns), solved so that they stay defined when the
    # slots of one block each leave the regressors nothing to fit.
    coef = dict(zip(terms, np.linalg.lstsq(gram, rhs, rcond=None)[0].astype(np.complex64), strict=True))
    _subtract_tones(y, inner, outer, coef.get(1, np.complex64(0)), coef.get(2, np.complex64(0)))

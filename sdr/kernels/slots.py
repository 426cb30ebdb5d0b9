"""Slot alignment's passes over the samples: per-slot sums of the free carrier, edge energy in windows around
predicted boundaries, the reader's command mask (see :mod:`polo.sdr.slots` for what each means)."""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, fastmath={"reassoc"})
def free_sums(x: np.ndarray, busy: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sum of x[n], count) over the n in [a[k], b[k]) that ``busy`` leaves free, per segment k (0 where empty);
    ``a``, ``b`` inside [0, x.size]. The sums in double precision, in any order (vectorised)."""
    sums = np.zeros(a.size, dtype=np.complex128)
    count = np.zeros(a.size, dtype=np.int64)
    for k in range(a.size):
        xs = x[a[k] : b[k]]
        bs = busy[a[k] : b[k]]
        re = 0.0
        im = 0.0
        hits = 0
        for n in range(xs.size):
            free = 1.0 - bs[n]
            re += xs[n].real * free
            im += xs[n].imag * free
            hits += bs[n]
        sums[k] = complex(re, im)
        count[k] = xs.size - hits
    return sums, count


@numba.njit(cache=True, nogil=True, fastmath={"reassoc"})
def _running(x: np.ndarray, dec: int, lo: int, reach: int, c: np.ndarray) -> None:
    """c[0] = 0, c[i + 1] = c[i] + mean(x[(lo + i) dec : (lo + i + 1) dec]) for i < 2 reach."""
    c[0] = 0.0
    scale = 1.0 / dec
    for i in range(2 * reach):
        xs = x[(lo + i) * dec : (lo + i + 1) * dec]
        re = 0.0
        im = 0.0
        for j in range(dec):
            re += xs[j].real
            im += xs[j].imag
        c[i + 1] = c[i] + complex(re * scale, im * scale)


@numba.njit(cache=True, nogil=True)
def _quiet(busy: np.ndarray, dec: int, n: int, lo: int, reach: int) -> bool:
    """Whether no decimated block lo - 2 .. lo + 2 reach + 2 (clipped to the n blocks) touches ``busy``."""
    a = min(max(lo - 2, 0), n - 1) * dec
    e = (min(max(lo + 2 * reach + 2, 0), n - 1) + 1) * dec
    hits = 0
    for flag in busy[a:e]:
        hits += flag
    return hits == 0


@numba.njit(cache=True, nogil=True)
def edge_windows(x: np.ndarray, busy: np.ndarray, dec: int, centre: np.ndarray, mid: np.ndarray,
                 width: int) -> tuple[np.ndarray, np.ndarray]:
    """Edge energy |mean(right) - mean(left)|^2 (windows of ``width`` means of ``dec`` samples) at every offset
    within ``width`` of each ``centre`` (rows, 2 width + 1), and at each ``mid`` (the floor); in units of the
    decimated stream, zero where a window leaves it or comes within two blocks of the reader's commands."""
    n = x.size // dec
    win = np.zeros((centre.size, 2 * width + 1))
    floor = np.zeros(mid.size)
    c = np.empty(4 * width + 1, dtype=np.complex128)
    norm = 1.0 / (width * width)
    for r in range(centre.size):
        at = centre[r]
        reach = 2 * width
        lo = min(max(at - reach, 0), n - 2 * reach)
        if at - reach < 0 or at + reach > n or not _quiet(busy, dec, n, lo, reach):
            continue
        _running(x, dec, lo, reach, c)
        for j in range(2 * width + 1):
            v = c[j + 2 * width] - 2 * c[j + width] + c[j]
            win[r, j] = (v.real * v.real + v.imag * v.imag) * norm
    for r in range(mid.size):
        at = mid[r]
        lo = min(max(at - width, 0), n - 2 * width)
        if at - width < 0 or at + width > n or not _quiet(busy, dec, n, lo, width):
            continue
        _running(x, dec, lo, width, c)
        v = c[2 * width] - 2 * c[width] + c[0]
        floor[r] = (v.real * v.real + v.imag * v.imag) * norm
    return win, floor


@numba.njit(cache=True, nogil=True)
def command_mask(x: np.ndarray, threshold: float, max_gap: int, margin: int) -> np.ndarray:
    """True from ``margin`` before the first to ``margin`` after the last sample of every run of samples with
    power below ``threshold`` whose gaps are at most ``max_gap``; runs whose margins touch are one."""
    n = x.size
    mask = np.zeros(n, dtype=np.bool_)
    first = -1
    last = -1
    end = 0  # one past the mask written so far
    for i in range(n):
        p = x[i].real * x[i].real + x[i].imag * x[i].imag
        if p < threshold:
            if first >= 0 and i - last > max_gap:
                end = _fill(mask, first - margin, last + margin + 1, end)
                first = i
            elif first < 0:
                first = i
            last = i
    if first >= 0:
        _fill(mask, first - margin, last + margin + 1, end)
    return mask


@numba.njit(cache=True, nogil=True)
def _fill(mask: np.ndarray, a: int, b: int, end: int) -> int:
    """Set mask[a:b] (clipped; from ``end`` on, what is before is set already); the new end."""
    a = min(max(a, end, 0), mask.size)
    b = min(max(b, 0), mask.size)
    for i in range(a, b):
        mask[i] = True
    return max(end, b)


@numba.njit(cache=True, nogil=True)
def piecewise_levels(starts: np.ndarray, levels: np.ndarray, n: int) -> np.ndarray:
    """The carrier as its slot levels: ``levels[k]`` over [starts[k], starts[k + 1]), the first level before the
    first slot and the last after the last (complex64, n samples)."""
    model = np.empty(n, dtype=np.complex64)
    model[: min(max(starts[0], 0), n)] = levels[0]
    for k in range(levels.size):
        model[min(max(starts[k], 0), n) : min(max(starts[k + 1], 0), n)] = levels[k]
    model[min(max(starts[-1], 0), n) :] = levels[-1]
    return model


@numba.njit(cache=True, nogil=True)
def transient_shape(y: np.ndarray, model: np.ndarray, hard: np.ndarray, frac: np.ndarray, weight: np.ndarray,
                    span: int, phases: int) -> np.ndarray:
    """Weighted LS mean of (y - model) / step around every boundary ``hard`` (weights |step|^2, ``weight`` =
    conj(step) or 0), per boundary phase ``frac`` and offset -span .. span: (phases, 2 span + 1)."""
    width = 2 * span + 1
    sums = np.zeros((phases, width), dtype=np.complex128)
    total = np.zeros(phases)
    for i in range(hard.size):
        w = complex(weight[i])
        total[frac[i]] += w.real * w.real + w.imag * w.imag
        row = sums[frac[i]]
        ys = y[hard[i] - span : hard[i] + span + 1]
        ms = model[hard[i] - span : hard[i] + span + 1]
        for o in range(width):
            row[o] += (complex(ys[o]) - complex(ms[o])) * w
    for f in range(phases):
        if total[f] > 0:
            for o in range(width):
                sums[f, o] /= total[f]
    return sums


@numba.njit(cache=True, nogil=True)
def add_transients(model: np.ndarray, hard: np.ndarray, frac: np.ndarray, step: np.ndarray, shape: np.ndarray,
                   span: int) -> None:
    """model[hard[i] + o] += step[i] shape[frac[i], o] for o in -span .. span (in place; windows may overlap)."""
    for i in range(hard.size):
        s = complex(step[i])
        row = shape[frac[i]]
        ms = model[hard[i] - span : hard[i] + span + 1]
        for o in range(2 * span + 1):
            ms[o] += s * row[o]


@numba.njit(cache=True, nogil=True)
def edge_energy(x: np.ndarray, busy: np.ndarray, dec: int, width: int, radius: int) -> np.ndarray:
    """|mean(right window) - mean(left window)|^2 at every n of the stream of means of ``dec`` samples (windows
    of ``width`` means; zero where a window leaves the stream or within ``radius`` means of a busy one)."""
    n = x.size // dec
    c = np.empty(n + 1, dtype=np.complex128)
    hits = np.empty(n + 1, dtype=np.int64)
    c[0] = 0.0
    hits[0] = 0
    scale = 1.0 / dec
    for i in range(n):
        re = 0.0
        im = 0.0
        hit = 0
        for j in range(i * dec, i * dec + dec):
            re += x[j].real
            im += x[j].imag
            hit |= busy[j]
        c[i + 1] = c[i] + complex(re * scale, im * scale)
        hits[i + 1] = hits[i] + hit
    e = np.zeros(n)
    for i in range(width, n - width + 1):
        if hits[min(i + radius + 1, n)] - hits[max(i - radius, 0)] > 0:
            continue
        v = (c[i + width] - c[i]) / width - (c[i] - c[i - width]) / width
        e[i] = v.real * v.real + v.imag * v.imag
    return e

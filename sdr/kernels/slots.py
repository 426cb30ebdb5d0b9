"""Slot alignment's passes over the samples: per-slot sums of the free carrier, the edge energy (over the stream
and in windows around predicted boundaries), the fit of the grid on the edges, the fold's spread (see
:mod:`polo.sdr.slots` for what each means)."""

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


@numba.njit(cache=True, nogil=True)
def _edge_pass(win: np.ndarray, mid: np.ndarray, centre: np.ndarray, k: np.ndarray,
               width: int) -> tuple[float, float, float, float, float, float, int]:
    """One weighted LS line through the edge centroids of the windows ``win`` (rows about ``centre``, offsets
    -width .. width) against the slot numbers ``k``, each weighted by its energy over the floor (the median of
    the midpoints' ``mid``): (period, first, contrast, k_mean, se_samples, se_period, edges with weight)."""
    rows = win.shape[0]
    floor = np.median(mid) * win.shape[1]
    weight = np.empty(rows)
    measured = np.empty(rows)
    strength_total = 0.0
    edges = 0
    for r in range(rows):
        strength = 0.0
        moment = 0.0
        for j in range(win.shape[1]):
            strength += win[r, j]
            moment += win[r, j] * (j - width)
        strength_total += strength
        weight[r] = max(strength - floor, 0.0)
        edges += weight[r] > 0
        measured[r] = centre[r] + moment / max(strength, 1e-300)
    total = 0.0
    wk = 0.0
    wm = 0.0
    for r in range(rows):
        total += weight[r]
        wk += weight[r] * k[r]
        wm += weight[r] * measured[r]
    if edges < 3:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, edges
    k_mean = wk / total
    m_mean = wm / total
    sdk2 = 0.0
    sdkm = 0.0
    for r in range(rows):
        dk = k[r] - k_mean
        sdk2 += weight[r] * dk * dk
        sdkm += weight[r] * dk * (measured[r] - m_mean)
    period = sdkm / sdk2
    first = m_mean - period * k_mean
    wr2 = 0.0
    wr2k = 0.0
    for r in range(rows):
        dk = k[r] - k_mean
        v = (weight[r] * (measured[r] - first - period * k[r])) ** 2
        wr2 += v
        wr2k += v * dk * dk
    contrast = (strength_total / rows) / max(np.mean(mid) * win.shape[1], 1e-300)
    return period, first, contrast, k_mean, np.sqrt(wr2) / total, np.sqrt(wr2k) / sdk2, edges


@numba.njit(cache=True, nogil=True)
def fit_edges(x: np.ndarray, busy: np.ndarray, dec: int, e: np.ndarray, size: int, period: float, first: float,
              width: int, every: int) -> tuple[float, float, float, float, float, float, int]:
    """The slot grid fitted on its edges, two passes of :func:`_edge_pass` on every ``every``-th predicted
    boundary of a stream of ``size`` means of ``dec`` samples: the windows gathered from the edge energy ``e``
    when it is given (the search), else computed from ``x`` by :func:`edge_windows` (tracking)."""
    out = (period, first, 0.0, 0.0, 0.0, 0.0, 0)
    for _ in range(2):
        k0 = int(np.ceil((width - first) / period))
        k1 = int((size - width - 1 - first) // period)
        k = np.arange(k0, max(k1, k0), every).astype(np.float64)
        centre = np.rint(first + k * period).astype(np.int64)
        mid = np.minimum(np.maximum(np.rint(centre + period / 2).astype(np.int64), 0), size - 1)
        if e.size:
            win = np.empty((centre.size, 2 * width + 1))
            for r in range(centre.size):
                win[r] = e[centre[r] - width : centre[r] + width + 1]
            floor = e[mid]
        else:
            win, floor = edge_windows(x, busy, dec, centre, mid, width)
        out = _edge_pass(win, floor, centre, k, width)
        if out[6] < 3:
            return out
        period, first = out[0], out[1]
    return out


@numba.njit(cache=True, nogil=True)
def fold_spread(levels: np.ndarray, valid: np.ndarray, position: np.ndarray, n_frame: int,
                lags: np.ndarray) -> np.ndarray:
    """Per frame position, the median of |level[i + lag] - level[i]|^2 over the valid pairs ``lags`` apart (NaN
    where a position has none)."""
    per = np.zeros(n_frame, dtype=np.int64)
    for lag in lags:
        for i in range(levels.size - lag):
            if valid[i] and valid[i + lag]:
                per[position[i]] += 1
    begin = np.zeros(n_frame + 1, dtype=np.int64)
    for p in range(n_frame):
        begin[p + 1] = begin[p] + per[p]
    d2 = np.empty(begin[n_frame])
    fill = begin[:n_frame].copy()
    for lag in lags:
        for i in range(levels.size - lag):
            if valid[i] and valid[i + lag]:
                d = levels[i + lag] - levels[i]
                d2[fill[position[i]]] = abs(d) ** 2
                fill[position[i]] += 1
    out = np.full(n_frame, np.nan)
    for p in range(n_frame):
        if per[p]:
            out[p] = np.median(d2[begin[p] : begin[p + 1]])
    return out

"""The TCE fit's compiled passes: the re-encoded replies through the channel filter at the output rate, and the
least-squares sums of every (reply, slot) segment (POLO eq. 6)."""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, fastmath={"reassoc"})
def segment_moments(y: np.ndarray, level: np.ndarray, waves: np.ndarray, first: np.ndarray, lengths: np.ndarray,
                    offset: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sums over segment s, samples n in [first[s], first[s] + lengths[s]), of v = y[n] - level[s] and of the
    reference w = waves[n + offset[s]]: (mean of w, sum v, sum (w - mean)^2, sum (w - mean) v, sum |v|^2), in
    double precision, in any order (vectorised)."""
    m = first.size
    w_mean = np.zeros(m)
    y_sum = np.zeros(m, dtype=np.complex128)
    sww = np.zeros(m)
    swy = np.zeros(m, dtype=np.complex128)
    yy = np.zeros(m)
    for s in range(m):
        a, e = first[s], first[s] + lengths[s]
        if e <= a:
            continue
        ws = waves[a + offset[s] : e + offset[s]]
        ys = y[a:e]
        acc = 0.0
        for n in range(ws.size):
            acc += ws[n]
        mean = acc / ws.size
        lr, li = level[s].real, level[s].imag
        vr_sum = vi_sum = ww = wr = wi = vv = 0.0
        for n in range(ws.size):
            wc = ws[n] - mean
            vr = ys[n].real - lr
            vi = ys[n].imag - li
            vr_sum += vr
            vi_sum += vi
            ww += wc * wc
            wr += wc * vr
            wi += wc * vi
            vv += vr * vr + vi * vi
        w_mean[s] = mean
        y_sum[s] = complex(vr_sum, vi_sum)
        sww[s] = ww
        swy[s] = complex(wr, wi)
        yy[s] = vv
    return w_mean, y_sum, sww, swy, yy


@numba.njit(cache=True, nogil=True)
def wave_jumps(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The jumps of ``w`` (zero beyond its ends): samples t_k where its value changes and by how much, the
    last back to zero at len(w)."""
    n = w.size
    # Counted first: arrays sized for every sample would be 16 bytes a sample, fresh pages each time.
    jumps = int(n > 0 and w[0] != 0.0) + int(n > 0 and w[n - 1] != 0.0)
    for i in range(1, n):
        jumps += w[i] != w[i - 1]
    jump_t = np.empty(jumps, dtype=np.int64)
    jump_v = np.empty(jumps, dtype=np.float64)
    k = 0
    before = 0.0
    for i in range(n):
        if w[i] != before:
            jump_t[k] = i
            jump_v[k] = w[i] - before
            before = w[i]
            k += 1
    if before != 0.0:
        jump_t[k] = n
        jump_v[k] = -before
    return jump_t, jump_v


@numba.njit(cache=True, nogil=True)
def step_jumps(starts: np.ndarray, levels: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The jumps of the wave that holds ``levels[i]`` from sample ``starts[i]`` (ascending, >= 0) to the next
    start, the last to ``n``, and is zero before the first start and from ``n`` on."""
    jump_t = np.empty(starts.size + 1, dtype=np.int64)
    jump_v = np.empty(starts.size + 1, dtype=np.float64)
    jumps = 0
    before = 0.0
    for i in range(starts.size):
        if starts[i] >= n:
            break
        if levels[i] != before:
            jump_t[jumps] = starts[i]
            jump_v[jumps] = levels[i] - before
            before = levels[i]
            jumps += 1
    if before != 0.0:
        jump_t[jumps] = n
        jump_v[jumps] = -before
        jumps += 1
    return jump_t[:jumps], jump_v[:jumps]


@numba.njit(cache=True, nogil=True)
def filtered_jumps(jump_t: np.ndarray, jump_v: np.ndarray, n: int, step: np.ndarray, d: int) -> np.ndarray:
    """The wave of ``n`` samples with jumps ``jump_v`` at samples ``jump_t`` (ascending; zero before the
    first) filtered by the odd-length taps whose running sum is ``step`` and decimated by ``d``: output j is
    sum_m h[m] w[j d + c - m] (c the taps' centre, w zero beyond its ends), for j < ceil(n / d).

    Output j is sum_k J_k step[j d + c - t_k] (step clipped to 0 below the taps and to its total above):
    the total times the wave's value just before the taps' window, plus the jumps inside it. A tag's reply
    jumps a few times per chip, so each output costs a few products instead of one per tap."""
    taps = step.size
    c = (taps - 1) // 2
    total = step[taps - 1]
    jumps = jump_t.size
    out = np.empty((n + d - 1) // d, dtype=np.float32)
    # Jumps [lo, hi) are inside the window (j d + c - taps + 1, j d + c]; ``level`` sums those before it.
    lo = hi = 0
    level = 0.0
    for j in range(out.size):
        centre = j * d + c
        while lo < jumps and jump_t[lo] <= centre - taps + 1:
            level += jump_v[lo]
            lo += 1
        hi = max(hi, lo)
        while hi < jumps and jump_t[hi] <= centre:
            hi += 1
        acc = level * total
        for k in range(lo, hi):
            acc += jump_v[k] * step[centre - jump_t[k]]
        out[j] = acc
    return out

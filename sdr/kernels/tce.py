"""The TCE fit's pass over the samples: the least-squares sums of every (reply, slot) segment (POLO eq. 6)."""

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

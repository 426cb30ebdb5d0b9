"""Compiled loops of the tag-reply decoder (numba), where numpy is at its floor.

``grid_integrals`` is :meth:`polo.sdr.gen2.batch._Rows.grid`'s gather: numpy builds the (G, count) times, their
floors, fractions and two gathers as five arrays (the decoder's largest single cost); the loop computes each
value once. The numpy form is kept as the reference in ``tests/test_link_modes.py``.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def grid_integrals(fp: np.ndarray, stride: int, n: int, rows: np.ndarray, start: np.ndarray, step: np.ndarray,
                   count: int) -> np.ndarray:
    """Running integrals ``fp`` (rows of ``stride`` values, row b's integral at time t is fp[b stride + t + 0.5],
    linear in between) at times start[g] + step[g] k of row rows[g], k < count; times clipped to [0, n + 1]."""
    g_count = rows.size
    out = np.empty((g_count, count))
    top = n + 1.0
    for g in range(g_count):
        base = rows[g] * stride
        s0 = start[g] + 0.5
        for k in range(count):
            u = step[g] * k + s0
            if u < 0.0:
                u = 0.0
            elif u > top:
                u = top
            i = int(u)
            lo = fp[base + i]
            out[g, k] = lo + (fp[base + i + 1] - lo) * (u - i)
    return out

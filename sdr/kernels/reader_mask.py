"""The reader-command mask's pass over the samples (see :mod:`polo.sdr.reader_mask`)."""

from __future__ import annotations

import numba
import numpy as np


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

"""Sub-grid peak interpolation, shared by every spectral search: the carrier's FFT line, the chip clock's
spectral line, MUSIC and NRP spectra."""

from __future__ import annotations

import numpy as np


def parabolic_offset(y_minus: np.ndarray | float, y0: np.ndarray | float,
                     y_plus: np.ndarray | float) -> np.ndarray:
    """Vertex offset, in grid steps, of the parabola through three equally spaced samples of a peak; 0 where
    they do not bend down or the vertex lies beyond a neighbour. On log magnitudes it is exact for a
    Gaussian-shaped line (a windowed FFT's main lobe is close to one)."""
    a, b, c = (np.asarray(v, dtype=np.float64) for v in (y_minus, y0, y_plus))
    denom = a - 2.0 * b + c
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = 0.5 * (a - c) / denom
    return np.where((denom < 0) & (np.abs(offset) <= 1.0), offset, 0.0)

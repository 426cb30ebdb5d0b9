"""Peaks of sampled spectra, shared by every spectral search: the local maxima of a 1-D spectrum (MUSIC's
paths) and their sub-grid interpolation (the carrier's FFT line, the chip clock's spectral line, MUSIC and NRP
spectra)."""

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


def refined_peak(grid: np.ndarray, spectrum: np.ndarray, index: int) -> float:
    """The grid value of sample ``index`` of ``spectrum`` moved to the parabola's vertex through it and its
    neighbours (`parabolic_offset`; an end sample is not moved)."""
    value = float(grid[index])
    if 0 < index < grid.size - 1:
        value += float(grid[1] - grid[0]) * float(parabolic_offset(*spectrum[index - 1:index + 2]))
    return value


def find_peaks_1d(spectrum: np.ndarray, count: int) -> np.ndarray:
    """Indices of the ``count`` highest local maxima of a 1-D spectrum, highest first.

    Only interior samples qualify as local maxima: sample i when s[i - 1] < s[i] >= s[i + 1], so a flat top counts
    once, at its first sample. The ends are not maxima, since a spectrum rising to the edge belongs to a path
    beyond the searched range, whose direction the model there cannot give (measured: taking edge maxima as paths
    raised the room's mean error from 2.17 to 2.39 deg on the seed-1 set). Only when the spectrum has no interior
    maximum at all (monotonic over the range) is its global maximum returned, which is then an end; callers flag
    that case (``outside_calibrated_range``) and skip sub-grid interpolation there.

    Parameters
    ----------
    spectrum
        Shape (G,), real: a pseudo-spectrum on a direction grid (any units).
    count
        The most peaks wanted, >= 1.

    Returns
    -------
    Indices into ``spectrum``, shape (min(count, number of interior maxima),), at least one, highest first.
    """
    s = spectrum
    interior = np.flatnonzero((s[1:-1] > s[:-2]) & (s[1:-1] >= s[2:])) + 1
    if interior.size == 0:
        interior = np.array([int(np.argmax(s))])
    return interior[np.argsort(s[interior])[::-1][:count]]

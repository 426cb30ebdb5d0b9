"""The carrier-transient model's passes over the samples (see :mod:`polo.sdr.carrier_transient`)."""

from __future__ import annotations

import numba
import numpy as np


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

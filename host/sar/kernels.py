"""Compiled measurement matrix (numba): distance, AoA, p(theta) and the complex exponential in one pass.

`polo.sar.model.measurement_matrix` is the numpy reference it is tested against; this one builds A (M, N)
without the (M, N) temporaries numpy needs for every step, which is where a PEC fix spends its time.
"""

from __future__ import annotations

import numba
import numpy as np

from polo.sar.aoa import PhaseResponse


@numba.njit(cache=True, nogil=True, fastmath=True)
def _psi(ax, ay, k2, cells_m, coef, theta_lo, theta_hi, out):  # pragma: no cover
    degree = coef.shape[0]
    half_pi = np.pi / 2
    for i in range(cells_m.shape[0]):
        rx = cells_m[i, 0] - ax
        ry = cells_m[i, 1] - ay
        value = k2 * np.sqrt(rx * rx + ry * ry)
        if degree:
            u = min(max(np.arctan2(abs(ry), rx), theta_lo), theta_hi) - half_pi
            p = coef[degree - 1]
            for c in range(degree - 2, -1, -1):
                p = p * u + coef[c]
            value += p
        out[i] = value


@numba.njit(cache=True, nogil=True, fastmath=True)
def _matrix(antenna_m, wavenumber_rad_m, reference, cells_m, coef, theta_lo, theta_hi, out):  # pragma: no cover
    n_count = cells_m.shape[0]
    psi_ref = np.empty((antenna_m.shape[0], n_count))
    done = np.zeros(antenna_m.shape[0], dtype=np.bool_)
    row = np.empty(n_count)
    for m in range(antenna_m.shape[0]):
        ref = reference[m]
        if not done[ref]:
            # each channel's reference once: its psi is shared by every read on that channel
            _psi(antenna_m[ref, 0], antenna_m[ref, 1], 2.0 * wavenumber_rad_m[ref], cells_m, coef, theta_lo,
                 theta_hi, psi_ref[ref])
            done[ref] = True
        _psi(antenna_m[m, 0], antenna_m[m, 1], 2.0 * wavenumber_rad_m[m], cells_m, coef, theta_lo, theta_hi, row)
        for i in range(n_count):
            phi = row[i] - psi_ref[ref, i]
            out[m, i] = complex(np.cos(phi), -np.sin(phi))


def measurement_matrix(antenna_m: np.ndarray, wavenumber_rad_m: np.ndarray, reference: np.ndarray,
                       cells_m: np.ndarray, response: PhaseResponse) -> np.ndarray:
    """A (M, N), a(m, i) = exp(-j Phi(m, i)) of PEC eq. 13; same result as the numpy `model.measurement_matrix`."""
    coef = np.zeros(0) if response.is_identity else np.asarray(response.coefficients, dtype=float)
    out = np.empty((antenna_m.shape[0], cells_m.shape[0]), dtype=complex)
    _matrix(np.ascontiguousarray(antenna_m, dtype=float), np.ascontiguousarray(wavenumber_rad_m, dtype=float),
            np.ascontiguousarray(reference, dtype=np.int64), np.ascontiguousarray(cells_m, dtype=float), coef,
            float(response.theta_min_rad), float(response.theta_max_rad), out)
    return out

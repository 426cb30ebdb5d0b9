"""Compiled SAR kernels (numba): the round-trip phase psi, the measurement matrix and the per-channel hologram.

One scalar kernel, `psi_at` (psi = 2 k d + p(theta), PEC eq. 13; ISAR-SAR eq. 21 without phi_0), serves all of
them and ISAR's step search (`polo.sar.isar`). `polo.sar.model.measurement_matrix` is the numpy reference the
matrix is tested against; the matrix is built without the (M, N) temporaries numpy needs for every step, which is
where a PEC fix spends its time, and the hologram (`per_channel_hologram`) is fused so that it never builds
the matrix at all.
"""

from __future__ import annotations

import numba
import numpy as np

from polo.sar.aoa import PhaseResponse


@numba.njit(cache=True, nogil=True, fastmath=True)
def psi_at(ax, ay, tx, ty, k2, ux, uy, coef, theta_lo, theta_hi):  # pragma: no cover
    """psi for the antenna at (ax, ay) and a tag at (tx, ty): k2 d + p(theta), theta between the direction of
    motion (ux, uy) and the ray to the tag, p held at its edge values outside [theta_lo, theta_hi]."""
    rx = tx - ax
    ry = ty - ay
    value = k2 * np.sqrt(rx * rx + ry * ry)
    degree = coef.shape[0]
    if degree:
        along = rx * ux + ry * uy
        across = ry * ux - rx * uy
        u = min(max(np.arctan2(abs(across), along), theta_lo), theta_hi) - np.pi / 2
        p = coef[degree - 1]
        for c in range(degree - 2, -1, -1):
            p = p * u + coef[c]
        value += p
    return value


@numba.njit(cache=True, nogil=True, fastmath=True)
def _matrix(antenna_m, wavenumber_rad_m, reference, cells_m, coef, theta_lo, theta_hi, out):  # pragma: no cover
    n_count = cells_m.shape[0]
    psi_ref = np.empty((antenna_m.shape[0], n_count))
    done = np.zeros(antenna_m.shape[0], dtype=np.bool_)
    for m in range(antenna_m.shape[0]):
        ref = reference[m]
        k2 = 2.0 * wavenumber_rad_m[m]
        if not done[ref]:
            # each channel's reference once: its psi is shared by every read on that channel
            for i in range(n_count):
                psi_ref[ref, i] = psi_at(antenna_m[ref, 0], antenna_m[ref, 1], cells_m[i, 0], cells_m[i, 1],
                                         2.0 * wavenumber_rad_m[ref], 1.0, 0.0, coef, theta_lo, theta_hi)
            done[ref] = True
        for i in range(n_count):
            phi = psi_at(antenna_m[m, 0], antenna_m[m, 1], cells_m[i, 0], cells_m[i, 1], k2, 1.0, 0.0, coef,
                         theta_lo, theta_hi) - psi_ref[ref, i]
            out[m, i] = complex(np.cos(phi), -np.sin(phi))


@numba.njit(cache=True, nogil=True, fastmath=True)
def _hologram(antenna_m, wavenumber_rad_m, reference, group, groups, measured, cells_m, coef, theta_lo,
              theta_hi, out):  # pragma: no cover
    acc = np.empty(groups, dtype=np.complex128)
    psi_ref = np.empty(groups)
    first = np.empty(groups, dtype=np.int64)
    for m in range(antenna_m.shape[0]):
        first[group[m]] = reference[m]
    for i in range(cells_m.shape[0]):
        acc[:] = 0.0
        cx = cells_m[i, 0]
        cy = cells_m[i, 1]
        # each channel's reference psi once: every read on that channel shares it
        for g in range(groups):
            r = first[g]
            psi_ref[g] = psi_at(antenna_m[r, 0], antenna_m[r, 1], cx, cy, 2.0 * wavenumber_rad_m[r], 1.0, 0.0,
                                coef, theta_lo, theta_hi)
        for m in range(antenna_m.shape[0]):
            phi = psi_at(antenna_m[m, 0], antenna_m[m, 1], cx, cy, 2.0 * wavenumber_rad_m[m], 1.0, 0.0, coef,
                         theta_lo, theta_hi) - psi_ref[group[m]] - measured[m]
            acc[group[m]] += complex(np.cos(phi), -np.sin(phi))
        total = 0.0
        for g in range(groups):
            total += abs(acc[g])
        out[i] = total / antenna_m.shape[0]


def _coef(response: PhaseResponse) -> np.ndarray:
    return np.zeros(0) if response.is_identity else np.asarray(response.coefficients, dtype=float)


def measurement_matrix(antenna_m: np.ndarray, wavenumber_rad_m: np.ndarray, reference: np.ndarray,
                       cells_m: np.ndarray, response: PhaseResponse) -> np.ndarray:
    """A (M, N), a(m, i) = exp(-j Phi(m, i)) of PEC eq. 13 in the path frame (motion along +x); same result as
    the numpy `model.measurement_matrix`."""
    out = np.empty((antenna_m.shape[0], cells_m.shape[0]), dtype=complex)
    _matrix(np.ascontiguousarray(antenna_m, dtype=float), np.ascontiguousarray(wavenumber_rad_m, dtype=float),
            np.ascontiguousarray(reference, dtype=np.int64), np.ascontiguousarray(cells_m, dtype=float),
            _coef(response), float(response.theta_min_rad), float(response.theta_max_rad), out)
    return out


def per_channel_hologram(antenna_m: np.ndarray, wavenumber_rad_m: np.ndarray, reference: np.ndarray,
                         relative_phase_rad: np.ndarray, cells_m: np.ndarray, response: PhaseResponse) -> np.ndarray:
    """H (N,) = sum_n |sum_{m on n} conj(s_m) a(m, i)| / M (PEC eq. 12-13 per channel n, magnitudes summed over
    channels) in the path frame, for reads with relative phases phi_m - phi_ref(m); the same as building
    `measurement_matrix` and summing, without the (M, N) matrix."""
    reference = np.ascontiguousarray(reference, dtype=np.int64)
    _, group = np.unique(reference, return_inverse=True)
    out = np.empty(cells_m.shape[0])
    _hologram(np.ascontiguousarray(antenna_m, dtype=float), np.ascontiguousarray(wavenumber_rad_m, dtype=float),
              reference, group.astype(np.int64), int(group.max()) + 1,
              np.ascontiguousarray(relative_phase_rad, dtype=float), np.ascontiguousarray(cells_m, dtype=float),
              _coef(response), float(response.theta_min_rad), float(response.theta_max_rad), out)
    return out

"""PEC's measurement model in the path frame: the relative theoretical phase and its gradients.

Phi(m, i) = psi(m, i) - psi(ref(m), i),  psi(m, i) = 2 k_m d(m, i) + p(theta(m, i))      (PEC eq. 12, 13)
a(m, i) = exp(-j Phi(m, i))

with d the distance from the antenna at a_m + e_m (the odometry position plus the aperture position error,
eq. 6) to cell i, theta PEC's angle between the motion (+lateral) and the ray to the cell, and p the AoA phase
response. A read's reference is on the same channel, so both terms share k_m.
"""

from __future__ import annotations

import numpy as np

from polo.sar.aoa import PhaseResponse


def _geometry(antenna_m: np.ndarray, cells_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray components lateral X, radial Y (antenna -> cell) and distance, each (M, N)."""
    rx = cells_m[None, :, 0] - antenna_m[:, None, 0]
    ry = cells_m[None, :, 1] - antenna_m[:, None, 1]
    return rx, ry, np.hypot(rx, ry)


def psi(antenna_m: np.ndarray, wavenumber_rad_m: np.ndarray, cells_m: np.ndarray,
        response: PhaseResponse) -> np.ndarray:
    """psi(m, i) = 2 k_m d(m, i) + p(theta(m, i)), (M, N)."""
    rx, ry, d = _geometry(antenna_m, cells_m)
    out = 2.0 * wavenumber_rad_m[:, None] * d
    if not response.is_identity:
        out += response(np.arctan2(np.abs(ry), rx))
    return out


def relative_phase(antenna_m: np.ndarray, wavenumber_rad_m: np.ndarray, reference: np.ndarray,
                   cells_m: np.ndarray, response: PhaseResponse) -> np.ndarray:
    """Phi (M, N) of eq. 13 (eq. 12 with the identity response)."""
    p = psi(antenna_m, wavenumber_rad_m, cells_m, response)
    return p - p[reference]


def measurement_matrix(antenna_m: np.ndarray, wavenumber_rad_m: np.ndarray, reference: np.ndarray,
                       cells_m: np.ndarray, response: PhaseResponse) -> np.ndarray:
    """A (M, N) with a(m, i) = exp(-j Phi(m, i))."""
    return np.exp(-1j * relative_phase(antenna_m, wavenumber_rad_m, reference, cells_m, response))


def psi_gradient(antenna_m: np.ndarray, wavenumber_rad_m: np.ndarray, cells_m: np.ndarray,
                 response: PhaseResponse) -> tuple[np.ndarray, np.ndarray]:
    """psi (M, N) and its gradient with respect to the antenna position, (M, N, 2) (PEC eq. 21-22 with the
    AoA term: d theta / d a = (Y, -X sgn(r_y)) / rho^2 for theta = atan2(|r_y|, r_x))."""
    rx, ry, d = _geometry(antenna_m, cells_m)
    k2 = 2.0 * wavenumber_rad_m[:, None]
    value = k2 * d
    safe = np.maximum(d, 1e-9)
    grad = np.stack([-k2 * rx / safe, -k2 * ry / safe], axis=-1)
    if not response.is_identity:
        abs_y = np.abs(ry)
        theta = np.arctan2(abs_y, rx)
        value = value + response(theta)
        slope = response.derivative(theta) / (safe * safe)
        grad[..., 0] += slope * abs_y
        grad[..., 1] -= slope * rx * np.sign(ry)
    return value, grad


def misfit_gradient(antenna_m: np.ndarray, wavenumber_rad_m: np.ndarray, reference: np.ndarray,
                    cells_m: np.ndarray, r_rows: np.ndarray, s: np.ndarray, response: PhaseResponse
                    ) -> tuple[float, np.ndarray]:
    """||A(e) r - s||^2 (PEC eq. 15) on the support cells (T, 2) with r per read (M, T), and its gradient
    (M, 2) with respect to the antenna positions (eq. 18-22). With relative phase a read's model also moves
    with its channel reference's position, so the reference collects the opposite terms."""
    value, grad_psi = psi_gradient(antenna_m, wavenumber_rad_m, cells_m, response)
    ar = np.exp(-1j * (value - value[reference])) * r_rows
    misfit = ar.sum(axis=1) - s
    # dL/dPhi(m, i) = 2 Re{conj(l_m) d(a r)/dPhi} = 2 Re{-j conj(l_m) a(m, i) r_i}
    g = 2.0 * (-1j * misfit.conj()[:, None] * ar).real
    h = g.copy()
    np.add.at(h, reference, -g)
    return float(np.vdot(misfit, misfit).real), np.einsum("mi,mic->mc", h, grad_psi)

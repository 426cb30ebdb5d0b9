"""Compiled PEC steps (numba): the r-step's dictionary with polynomial trigonometry, and the e-step's misfit.

`dictionary` builds A (M, N) of PEC eq. 13 like `polo.sar.kernels.measurement_matrix`, but with branch-free
polynomial sine, cosine and arctangent (Cephes' reductions) in one pass per step over the cells, into a buffer
the caller may reuse: a PEC fix builds A once per iteration of Algorithm 1 over every cell of the zone, and
libm's atan2 and sincos calls and a fresh 3 MB array each time were most of it (20 x 10,000 with the AoA
response: 11 ms there, 5 ms here; 1 ms without it). Phases agree with numpy's to about 1e-7 rad.

`misfit_gradient` is eq. 15 and its gradient (eq. 18-22 with the channel reference and AoA terms) on the support
of r; `polo.sar.model.misfit_gradient` is the numpy reference it is tested against.
"""

from __future__ import annotations

import numba
import numpy as np

from polo.sar.aoa import PhaseResponse

_TAN_PI_8 = 0.41421356237309503
_TWO_OVER_PI = 2.0 / np.pi


@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _atan_unit(t):  # pragma: no cover - compiled
    """atan(t) for t in [0, 1] (Cephes atanf: one reduction, degree-9 odd polynomial)."""
    big = np.float64(t > _TAN_PI_8)
    # x = (t - 1) / (t + 1) above tan(pi/8), written without a branch
    x = (t - big) / (1.0 + big * t)
    z = x * x
    p = (((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1) * z * x + x
    return p + big * (np.pi / 4)


@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _aoa_theta(rx, abs_ry):  # pragma: no cover - compiled
    """theta = atan2(|r_y|, r_x), PEC's angle between the motion and the ray."""
    ax = abs(rx)
    steep = np.float64(abs_ry > ax)
    a = _atan_unit(min(ax, abs_ry) / max(max(ax, abs_ry), 1e-300))
    a = a + steep * (np.pi / 2 - 2.0 * a)
    behind = np.float64(rx < 0.0)
    return a + behind * (np.pi - 2.0 * a)


@numba.njit(cache=True, nogil=True, fastmath=True)
def _psi_row(ax, ay, k2, cx, cy, coef, theta_lo, theta_hi, u, row):  # pragma: no cover - compiled
    """psi of one read at every cell into ``row``, one pass per step (``u`` is scratch)."""
    degree = coef.shape[0]
    for i in range(cx.shape[0]):
        rx = cx[i] - ax
        ry = cy[i] - ay
        row[i] = k2 * np.sqrt(rx * rx + ry * ry)
    if degree:
        for i in range(cx.shape[0]):
            u[i] = min(max(_aoa_theta(cx[i] - ax, abs(cy[i] - ay)), theta_lo), theta_hi) - np.pi / 2
        for i in range(cx.shape[0]):
            p = coef[degree - 1]
            for c in range(degree - 2, -1, -1):
                p = p * u[i] + coef[c]
            row[i] += p


@numba.njit(cache=True, nogil=True, fastmath=True)
def _dictionary(antenna_m, wavenumber_rad_m, reference, cx, cy, coef, theta_lo, theta_hi,
                out):  # pragma: no cover - compiled
    """out[m, 2i], out[m, 2i + 1] = cos, -sin of Phi(m, i) = psi(m, i) - psi(ref(m), i)."""
    m_count, n_count = antenna_m.shape[0], cx.shape[0]
    refs = np.unique(reference)
    slot = np.zeros(m_count, dtype=np.int64)
    psi_ref = np.empty((refs.shape[0], n_count))
    u = np.empty(n_count)
    row = np.empty(n_count)
    for j in range(refs.shape[0]):
        m = refs[j]
        slot[m] = j
        _psi_row(antenna_m[m, 0], antenna_m[m, 1], 2.0 * wavenumber_rad_m[m], cx, cy, coef, theta_lo, theta_hi,
                 u, psi_ref[j])
    for m in range(m_count):
        _psi_row(antenna_m[m, 0], antenna_m[m, 1], 2.0 * wavenumber_rad_m[m], cx, cy, coef, theta_lo, theta_hi,
                 u, row)
        ref_row = psi_ref[slot[reference[m]]]
        pairs = out[m]
        for i in range(n_count):
            phi = row[i] - ref_row[i]
            q = np.floor(phi * _TWO_OVER_PI + 0.5)
            r = phi - q * (np.pi / 2)
            z = r * r
            s = r + r * z * (-1.0 / 6 + z * (1.0 / 120 + z * (-1.0 / 5040 + z * (1.0 / 362880 + z * (
                -1.0 / 39916800 + z * (1.0 / 6227020800))))))
            c = 1.0 + z * (-0.5 + z * (1.0 / 24 + z * (-1.0 / 720 + z * (1.0 / 40320 + z * (
                -1.0 / 3628800 + z * (1.0 / 479001600 - z / 87178291200))))))
            quadrant = q - 4.0 * np.floor(q * 0.25)
            swap = quadrant == 1.0 or quadrant == 3.0
            cos_phi = s if swap else c
            sin_phi = c if swap else s
            pairs[2 * i] = -cos_phi if (quadrant == 1.0 or quadrant == 2.0) else cos_phi
            pairs[2 * i + 1] = sin_phi if quadrant >= 2.0 else -sin_phi


def _coefficients(response: PhaseResponse) -> np.ndarray:
    return np.zeros(0) if response.is_identity else np.asarray(response.coefficients, dtype=float)


def dictionary(antenna_m: np.ndarray, wavenumber_rad_m: np.ndarray, reference: np.ndarray, cells_m: np.ndarray,
               response: PhaseResponse, out: np.ndarray | None = None) -> np.ndarray:
    """A (M, N), a(m, i) = exp(-j Phi(m, i)) of PEC eq. 13 (the r-step's dictionary over the zone's cells);
    into ``out`` (M, N) complex when given (Algorithm 1 rebuilds A every iteration: reusing its memory saves the
    page faults of a fresh 3 MB array each time)."""
    cells_m = np.asarray(cells_m, dtype=float)
    if out is None:
        out = np.empty((antenna_m.shape[0], cells_m.shape[0]), dtype=complex)
    _dictionary(np.ascontiguousarray(antenna_m, dtype=float), np.ascontiguousarray(wavenumber_rad_m, dtype=float),
                np.ascontiguousarray(reference, dtype=np.int64), np.ascontiguousarray(cells_m[:, 0]),
                np.ascontiguousarray(cells_m[:, 1]), _coefficients(response), float(response.theta_min_rad),
                float(response.theta_max_rad), out.view(np.float64))
    return out


@numba.njit(cache=True, nogil=True, fastmath=True)
def _group_correlation(a, residual, group, weight, corr, score):  # pragma: no cover - compiled
    corr[:] = 0.0
    for m in range(a.shape[0]):
        c = group[m]
        n_re, n_im = residual[m].real, residual[m].imag
        row = a[m]
        out = corr[c]
        for i in range(a.shape[1]):
            # conj(a) n
            out[i] += complex(row[i].real * n_re + row[i].imag * n_im, row[i].real * n_im - row[i].imag * n_re)
    score[:] = 0.0
    for c in range(corr.shape[0]):
        w = weight[c]
        for i in range(a.shape[1]):
            v = corr[c, i]
            score[i] += w * (v.real * v.real + v.imag * v.imag)


def group_correlation(a: np.ndarray, residual: np.ndarray, group: np.ndarray, weight: np.ndarray,
                      corr: np.ndarray, score: np.ndarray) -> None:
    """StWGP's selection statistic (PEC eq. 10, per channel group): corr[c, i] = A_c(:, i)^H n_c into ``corr``
    (C, N) and score[i] = sum_c weight[c] |corr[c, i]|^2 into ``score`` (N,)."""
    _group_correlation(a, np.ascontiguousarray(residual, dtype=complex), np.ascontiguousarray(group, dtype=np.int64),
                       np.ascontiguousarray(weight, dtype=float), corr, score)


@numba.njit(cache=True, nogil=True, fastmath=True)
def _misfit(antenna_m, wavenumber_rad_m, reference, cells_m, r_rows, s, coef, theta_lo, theta_hi,
            grad):  # pragma: no cover - compiled
    m_count, t_count = r_rows.shape
    degree = coef.shape[0]
    psi = np.empty((m_count, t_count))
    gx = np.empty((m_count, t_count))
    gy = np.empty((m_count, t_count))
    for m in range(m_count):
        k2 = 2.0 * wavenumber_rad_m[m]
        for t in range(t_count):
            rx = cells_m[t, 0] - antenna_m[m, 0]
            ry = cells_m[t, 1] - antenna_m[m, 1]
            d = max(np.sqrt(rx * rx + ry * ry), 1e-9)
            value = k2 * d
            dx = -k2 * rx / d
            dy = -k2 * ry / d
            if degree:
                theta = np.arctan2(abs(ry), rx)
                u = min(max(theta, theta_lo), theta_hi) - np.pi / 2
                p = coef[degree - 1]
                for c in range(degree - 2, -1, -1):
                    p = p * u + coef[c]
                value += p
                if theta_lo < theta < theta_hi:
                    slope = 0.0
                    for c in range(degree - 1, 0, -1):
                        slope = slope * u + c * coef[c]
                    slope /= d * d
                    dx += slope * abs(ry)
                    dy -= slope * rx * (1.0 if ry > 0 else (-1.0 if ry < 0 else 0.0))
            psi[m, t] = value
            gx[m, t] = dx
            gy[m, t] = dy
    h = np.zeros((m_count, t_count))
    total = 0.0
    for m in range(m_count):
        ref = reference[m]
        model = 0j
        for t in range(t_count):
            phi = psi[m, t] - psi[ref, t]
            model += complex(np.cos(phi), -np.sin(phi)) * r_rows[m, t]
        miss = model - s[m]
        total += miss.real * miss.real + miss.imag * miss.imag
        for t in range(t_count):
            phi = psi[m, t] - psi[ref, t]
            ar = complex(np.cos(phi), -np.sin(phi)) * r_rows[m, t]
            # dL/dPhi = 2 Re{-j conj(l) a r}
            g = 2.0 * (miss.real * ar.imag - miss.imag * ar.real)
            h[m, t] += g
            h[ref, t] -= g
    for m in range(m_count):
        sx = 0.0
        sy = 0.0
        for t in range(t_count):
            sx += h[m, t] * gx[m, t]
            sy += h[m, t] * gy[m, t]
        grad[m, 0] = sx
        grad[m, 1] = sy
    return total


def misfit_gradient(antenna_m: np.ndarray, wavenumber_rad_m: np.ndarray, reference: np.ndarray,
                    cells_m: np.ndarray, r_rows: np.ndarray, s: np.ndarray, response: PhaseResponse
                    ) -> tuple[float, np.ndarray]:
    """||A(e) r - s||^2 (eq. 15) on the support cells (T, 2), r per read (M, T), and its gradient (M, 2) with
    respect to the antenna positions (eq. 18-22); same result as `polo.sar.model.misfit_gradient`."""
    grad = np.empty((antenna_m.shape[0], 2))
    value = _misfit(np.ascontiguousarray(antenna_m, dtype=float), np.ascontiguousarray(wavenumber_rad_m, dtype=float),
                    np.ascontiguousarray(reference, dtype=np.int64), np.ascontiguousarray(cells_m, dtype=float),
                    np.ascontiguousarray(r_rows, dtype=complex), np.ascontiguousarray(s, dtype=complex),
                    _coefficients(response), float(response.theta_min_rad), float(response.theta_max_rad), grad)
    return float(value), grad

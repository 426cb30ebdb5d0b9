"""The equivalent uniform array of SSDE (POLO eq. 12-13) and the calibrated array manifold it approximates.

The paper fits an equivalent spacing d_v(theta) per calibration direction (eq. 13). Near theta = 0 the spacing
is unidentifiable (sin theta -> 0 multiplies it), so the fit is done on the well-conditioned quantity
u(theta) = d_v(theta) sin(theta), the equivalent path difference between adjacent elements; d_v is derived
from u away from broadside and interpolated across it, which is what Fig. 20 plots.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.interpolate import CubicSpline

from polo.calibration.model import CimFar

_FFT_POINTS = 8192
_BROADSIDE_GAP_RAD = np.deg2rad(4.0)


def fit_phase_slope(phase_rad: np.ndarray, wavelength_m: float, spacing_m: float, theta_rad: np.ndarray) -> tuple[
    np.ndarray, np.ndarray
]:
    """Per calibration direction, the u maximising |sum_i exp(j[k i u - phi_i])| (POLO eq. 13 in u).

    The search is restricted to within lambda/4 of the nominal d sin(theta) so the fit cannot jump to an aliased
    slope.

    Parameters
    ----------
    phase_rad
        phi_i(theta_l), the calibrated phases, shape (L, N), radians.
    wavelength_m, spacing_m
        lambda and the physical spacing d, metres.
    theta_rad
        The directions theta_l, shape (L,), radians.

    Returns
    -------
    u
        The equivalent path difference per element, d_v(theta_l) sin(theta_l), shape (L,), metres.
    quality
        The fit quality |sum| / N, shape (L,), in [0, 1].
    """
    k = 2.0 * np.pi / wavelength_m
    n = phase_rad.shape[1]
    z = np.exp(-1j * phase_rad)
    # sum_i z_i exp(j w i) for w on an FFT grid: an inverse DFT, zero padded.
    spectrum = np.abs(np.fft.ifft(z, _FFT_POINTS, axis=1)) * _FFT_POINTS
    w = 2.0 * np.pi * np.fft.fftfreq(_FFT_POINTS)  # rad per element, in [-pi, pi)
    u_grid = w / k
    nominal = spacing_m * np.sin(theta_rad)
    allowed = np.abs(u_grid[None, :] - nominal[:, None]) < wavelength_m / 4.0
    masked = np.where(allowed, spectrum, -1.0)
    best = np.argmax(masked, axis=1)
    rows = np.arange(phase_rad.shape[0])
    y0 = spectrum[rows, best]
    ym = spectrum[rows, (best - 1) % _FFT_POINTS]
    yp = spectrum[rows, (best + 1) % _FFT_POINTS]
    denom = ym - 2.0 * y0 + yp
    offset = np.where(np.abs(denom) > 0, 0.5 * (ym - yp) / np.where(denom == 0, 1.0, denom), 0.0)
    step_u = (2.0 * np.pi / _FFT_POINTS) / k
    u = u_grid[best] + np.clip(offset, -1.0, 1.0) * step_u
    i = np.arange(n)
    quality = np.abs(np.sum(np.exp(1j * (k * i[None, :] * u[:, None] - phase_rad)), axis=1)) / n
    return u, quality


@dataclass(frozen=True)
class EquivalentArray:
    """u(theta) and d_v(theta) of the equivalent uniform array, fitted on the CIM far model (POLO eq. 12-14).

    Attributes
    ----------
    theta_rad
        The calibration directions, shape (L,), radians.
    u_m
        The equivalent path difference per element, shape (L,), metres.
    fit_quality
        |eq. 13 sum| / N per direction, shape (L,), in [0, 1].
    wavelength_m, spacing_m
        lambda and the physical spacing d, metres.
    model_error
        The worst relative power of eq. (14)'s approximation error w_i0 over the directions (dimensionless).
    """

    theta_rad: np.ndarray
    u_m: np.ndarray
    fit_quality: np.ndarray
    wavelength_m: float
    spacing_m: float
    model_error: float

    @classmethod
    def fit(cls, cim_far: CimFar, wavelength_m: float, spacing_m: float) -> EquivalentArray:
        """Fit eq. (13) on every direction of ``cim_far`` (h_cm, shape (L, N)); lambda and d in metres."""
        u, q = fit_phase_slope(cim_far.phase_rad, wavelength_m, spacing_m, cim_far.theta_rad)
        k = 2.0 * np.pi / wavelength_m
        a = np.exp(1j * k * np.outer(u, np.arange(cim_far.h.shape[1])))
        h = cim_far.h
        # The complex misfit, amplitude included: coupling changes the elements' magnitudes too, which the
        # unit-modulus a_v cannot follow (measured: 14% median, 20% worst, against 6% for phase alone).
        # Counting it as model error keeps SSDE from fitting a second path to it in free space (angular
        # noise 0.26 -> 0.21 deg at 4 m, CRB 0.17).
        fit = np.abs(np.sum(a.conj() * h, axis=1)) ** 2 / (h.shape[1] * np.sum(np.abs(h) ** 2, axis=1))
        return cls(cim_far.theta_rad, u, q, wavelength_m, spacing_m, float(max(np.max(1.0 - fit), 1e-3)))

    @cached_property
    def _spline(self) -> CubicSpline:
        return CubicSpline(self.theta_rad, self.u_m)

    def u_at(self, theta_rad: np.ndarray) -> np.ndarray:
        """u(theta) for any theta (radians, any shape), metres, same shape; beyond the calibrated range d_v is held
        at its edge value."""
        theta = np.asarray(theta_rad, dtype=float)
        lo, hi = self.theta_rad[0], self.theta_rad[-1]
        inside = self._spline(np.clip(theta, lo, hi))
        d_lo = self.u_m[0] / np.sin(lo)
        d_hi = self.u_m[-1] / np.sin(hi)
        return np.where(theta < lo, d_lo * np.sin(theta), np.where(theta > hi, d_hi * np.sin(theta), inside))

    @cached_property
    def spacing_v_m(self) -> np.ndarray:
        """d_v(theta_l) (POLO eq. 13, Fig. 20); interpolated across |theta| < 4 deg where it is unidentifiable."""
        s = np.sin(self.theta_rad)
        ok = np.abs(self.theta_rad) >= _BROADSIDE_GAP_RAD
        d = np.full_like(self.u_m, np.nan)
        d[ok] = self.u_m[ok] / s[ok]
        return np.interp(self.theta_rad, self.theta_rad[ok], d[ok])

    def steering(self, theta_rad: np.ndarray, n_elements: int) -> np.ndarray:
        """a_v(theta) (POLO eq. 12) for directions ``theta_rad`` (G,) in radians: shape (G, n_elements), unit
        modulus, first element 1."""
        k = 2.0 * np.pi / self.wavelength_m
        return np.exp(1j * k * np.outer(self.u_at(theta_rad), np.arange(n_elements)))


@dataclass(frozen=True)
class CalibratedManifold:
    """The measured far-field array response h_cm(i, theta), interpolated smoothly between directions.

    Each direction's vector is written as a slowly varying envelope times the equivalent array's phase ramp;
    the envelope (with its common phase removed) is spline-interpolated, the ramp comes from u(theta).
    """

    equivalent: EquivalentArray
    envelope_spline: CubicSpline
    n_elements: int

    @classmethod
    def fit(cls, cim_far: CimFar, equivalent: EquivalentArray) -> CalibratedManifold:
        """The envelope spline over ``cim_far``'s directions (h_cm, shape (L, N)), on ``equivalent``'s ramp."""
        n = cim_far.h.shape[1]
        ramp = equivalent.steering(cim_far.theta_rad, n)
        g = cim_far.h * ramp.conj()
        g = g / np.abs(g).mean(axis=1, keepdims=True)
        g = g * np.exp(-1j * np.angle(g.sum(axis=1, keepdims=True)))
        return cls(equivalent, CubicSpline(cim_far.theta_rad, g, axis=0), n)

    def vectors(self, theta_rad: np.ndarray) -> np.ndarray:
        """Array response for directions ``theta_rad`` (G,) in radians: shape (G, N), complex, mean element
        magnitude 1; beyond the calibrated span the envelope is held at its edge."""
        theta = np.clip(np.asarray(theta_rad, dtype=float), self.equivalent.theta_rad[0], self.equivalent.theta_rad[-1])
        return self.envelope_spline(theta) * self.equivalent.steering(np.asarray(theta_rad), self.n_elements)

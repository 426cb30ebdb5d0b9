"""Near-range positioning, NRP (POLO III-F): reference-point search, coupling elimination, location spectrum.

Positions are in the paper's near-range frame (Fig. 11b): ``x`` away from the array, ``y`` along it.
Phases follow the e^{-jkr} convention of the emulator and the receiver, so the "ideal channel phase"
2 pi L_OT / lambda of eq. (21-22) is written here as the phasor exp(-j k L_OT).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from polo.array import ArrayDefinition, paper_to_world
from polo.calibration.model import Calibration, CccReference, CimNear
from polo.errors import EstimationError
from polo.localize.doa import projected_beam_power
from polo.peaks import parabolic_offset
from polo.sdr.snapshot import ChannelSnapshot

# Directions at which the far-field manifold is tabulated for the multipath cancellation and the near/far fits.
FAR_GRID_RAD = np.deg2rad(np.arange(-90.0, 90.01, 0.5))


@dataclass(frozen=True)
class NrpConfig:
    """``window_m``: half-width of the search around each candidate reference point (the paper's region is one
    grid cell, 5 cm), scanned at ``coarse_step_m`` and then at ``fine_step_m`` around the best point;
    ``candidates``: how many of the most similar reference points are examined.

    ``interpolate_coupling``: the paper takes the coupling offset phi_delta of the nearest reference point
    (eq. 21); it varies across the 5 cm cell, which leaves about a centimetre of error between reference
    points. With this option the offset is interpolated bilinearly at the current estimate and the spectrum
    search repeated ``coupling_iterations`` times, a fixed-point refinement of eq. (21)-(23).

    ``amplitudes``: eq. (22) matches phases only, exp(j(phi_c - phi_delta)), so every element weighs the same
    although coupling makes their CCC-normalised amplitudes differ severalfold. With this option the location
    spectrum is the normalised matched filter on the full calibrated response, amplitudes included:
    P_L(x, y) = |(h_ideal(x, y) o c)^H h^c| / (||c|| ||h^c||), c the complex coupling h_cm / h_ideal of the
    reference point (or interpolated there), which weights each element by what the calibration measured.
    Measured (4 emulated rooms x 20 objects, seeds 400-403, 8 packets): room 5.88 -> 5.52 cm, corridor
    4.85 -> 4.49 cm, outdoor 0.36 -> 0.35 cm mean.

    ``cancel_paths``: NRP alone has no defence against multipath (POLO III-F). Reflections off walls and
    furniture reach a near object's array from image sources metres away, so the calibrated far-field
    manifold describes them. With ``cancel_paths`` > 0 the estimate is refined by alternating projection on
    h^c = s_0 b(x, y) + sum_m s_m a(theta_m): the strongest ``cancel_paths`` far-field paths of the residual are
    projected out and the location re-searched within ``cancel_window_m`` (0 = the paper's NRP). Measured
    on 60 objects, seed 1: room 3.0 -> 2.7 cm, corridor 7.4 -> 3.2 cm, outdoor unchanged at 0.3 cm."""

    coarse_step_m: float = 0.005
    fine_step_m: float = 0.001
    window_m: float = 0.05
    candidates: int = 3
    interpolate_coupling: bool = True
    coupling_iterations: int = 2
    amplitudes: bool = True
    cancel_paths: int = 2
    cancel_iterations: int = 3
    cancel_window_m: float = 0.03
    cancel_step_m: float = 0.002


@dataclass(frozen=True)
class LocationFix:
    """One NRP result. Users read :attr:`array_xy_m`, the array frame of the README's conventions (x along the
    array, y away from it). The fields are NRP's own paper frame (Fig. 11b: ``x_paper_m`` away from the array,
    ``y_paper_m`` along it, metres), as is ``reference_m``, the reference point (x_l, y_l) the search started
    from; ``gamma`` is Gamma (eq. 19) on the near model's grid, shape (len(CimNear.x_m), len(CimNear.y_m));
    ``peak`` the location spectrum's maximum P_L (eq. 22), 1 for a perfect match."""

    x_paper_m: float
    y_paper_m: float
    reference_m: tuple[float, float]
    peak: float
    gamma: np.ndarray
    flags: tuple[str, ...] = field(default=())

    @property
    def array_xy_m(self) -> np.ndarray:
        """The position in the array frame, (x along the array, y away from it) in metres, shape (2,): the one
        conversion out of the paper frame."""
        return paper_to_world(self.x_paper_m, self.y_paper_m)


def unit_phasors(h: np.ndarray) -> np.ndarray:
    """exp(j phase(h)), the only part of h^c that Gamma and P_L use."""
    mag = np.abs(h)
    return np.where(mag > 0, h / np.where(mag > 0, mag, 1.0), 1.0)


def grid_peak(spectrum: np.ndarray, gx: np.ndarray, gy: np.ndarray, step_m: float) -> tuple[float, float, float]:
    """Maximum of a spectrum sampled on a square meshgrid, refined by a parabola along each axis."""
    i, j = np.unravel_index(int(np.argmax(spectrum)), spectrum.shape)
    x_hat, y_hat = float(gx[i, j]), float(gy[i, j])
    if 0 < i < spectrum.shape[0] - 1:
        x_hat += step_m * float(parabolic_offset(spectrum[i - 1, j], spectrum[i, j], spectrum[i + 1, j]))
    if 0 < j < spectrum.shape[1] - 1:
        y_hat += step_m * float(parabolic_offset(spectrum[i, j - 1], spectrum[i, j], spectrum[i, j + 1]))
    return x_hat, y_hat, float(spectrum[i, j])


class Nrp:
    """NRP for one array and calibration (POLO III-F, eq. 19-23).

    Parameters
    ----------
    array
        The array definition (element positions, carrier).
    ccc
        The CCC reference h^0 (eq. 10).
    cim_near
        The CIM near model: h_cm on the reference grid, shape (len(x_m), len(y_m), N), in the paper's frame (x
        away from the array, y along it, metres), with its mask of measured points.
    config
        The options (search steps and window, coupling interpolation, amplitudes, multipath cancellation).
    far_manifold
        theta (G,) in radians -> the calibrated far-field vectors, shape (G, N); needed when
        ``config.cancel_paths`` > 0.
    """

    def __init__(self, array: ArrayDefinition, ccc: CccReference, cim_near: CimNear, config: NrpConfig = NrpConfig(),
                 far_manifold: Callable[[np.ndarray], np.ndarray] | None = None):
        self.array = array
        self.ccc = ccc
        self.cim = cim_near
        self.config = config
        ideal = array.ideal_channel(cim_near.points_world_m)  # (Gx, Gy, N)
        cm = unit_phasors(cim_near.h)
        # eq. (21) as phasors: exp(j phi_delta) = exp(j phi_cm) / exp(j ideal)
        self.delta = cm * ideal.conj()
        self.coupling = np.where(cim_near.valid[..., None], cim_near.h * ideal.conj(), 0.0)
        self.valid_rows = np.flatnonzero(np.any(cim_near.valid, axis=1))
        if self.valid_rows.size == 0:
            raise EstimationError("the near-range model has no measured reference point; calibrate again")
        if config.cancel_paths > 0 and far_manifold is None:
            raise EstimationError("multipath cancellation in NRP needs the far-field manifold (CIM far)")
        self.far_vectors = None if far_manifold is None else far_manifold(FAR_GRID_RAD)
        self.cm_conj = cm.conj().reshape(-1, array.count)

    def similarity(self, hc: np.ndarray) -> np.ndarray:
        """Gamma(x_l, y_l) (POLO eq. 19) of a calibrated channel on every reference point.

        Parameters
        ----------
        hc
            h^c, shape (N,), complex.

        Returns
        -------
        Gamma, shape (len(cim.x_m), len(cim.y_m)), in [0, 1]; 0 at points never measured.
        """
        z = unit_phasors(hc)
        gamma = np.abs(self.cm_conj @ z).reshape(self.cim.valid.shape) / self.array.count
        return np.where(self.cim.valid, gamma, 0.0)

    @classmethod
    def from_calibration(cls, array: ArrayDefinition, calibration: Calibration, config: NrpConfig = NrpConfig()) -> Nrp:
        """NRP with everything a calibration provides, the far manifold for multipath cancellation included.

        Parameters
        ----------
        array
            The array definition.
        calibration
            The calibration (CCC, CIM far and near).
        config
            The options.

        Returns
        -------
        The estimator.
        """
        from polo.localize.equivalent_array import CalibratedManifold, EquivalentArray

        far = calibration.cim_far.with_wavefront(array, calibration.ccc)  # as SSDE sees it, on h^c's scale
        manifold = CalibratedManifold.fit(far, EquivalentArray.fit(far, array.wavelength_m, array.spacing_m))
        return cls(array, calibration.ccc, calibration.cim_near, config, far_manifold=manifold.vectors)

    def coupling_at(self, x_m: float, y_m: float) -> np.ndarray:
        """Complex coupling h_cm / h_ideal at any point, bilinear between valid reference points.

        Closer to the array than the first measured row, the nearest measured row is used (the strip there was
        never measured); the weights of the valid corners are renormalised.

        Parameters
        ----------
        x_m, y_m
            The point in the paper's frame (x away from the array, y along it), metres.

        Returns
        -------
        The coupling, shape (N,), complex (dimensionless).
        """
        xs, ys = self.cim.x_m, self.cim.y_m
        first = self.valid_rows[0]
        fx = np.clip(np.interp(x_m, xs, np.arange(xs.size)), first, xs.size - 1 - 1e-9)
        fy = np.clip(np.interp(y_m, ys, np.arange(ys.size)), 0, ys.size - 1 - 1e-9)
        ix, iy = int(fx), int(fy)
        tx, ty = fx - ix, fy - iy
        acc = np.zeros(self.array.count, dtype=complex)
        total = 0.0
        for cx, cy, w in ((ix, iy, (1 - tx) * (1 - ty)), (ix + 1, iy, tx * (1 - ty)), (ix, iy + 1, (1 - tx) * ty),
                          (ix + 1, iy + 1, tx * ty)):
            if self.cim.valid[cx, cy] and w > 0:
                acc += w * self.coupling[cx, cy]
                total += float(w)
        if total == 0.0:
            raise EstimationError("no measured reference point near this location; the near model does not cover it")
        return acc / total

    def estimate(self, snapshot: ChannelSnapshot) -> LocationFix:
        """Eq. (19)-(23) on one snapshot, on the carrier it was received on (when known).

        Parameters
        ----------
        snapshot
            The TCE channel h (N,) with its noise estimate and, when known, its carrier ``channel_hz``.

        Returns
        -------
        The fix: read the position as ``array_xy_m`` (array frame, metres, shape (2,)).
        """
        return self.estimate_calibrated(self.ccc.calibrate(snapshot), snapshot.channel_hz)

    def _peak(self, corrected: np.ndarray, x0: float, y0: float, half_m: float, step_m: float,
              frequency_hz: float | None) -> tuple[float, float, float]:
        """Maximum of the location spectrum P_L (POLO eq. 22) on a square grid centred on (x0, y0)."""
        offsets = np.arange(-half_m, half_m + 0.5 * step_m, step_m)
        gx, gy = np.meshgrid(x0 + offsets, y0 + offsets, indexing="ij")
        ideal = self.array.ideal_channel(paper_to_world(gx, gy), frequency_hz)
        return grid_peak(np.abs(ideal.conj() @ corrected) / self.array.count, gx, gy, step_m)

    def estimate_calibrated(self, hc: np.ndarray, frequency_hz: float | None = None) -> LocationFix:
        """Eq. (19)-(23) on one calibrated channel vector: the search runs coarse, then fine around the peak.
        The coupling is the calibration carrier's; only the ideal phase follows the channel.

        Parameters
        ----------
        hc
            h^c, shape (N,), complex.
        frequency_hz
            The carrier ``hc`` was received on, Hz; None: the calibration's.

        Returns
        -------
        The fix: read the position as ``array_xy_m`` (array frame, metres, shape (2,)); flags
        "outside_near_model" (beyond the measured reference grid) and "low_confidence" (P_L peak below 0.9).
        """
        gamma = self.similarity(hc)
        z = unit_phasors(hc)
        cfg = self.config
        best: tuple[float, float, float, tuple[float, float]] | None = None
        for flat in np.argsort(gamma, axis=None)[::-1][: cfg.candidates]:
            ix, iy = np.unravel_index(flat, gamma.shape)
            x_l, y_l = float(self.cim.x_m[ix]), float(self.cim.y_m[iy])
            corrected = self._corrected(hc, z, self.coupling[ix, iy], self.delta[ix, iy])
            xc, yc, _ = self._peak(corrected, x_l, y_l, cfg.window_m, cfg.coarse_step_m, frequency_hz)
            x_hat, y_hat, peak = self._peak(corrected, xc, yc, cfg.coarse_step_m, cfg.fine_step_m, frequency_hz)
            if best is None or peak > best[2]:
                best = (x_hat, y_hat, peak, (x_l, y_l))
        assert best is not None
        if cfg.interpolate_coupling:
            x_hat, y_hat = best[0], best[1]
            for _ in range(cfg.coupling_iterations):
                c = self.coupling_at(x_hat, y_hat)
                corrected = self._corrected(hc, z, c, unit_phasors(c))
                xc, yc, _ = self._peak(corrected, x_hat, y_hat, 2 * cfg.coarse_step_m, cfg.coarse_step_m, frequency_hz)
                x_hat, y_hat, peak = self._peak(corrected, xc, yc, cfg.coarse_step_m, cfg.fine_step_m, frequency_hz)
            best = (x_hat, y_hat, peak, best[3])
        if cfg.cancel_paths > 0:
            x_c, y_c = self._cancel_multipath(hc, best[0], best[1], frequency_hz)
            best = (x_c, y_c, best[2], best[3])
        flags: list[str] = []
        xs, ys = self.cim.x_m[self.valid_rows], self.cim.y_m
        if not (xs[0] <= best[0] <= xs[-1] and ys[0] <= best[1] <= ys[-1]):
            flags.append("outside_near_model")
        if best[2] < 0.9:
            flags.append("low_confidence")
        return LocationFix(best[0], best[1], best[3], best[2], gamma, tuple(flags))

    def _corrected(self, hc: np.ndarray, z: np.ndarray, coupling: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """The channel with the coupling taken out, scaled so that P_L of a perfect match is 1: phases only
        (phi_c - phi_delta, eq. 21), or with ``amplitudes`` the matched filter conj(c) o h^c."""
        if not self.config.amplitudes:
            return z * delta.conj()
        scale = self.array.count / max(float(np.linalg.norm(coupling) * np.linalg.norm(hc)), 1e-30)
        return coupling.conj() * hc * scale

    def _cancel_multipath(self, hc: np.ndarray, x_m: float, y_m: float, frequency_hz: float | None) -> tuple[
        float, float
    ]:
        """Alternating projection: far-field reflections out of the residual, then the near source re-searched.
        The far manifold stays the calibration carrier's: on another channel its phase ramp is that of a direction
        whose sine differs by up to 2 %, which the search over the far grid absorbs."""
        assert self.far_vectors is not None
        cfg = self.config
        far = self.far_vectors
        offsets = np.arange(-cfg.cancel_window_m, cfg.cancel_window_m + 0.5 * cfg.cancel_step_m, cfg.cancel_step_m)
        for _ in range(cfg.cancel_iterations):
            coupling = self.coupling_at(x_m, y_m)
            b = self.array.ideal_channel(paper_to_world(x_m, y_m), frequency_hz) * coupling
            residual = hc - b * (b.conj() @ hc) / (b.conj() @ b)
            chosen: list[int] = []
            q = np.zeros((hc.size, 0), dtype=complex)
            for _ in range(cfg.cancel_paths):
                r = residual - q @ (q.conj().T @ residual)
                chosen.append(int(np.argmax(projected_beam_power(far, r, None))))
                q, _r = np.linalg.qr(far[chosen].T)
            h_clean = hc - q @ (q.conj().T @ hc)
            gx, gy = np.meshgrid(x_m + offsets, y_m + offsets, indexing="ij")
            cand = self.array.ideal_channel(paper_to_world(gx, gy), frequency_hz).reshape(-1, hc.size) * coupling
            k = int(np.argmax(projected_beam_power(cand, h_clean, q)))
            x_m, y_m = float(gx.ravel()[k]), float(gy.ravel()[k])
        return x_m, y_m

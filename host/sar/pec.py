"""PEC: compressed-sensing synthetic-aperture localization with aperture position error compensation.

Algorithm 1 of Zhao et al.: alternately
1. r <- argmin ||A(e) r - s||^2 + mu ||r||_0 by Stagewise Weak Gradient Pursuit (StWGP, eq. 9-10) on the
   relative-phase model with the AoA response (eq. 12-13), the weakness eta rising over the iterations so that
   early iterations keep many cells in the support and later ones few;
2. e <- argmin ||A(e) r - s||^2 / sigma^2 + e^T Sigma^-1 e (eq. 14-17) by scipy's BFGS quasi-Newton
   with the analytic gradient (eq. 18-22, plus the AoA term), evaluated only on the support of r.

Where this departs from the paper, and why:
- The paper's penalty lambda ||e||_2 is written here as a Gaussian prior e^T Sigma^-1 e: from the odometry's
  declared covariance when the log carries one (its growth along the pass read as accumulated drift, fully
  correlated between reads: the "prior knowledge of the aperture position error" the paper leaves to future
  work), and independent errors of ``error_sigma_m`` when not (the paper's model). It is differentiable at
  e = 0 and gives the unique solution the paper attributes to the 2-norm term, with lambda = sigma^2 (the
  phase noise variance) setting the balance instead of a hand-tuned constant.
- With relative phase a read's model also depends on its channel reference's position, so the rows are not
  independent as eq. 17 states; the e-step solves for all e_m jointly (the exact gradient of eq. 15 includes
  the reference terms). The first read's error is zero, as in the paper (the relative motion starts there).
The position is the cell of the largest |r| (eq. 11).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from polo.sar.aoa import PhaseResponse
from polo.sar.aperture import Aperture, Zone
from polo.sar.fix import SarFix, make_fix
from polo.sar.kernels import measurement_matrix
from polo.sar.model import psi_gradient


@dataclass(frozen=True)
class PecConfig:
    """Algorithm 1's settings. ``eta_start`` .. ``eta_end``: the StWGP weakness schedule over the outer
    ``iterations`` (the paper starts below 1; on the emulated shelf, validation seeds 100-101, a start of 0.7
    gave 9.3 cm mean lateral error against 6.6 cm at 1.0, so 1.0 is the default); ``max_support``: the largest
    cells of r the e-step works on; ``tolerance``: Algorithm 1's
    epsilon on the relative change of r."""

    iterations: int = 5
    eta_start: float = 1.0
    eta_end: float = 1.0
    stwgp_iterations: int = 3
    phase_sigma_rad: float = 0.1
    error_sigma_m: float = 0.05
    compensate: bool = True
    quasi_newton_iterations: int = 10
    max_support: int = 200
    tolerance: float = 1e-4

    def eta(self) -> np.ndarray:
        return np.linspace(self.eta_start, self.eta_end, self.iterations)


def stwgp(a: np.ndarray, s: np.ndarray, eta: float, iterations: int, *, tolerance: float = 1e-6) -> np.ndarray:
    """StWGP (Blumensath and Davies; PEC eq. 10): sparse r (N,) with A r ~ s, A (M, N), s (M,).

    Each iteration adds to the support every column whose normalised correlation with the residual is at
    least eta times the largest, then steps along A_T^H n with the exact line-search step."""
    norms = np.sqrt(np.einsum("mn,mn->n", a.real, a.real) + np.einsum("mn,mn->n", a.imag, a.imag))
    r = np.zeros(a.shape[1], dtype=complex)
    residual = s.astype(complex)
    support = np.zeros(a.shape[1], dtype=bool)
    floor = tolerance * float(np.vdot(s, s).real)
    for _ in range(iterations):
        corr = (residual.conj() @ a).conj()
        score = np.abs(corr) / np.maximum(norms, 1e-12)
        support |= score >= eta * score.max()
        direction = np.where(support, corr, 0.0)
        idx = np.flatnonzero(support)
        ad = a[:, idx] @ direction[idx]
        denom = float(np.vdot(ad, ad).real)
        if denom <= 0.0:
            break
        step = float(np.vdot(direction[idx], direction[idx]).real) / denom
        r += step * direction
        residual = residual - step * ad
        if float(np.vdot(residual, residual).real) < floor:
            break
    return r


@dataclass(frozen=True)
class ErrorPrior:
    """Gaussian prior of the aperture error per path axis c: cov_c = noise_var_c I + g_c g_c^T, the pose noise
    plus an accumulated drift fully correlated along the pass (g_c (M,) its standard deviation at each read).
    Its precision applies by Sherman-Morrison in O(M)."""

    noise_var_m2: np.ndarray
    drift_sd_m: np.ndarray

    def precision_times(self, e: np.ndarray) -> np.ndarray:
        """Sigma^-1 e for e (..., M, 2)."""
        g = self.drift_sd_m
        along = np.einsum("...mc,mc->...c", e, g)
        return (e - g * (along / (self.noise_var_m2 + np.sum(g * g, axis=0)))[..., None, :]) / self.noise_var_m2


def error_prior(aperture: Aperture, error_sigma_m: float) -> ErrorPrior:
    """The prior from the odometry's declared covariance (rotated to the path frame): its smallest variance is
    the pose noise, its growth along the pass the accumulated drift. Without a covariance in the log: independent
    errors of ``error_sigma_m`` (the paper's per-point model)."""
    rot = np.stack([aperture.direction, aperture.normal], axis=-1)
    cov = aperture.covariances_m2
    known = np.all(np.isfinite(cov.reshape(len(cov), -1)), axis=1)
    if not known.all():
        return ErrorPrior(np.full(2, error_sigma_m**2), np.zeros((aperture.size, 2)))
    path_var = np.einsum("ji,mjk,ki->mi", rot, cov, rot)
    noise = np.maximum(path_var.min(axis=0), 1e-6)
    return ErrorPrior(noise, np.sqrt(np.maximum(path_var - noise, 0.0)))


def aperture_error_loss(x: np.ndarray, antenna_m: np.ndarray, wavenumber_rad_m: np.ndarray,
                        reference: np.ndarray, cells_m: np.ndarray, r: np.ndarray, s: np.ndarray,
                        response: PhaseResponse, prior: ErrorPrior, phase_sigma_rad: float
                        ) -> tuple[float, np.ndarray]:
    """Eq. 15 over sigma^2 plus the prior, and its gradient (eq. 18-22 with the reference and AoA terms), for
    x = e[1:] flattened (the first read's error is zero)."""
    e = np.zeros_like(antenna_m)
    e[1:] = x.reshape(-1, 2)
    value, grad_psi = psi_gradient(antenna_m + e, wavenumber_rad_m, cells_m, response)
    a = np.exp(-1j * (value - value[reference]))
    ar = a * r[None, :]
    misfit = ar.sum(axis=1) - s
    inv_var = 1.0 / phase_sigma_rad**2
    # dL/dPhi(m, i) = 2 Re{conj(l_m) d(a r)/dPhi} = 2 Re{-j conj(l_m) a(m, i) r_i}
    g = 2.0 * inv_var * (-1j * misfit.conj()[:, None] * ar).real
    h = g.copy()
    np.add.at(h, reference, -g)
    grad_e = np.einsum("mi,mic->mc", h, grad_psi)
    we = prior.precision_times(e)
    grad_e += 2.0 * we
    loss = inv_var * float(np.vdot(misfit, misfit).real) + float(np.sum(e * we))
    return loss, grad_e[1:].ravel()


def compensate(aperture: Aperture, antenna_m: np.ndarray, e0: np.ndarray, cells_m: np.ndarray, r: np.ndarray,
               response: PhaseResponse, prior: ErrorPrior, config: PecConfig) -> np.ndarray:
    """Algorithm 1, step 2: the aperture position error e (M, 2) given r on its support."""
    s = aperture.relative_signal
    result = minimize(aperture_error_loss, e0[1:].ravel(), jac=True, method="BFGS",
                      args=(antenna_m, aperture.wavenumber_rad_m, aperture.reference, cells_m, r, s, response,
                            prior, config.phase_sigma_rad),
                      options={"maxiter": config.quasi_newton_iterations})
    e = np.zeros_like(antenna_m)
    e[1:] = result.x.reshape(-1, 2)
    return e


def locate_pec(aperture: Aperture, zone: Zone, response: PhaseResponse = PhaseResponse(),
               config: PecConfig = PecConfig()) -> SarFix:
    """Algorithm 1 on one tag's aperture over the zone; ``config.compensate = False`` is PEC w.o."""
    antenna = aperture.to_path_frame(aperture.positions_m)
    cells = zone.cells()
    s = aperture.relative_signal
    prior = error_prior(aperture, config.error_sigma_m)
    e = np.zeros_like(antenna)
    etas = config.eta() if config.compensate else config.eta()[-1:]
    r_prev: np.ndarray | None = None
    r = np.zeros(cells.shape[0], dtype=complex)
    for step, eta in enumerate(etas):
        a = measurement_matrix(antenna + e, aperture.wavenumber_rad_m, aperture.reference, cells, response)
        r = stwgp(a, s, float(eta), config.stwgp_iterations)
        if r_prev is not None:
            change = float(np.vdot(r - r_prev, r - r_prev).real) / max(float(np.vdot(r_prev, r_prev).real), 1e-30)
            if change < config.tolerance:
                break
        if step == etas.size - 1:
            # the position comes from this r; a further e-step would not change it
            break
        support = np.flatnonzero(r)
        if support.size > config.max_support:
            support = support[np.argsort(np.abs(r[support]))[-config.max_support:]]
        e = compensate(aperture, antenna, e, cells[support], r[support], response, prior, config)
        r_prev = r
    cell = int(np.argmax(np.abs(r)))
    return make_fix(aperture, zone, antenna + e, cell, response, "pec" if config.compensate else "pec-nocomp",
                    np.abs(r), error_m=e if config.compensate else None)

"""PEC: compressed-sensing synthetic-aperture localization with aperture position error compensation.

Algorithm 1 of Zhao et al.: alternately
1. r <- argmin ||A(e) r - s||^2 + mu ||r||_0 by Stagewise Weak Gradient Pursuit (StWGP, eq. 9-10) on the
   relative-phase model with the AoA response (eq. 12-13), the weakness eta rising over the iterations so that
   early iterations keep many cells in the support and later ones few;
2. e <- argmin ||A(e) r - s||^2 / sigma^2 + prior(e) (eq. 14-17) by scipy's BFGS quasi-Newton with the analytic
   gradient (eq. 18-22, plus the AoA term), evaluated only on the support of r.
The position is the cell of the largest |r| (eq. 11).

Where this departs from the paper, and why (figures: the emulated shelf, validation seeds 100-105, apart from
the evaluated seeds):
- Channels joined through one delay (`locate_pass`). With a hopping reader (FCC: 50 channels, 0.4 s dwell) a
  tag's reads fall on five or six channels, each over about 0.2 m of the 1 m path; eq. 12's relative phase per
  channel then keeps only those short pieces, and 1 cm of pose noise took the lateral mean error from 1.4 to
  4.5 cm (hologram) even without drift. The offsets of eq. 1 are, over the band, a constant plus a delay
  (phi_r + phi_t = alpha + 2 k D: cables, filters, the chip): with D found from the data (once for the pass,
  then per tag near it) one reference serves every read and the aperture is coherent across hops (noise only:
  0.8 cm against 2.9 cm). A tag whose channels do not agree under any D keeps the per-channel model.
- Per channel, r holds one coefficient per cell *and channel* on one support (a joint-sparse StWGP, eq. 10 on
  the norm of the per-channel correlations). With relative phase a channel's reference row is a(ref, i) = 1 for
  every cell: with one r for all channels it pins each channel's model phase to that read's own noise (1 cm of
  pose noise: 5.4 cm lateral for PEC against 4.5 cm for the hologram, which sums channels in magnitude).
- The e-step searches an accumulated drift, e_m = g_m z (z per path axis, standard normal prior; g_m the drift's
  growth along the pass from the odometry's declared covariance, or ``error_sigma_m`` at the far end when the log
  declares none), not 2 free coordinates per read with lambda ||e||: a read's own error is confounded with its
  own phase (moving it explains any phase), so freeing it only fits noise (lateral mean 2.37 cm against 2.27 cm
  in the drift's subspace and 2.26 cm without compensation). The first read's error is zero, as in the paper.
  The along-track drift of a wheel-scale error is itself nearly a symmetry of the model (a tag displaced by the
  drift's share fits as well; oracle-corrected odometry gives about 1 cm lateral), and a heading drift rotates
  the aperture, which no phase reveals: the e-step finds neither, and is what limits PEC here.
- With relative phase a read's model also depends on its reference's position: the exact gradient of eq. 15
  includes the reference terms (eq. 17's independence does not hold).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import minimize

from polo.sar.aoa import PhaseResponse
from polo.sar.aperture import Aperture, Zone
from polo.sar.fix import SarFix, make_fix
from polo.sar.model import psi
from polo.sar.pec_kernels import dictionary, group_correlation
from polo.sar.pec_kernels import misfit_gradient as compiled_misfit_gradient

MisfitGradient = Callable[..., tuple[float, np.ndarray]]


@dataclass(frozen=True)
class PecConfig:
    """Algorithm 1's settings. ``eta_start`` .. ``eta_end``: the StWGP weakness schedule over the outer
    ``iterations`` (the paper starts below 1; on the emulated shelf, validation seeds 100-101, a start of 0.7
    gave 9.3 cm mean lateral error against 6.6 cm at 1.0, so 1.0 is the default); ``max_support``: the largest
    cells of r the e-step works on; ``tolerance``: Algorithm 1's epsilon on the relative change of r.
    ``error_sigma_m``: the drift at the aperture's far end when the log declares no covariance.
    ``coherent_channels``: join the channels through one delay (`locate_pass`), searched over ``delay_range_m``
    in ``delay_step_m`` for the pass, then within ``delay_window_m`` of it per tag; a tag whose channels agree
    less than ``min_channel_coherence`` under it keeps the per-channel model, and a pass whose joined fixes
    moved more than ``max_joined_shift_m`` (median, lateral) from the per-channel ones keeps it for every tag."""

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
    coherent_channels: bool = True
    delay_range_m: tuple[float, float] = (-10.0, 40.0)
    delay_step_m: float = 0.1
    delay_window_m: float = 1.5
    min_channel_coherence: float = 0.8
    max_joined_shift_m: float = 0.06

    def eta(self) -> np.ndarray:
        return np.linspace(self.eta_start, self.eta_end, self.iterations)


def channel_groups(reference: np.ndarray) -> np.ndarray:
    """Each read's channel group 0..C-1 (its channel reference's rank), (M,)."""
    return np.unique(reference, return_inverse=True)[1]


def stwgp(a: np.ndarray, s: np.ndarray, group: np.ndarray, eta: float, iterations: int, *,
          tolerance: float = 1e-6) -> np.ndarray:
    """Joint-sparse StWGP (Blumensath and Davies; PEC eq. 10): r (C, N), one coefficient per channel group and
    cell on one support, with sum_c A_c r_c ~ s; A (M, N), s (M,), ``group`` (M,) in 0..C-1.

    Each iteration adds to the support every cell whose normalised correlation with the residual (the norm over
    the groups of |A_c(:, t)^H n_c| / ||A_c(:, t)||) is at least eta times the largest, then steps along
    A_T^H n with the exact line-search step; it stops after ``iterations`` or when the residual energy falls
    below ``tolerance`` of the signal's."""
    count = int(group.max()) + 1
    # |a(m, i)| = 1, so a group's column norm is sqrt(its read count) for every cell
    weight = 1.0 / np.bincount(group, minlength=count)
    r = np.zeros((count, a.shape[1]), dtype=complex)
    residual = s.astype(complex)
    support = np.zeros(a.shape[1], dtype=bool)
    floor = tolerance * float(np.vdot(s, s).real)
    corr = np.empty((count, a.shape[1]), dtype=complex)
    score = np.empty(a.shape[1])
    for _ in range(iterations):
        group_correlation(a, residual, group, weight, corr, score)
        support |= score >= eta**2 * score.max()
        idx = np.flatnonzero(support)
        direction = corr[:, idx]
        ad = np.einsum("mt,mt->m", a[:, idx], direction[group])
        denom = float(np.vdot(ad, ad).real)
        if denom <= 0.0:
            break
        step = float(np.vdot(direction, direction).real) / denom
        r[:, idx] += step * direction
        residual = residual - step * ad
        if float(np.vdot(residual, residual).real) < floor:
            break
    return r


@dataclass(frozen=True)
class ErrorPrior:
    """The e-step's search space and prior: an accumulated drift, e_m = growth_m * z per path axis (z (2,) with a
    standard normal prior), ``growth_m`` (M, 2) the drift's standard deviation at each read less that at the
    first read (whose error is zero, as in the paper: the relative motion starts there)."""

    growth_m: np.ndarray

    def error(self, z: np.ndarray) -> np.ndarray:
        return self.growth_m * z


def error_prior(aperture: Aperture, error_sigma_m: float) -> ErrorPrior:
    """The drift from the odometry's declared covariance (rotated to the path frame): its growth along the pass
    above its floor. Without a covariance in the log: a drift reaching ``error_sigma_m`` per axis at the
    aperture's far end."""
    rot = np.stack([aperture.direction, aperture.normal], axis=-1)
    cov = aperture.covariances_m2
    known = np.all(np.isfinite(cov.reshape(len(cov), -1)), axis=1)
    if not known.all():
        along = aperture.to_path_frame(aperture.positions_m)[:, 0]
        reach = np.abs(along - along[0]) / max(float(np.ptp(along)), 1e-9)
        return ErrorPrior(np.outer(reach, np.full(2, error_sigma_m)))
    path_var = np.einsum("ji,mjk,ki->mi", rot, cov, rot)
    sd = np.sqrt(np.maximum(path_var - path_var.min(axis=0), 0.0))
    return ErrorPrior(sd - sd[0])


def aperture_error_loss(z: np.ndarray, antenna_m: np.ndarray, wavenumber_rad_m: np.ndarray,
                        reference: np.ndarray, cells_m: np.ndarray, r_rows: np.ndarray, s: np.ndarray,
                        response: PhaseResponse, prior: ErrorPrior, phase_sigma_rad: float,
                        misfit: MisfitGradient = compiled_misfit_gradient) -> tuple[float, np.ndarray]:
    """Eq. 15 over sigma^2 plus the prior |z|^2, and its gradient in z (eq. 18-22 with the reference and AoA
    terms, chained through e = growth * z); r_rows (M, T) is each read's channel's r on the support cells (T, 2).
    ``misfit`` is the compiled eq. 15 or its numpy reference `model.misfit_gradient`."""
    value, grad = misfit(antenna_m + prior.error(z), wavenumber_rad_m, reference, cells_m, r_rows, s, response)
    inv_var = 1.0 / phase_sigma_rad**2
    return inv_var * value + float(z @ z), inv_var * np.sum(grad * prior.growth_m, axis=0) + 2.0 * z


def compensate(aperture: Aperture, antenna_m: np.ndarray, z0: np.ndarray, cells_m: np.ndarray,
               r_rows: np.ndarray, response: PhaseResponse, prior: ErrorPrior, config: PecConfig) -> np.ndarray:
    """Algorithm 1, step 2: the drift z (2,) of the aperture position error given r on its support."""
    result = minimize(aperture_error_loss, z0, jac=True, method="BFGS",
                      args=(antenna_m, aperture.wavenumber_rad_m, aperture.reference, cells_m, r_rows,
                            aperture.relative_signal, response, prior, config.phase_sigma_rad),
                      options={"maxiter": config.quasi_newton_iterations})
    return np.asarray(result.x, dtype=float)


def locate_pec(aperture: Aperture, zone: Zone, response: PhaseResponse = PhaseResponse(),
               config: PecConfig = PecConfig(), *, a0: np.ndarray | None = None) -> SarFix:
    """Algorithm 1 on one tag's aperture over the zone; ``config.compensate = False`` is PEC w.o.; ``a0`` the
    dictionary A(0) when the caller has built it already (it depends on the poses, not on the phases); it is
    overwritten."""
    antenna = aperture.to_path_frame(aperture.positions_m)
    cells = zone.cells()
    s = aperture.relative_signal
    group = channel_groups(aperture.reference)
    prior = error_prior(aperture, config.error_sigma_m)
    z = np.zeros(2)
    etas = config.eta() if config.compensate and prior.growth_m.any() else config.eta()[-1:]
    r_prev: np.ndarray | None = None
    r = np.zeros((1, cells.shape[0]), dtype=complex)
    a = np.empty((antenna.shape[0], cells.shape[0]), dtype=complex) if a0 is None else a0
    for step, eta in enumerate(etas):
        if step or a0 is None:
            dictionary(antenna + prior.error(z), aperture.wavenumber_rad_m, aperture.reference, cells, response,
                       out=a)
        r = stwgp(a, s, group, float(eta), config.stwgp_iterations)
        if r_prev is not None:
            change = float(np.vdot(r - r_prev, r - r_prev).real) / max(float(np.vdot(r_prev, r_prev).real), 1e-30)
            if change < config.tolerance:
                break
        if step == etas.size - 1:
            # the position comes from this r; a further e-step would not change it
            break
        strength = np.linalg.norm(r, axis=0)
        support = np.flatnonzero(strength)
        if support.size > config.max_support:
            support = support[np.argsort(strength[support])[-config.max_support:]]
        z = compensate(aperture, antenna, z, cells[support], r[group][:, support], response, prior, config)
        r_prev = r
    strength = np.linalg.norm(r, axis=0)
    e = prior.error(z)
    return make_fix(aperture, zone, antenna + e, int(np.argmax(strength)), response,
                    "pec" if config.compensate else "pec-nocomp", strength, error_m=e if config.compensate else None)


def delay_coherence(aperture: Aperture, cell_m: np.ndarray, response: PhaseResponse, delays_m: np.ndarray
                    ) -> np.ndarray:
    """How well one delay D joins the channels at a tag position ``cell_m`` (path frame), for each D (K,), in
    [0, 1]: |sum_c G_c exp(j 2 k_c D)| / sum_c |G_c|, G_c = sum_{m on c} exp(j (psi_m - phi_m)) (eq. 13's psi).

    The reader's and the tag's offsets of eq. 1 are, over a band of a few per cent, a constant plus a delay
    (cables, filters and the chip's reflection phase move linearly with frequency): phi_r + phi_t = alpha + 2 k D.
    Where that holds, the first read on each channel need not be its own reference (eq. 12): the channels'
    relative phases follow from D, and the whole aperture becomes coherent across hops."""
    antenna = aperture.to_path_frame(aperture.positions_m)
    residual = psi(antenna, aperture.wavenumber_rad_m, cell_m[None, :], response)[:, 0] - aperture.phase_rad
    group = channel_groups(aperture.reference)
    g = np.bincount(group, weights=np.cos(residual)) + 1j * np.bincount(group, weights=np.sin(residual))
    k = aperture.wavenumber_rad_m[np.unique(aperture.reference)]
    return np.abs(np.exp(2j * np.outer(delays_m, k)) @ g) / max(float(np.abs(g).sum()), 1e-30)


def coherent_aperture(aperture: Aperture, delay_m: float) -> Aperture:
    """The aperture with the delay's phase 2 k D removed and one reference, the first read, for every read: eq. 12
    across channels (the remaining offset alpha is common to all of them)."""
    phase = np.mod(aperture.phase_rad - 2.0 * aperture.wavenumber_rad_m * delay_m, 2.0 * np.pi)
    return replace(aperture, phase_rad=phase, reference=np.zeros(aperture.size, dtype=int))


@dataclass(frozen=True)
class PassFixes:
    """The fixes of one pass's tags, and the delay that joined their channels (None: the per-channel model)."""

    fixes: list[SarFix]
    delay_m: float | None
    note: str


def locate_pass(apertures: list[Aperture], zones: list[Zone], response: PhaseResponse = PhaseResponse(),
                config: PecConfig = PecConfig()) -> PassFixes:
    """PEC on every tag of one pass. With ``config.coherent_channels`` the channels are joined through the
    reader's delay, which all tags share: per-channel fixes first (eq. 12 per channel), the pass's delay where
    their channels agree best together, then per tag the delay within ``delay_window_m`` of it and the cell that
    fit best together (`tag_delay`), and Algorithm 1 on the coherent aperture.

    The model needs the reader's channel offsets to be one delay. A reader whose offsets are not still lets a
    tag's few channels agree by moving the cell, so a tag's own agreement (``min_channel_coherence``) says
    little; the pass's check is that joined fixes stay near the per-channel ones (median lateral shift at most
    ``max_joined_shift_m``), else every tag keeps the per-channel model. That catches gross violations only: with
    random per-channel offsets (6 tags, noise-only emulated passes) it caught 1 pass of 5, the other 4 moved a
    median 3-5 cm (2 cm with a true delay) and came out up to 8 cm worse laterally. For a reader not checked to
    have one delay, use the per-channel model (``coherent_channels = False``, `polo sar locate --per-channel`)."""
    pairs = list(zip(apertures, zones, strict=True))
    # one dictionary per tag with the first read as every read's reference; the per-channel one follows from it
    # by a product (a(m, i) conj(a(ref(m), i))), and both depend on the poses only
    joined_a = [dictionary(ap.to_path_frame(ap.positions_m), ap.wavenumber_rad_m, np.zeros(ap.size, dtype=int),
                           zone.cells(), response) for ap, zone in pairs]
    first = [locate_pec(ap, zone, response, replace(config, compensate=False), a0=a * a[ap.reference].conj())
             for (ap, zone), a in zip(pairs, joined_a, strict=True)]

    def per_channel(note: str) -> PassFixes:
        fixes = first if not config.compensate else [locate_pec(ap, zone, response, config) for ap, zone in pairs]
        return PassFixes(fixes, None, f"per-channel model ({note})")

    if not config.coherent_channels:
        return per_channel("coherent channels off")
    delays = np.arange(config.delay_range_m[0], config.delay_range_m[1], config.delay_step_m)
    together = np.zeros(delays.size)
    for ap, fix in zip(apertures, first, strict=True):
        if ap.channels > 1:
            together += delay_coherence(ap, fix.lateral_radial_m, response, delays) ** 2
    if not together.any():
        return per_channel("no tag was read on two channels")
    centre = float(delays[int(np.argmax(together))])
    window = delays[np.abs(delays - centre) <= config.delay_window_m]
    joined: list[SarFix | None] = []
    for (ap, zone), a in zip(pairs, joined_a, strict=True):
        if ap.channels < 2:
            joined.append(None)
            continue
        delay, agreement = tag_delay(ap, zone, response, window, a)
        joined.append(locate_pec(coherent_aperture(ap, delay), zone, response, config, a0=a)
                      if agreement >= config.min_channel_coherence else None)
    shifts = [abs(f.lateral_radial_m[0] - g.lateral_radial_m[0]) for f, g in zip(joined, first, strict=True)
              if f is not None]
    if not shifts:
        return per_channel("no tag's channels agree under one delay")
    shift = float(np.median(shifts))
    if shift > config.max_joined_shift_m:
        return per_channel(f"joining the channels moved the fixes {shift:.2f} m: the reader's channel offsets "
                           "are not one delay")
    fixes = [f if f is not None else locate_pec(ap, zone, response, config)
             for f, (ap, zone) in zip(joined, pairs, strict=True)]
    return PassFixes(fixes, centre, f"channels joined through a delay of {centre:.2f} m")


def tag_delay(aperture: Aperture, zone: Zone, response: PhaseResponse, delays_m: np.ndarray, a: np.ndarray
              ) -> tuple[float, float]:
    """The delay D among ``delays_m`` and the cell that together fit the tag's reads best with the channels joined
    (the matched filter of eq. 12 with one reference, over cells and D at once, since D also absorbs a radial
    offset of the cell), and how well the channels agree there (`delay_coherence`); ``a`` is the dictionary
    with the first read as every read's reference."""
    joined = replace(aperture, reference=np.zeros(aperture.size, dtype=int))
    cells = zone.cells()
    k = joined.wavenumber_rad_m
    # s with the delay's phase removed, relative to the first read: s(m) exp(j 2 (k_m - k_0) D)
    signals = joined.relative_signal[:, None] * np.exp(2j * np.outer(k - k[0], delays_m))
    power = np.abs(a.conj().T @ signals) ** 2
    cell, best = np.unravel_index(int(np.argmax(power)), power.shape)
    delay = float(delays_m[best])
    return delay, float(delay_coherence(aperture, cells[cell], response, np.array([delay]))[0])

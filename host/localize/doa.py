"""Direction-finding steps shared by SSDE (POLO III-E) and the ArrayTrack baseline: the refinement of MUSIC's
directions by deterministic maximum likelihood on the full aperture, path ranking and the direction fix.

MUSIC on a K-subarray smoothed matrix (:class:`polo.localize.ssde.SmoothedMusic`) uses only N - K + 1
elements of aperture; the refinement here uses all N.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from polo.calibration.model import CccReference
from polo.errors import EstimationError
from polo.localize.music import minimum_subarrays
from polo.peaks import parabolic_offset
from polo.sdr.snapshot import ChannelSnapshot

if TYPE_CHECKING:  # ssde.py builds on this module; the config is only named here
    from polo.localize.ssde import SsdeConfig

# Relative misfit assumed for an array model nobody measured (the nominal array of a baseline).
DEFAULT_MODEL_ERROR = 1e-3
_REFINE_STEP_DEG = 0.02
_REFINE_COARSE_STRIDE = 10  # each search runs first on every 10th table entry (0.2 deg), then finely
# How far a path may move from its MUSIC peak. Measured on `polo eval far --seed 1` sets (100 objects):
# +-1 deg, 2 passes: room 2.17, corridor 4.14, outdoor 0.43 deg mean, angular noise 0.25 deg;
# +-5 deg, 4 passes: room 2.17, corridor 3.60, outdoor 0.45, noise 0.26; unbounded, 4 passes: room 2.41,
# corridor 3.49, outdoor 0.49, noise 0.47 (paths then wander into the noise).
_REFINE_HALF_WIDTH_RAD = np.deg2rad(5.0)
_REFINE_PASSES = 4
# Residual-energy drop, in units of the per-element noise power, that a path must explain to be kept.
_PATH_SIGNIFICANCE = 10.0
# Paths closer than this are one path to an 11-element aperture (beamwidth about 20 deg): fitting both makes
# the least-squares problem ill-conditioned and pulls the stronger one off (the floor bounce outdoors).
_MIN_SEPARATION_RAD = np.deg2rad(3.0)
_EDGE_MARGIN_DEG = 0.5


@dataclass(frozen=True)
class DirectionFix:
    """One direction fix (SSDE, ArrayTrack). Directions are radians from broadside, positive towards +x.

    Attributes
    ----------
    theta_rad
        The object's path, chosen by the config's ``path_selection`` (the strongest, or the one at the
        beamformer's peak); it is ``paths_theta_rad[0]``.
    paths_theta_rad, paths_amplitude
        Every detected path, shape (M,): the chosen one first, then by beam power; their least-squares complex
        amplitudes on the full-aperture model (h^c units).
    grid_theta_rad, spectrum
        MUSIC's search grid and pseudo-spectrum P(theta) on it (eq. 18), both shape (G,).
    eigenvalues
        R_bar's eigenvalues, descending (one sector's after another for the interpolated mode).
    flags
        "outside_calibrated_range" when the path or the spectrum's peak lies at the searched range's edge.
    """

    theta_rad: float
    paths_theta_rad: np.ndarray
    paths_amplitude: np.ndarray
    grid_theta_rad: np.ndarray
    spectrum: np.ndarray
    eigenvalues: np.ndarray
    flags: tuple[str, ...] = field(default=())

    @property
    def theta_deg(self) -> float:
        return float(np.rad2deg(self.theta_rad))

    @property
    def n_paths(self) -> int:
        return int(self.paths_theta_rad.size)


def calibrated_noise_power(snapshot: ChannelSnapshot, ccc: CccReference) -> float:
    """Mean per-element noise power of h^c = h / h^0, from the snapshot's own noise estimate."""
    return float(np.mean((snapshot.noise_std / np.abs(ccc.h0)) ** 2))


@dataclass(frozen=True)
class ManifoldTable:
    """A full-aperture array model tabulated on a fine direction grid, for the refinement step."""

    theta_rad: np.ndarray  # (F,)
    vectors: np.ndarray  # (F, N)

    @classmethod
    def tabulate(cls, fn: Callable[[np.ndarray], np.ndarray], lo_deg: float, hi_deg: float) -> ManifoldTable:
        theta = np.deg2rad(np.arange(lo_deg, hi_deg + 0.5 * _REFINE_STEP_DEG, _REFINE_STEP_DEG))
        return cls(theta, fn(theta))


def projected_beam_power(b: np.ndarray, r: np.ndarray, q: np.ndarray | None) -> np.ndarray:
    """|b_perp^H r|^2 / |b_perp|^2 for candidate vectors b (G, N), with the orthonormal columns of q projected
    out of b: the drop in ||r||^2 that adding each candidate to the model explains."""
    if q is not None:
        b = b - (b @ q.conj()) @ q.T
    power = np.einsum("gn,gn->g", b.real, b.real) + np.einsum("gn,gn->g", b.imag, b.imag)
    return np.abs(b @ r.conj()) ** 2 / np.maximum(power, 1e-30)


def refine_paths(h: np.ndarray, theta0_rad: np.ndarray, table: ManifoldTable,
                 noise_power: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic ML estimate of several path directions by alternating projection (RELAX-style).

    Minimises ||h - A(theta) s||^2 one path at a time with the others fixed, starting from the MUSIC peaks
    ``theta0_rad`` (Li & Stoica, RELAX, IEEE T-SP 1996). Each step searches the tabulated manifold within
    ``_REFINE_HALF_WIDTH_RAD`` of the path's current direction, coarsely and then finely, so a path that MUSIC
    misplaced (more coherent paths than the smoothed subarrays resolve) can move to where the full aperture
    puts it. A path whose own contribution to the fit (the drop in residual energy it alone explains) is below
    ``_PATH_SIGNIFICANCE`` times the noise power is noise being fitted: the weakest such path is dropped and
    the others re-estimated.

    Parameters
    ----------
    h
        h^c, shape (N,), complex.
    theta0_rad
        The starting directions (MUSIC's peaks), shape (M,), radians.
    table
        The full-aperture model on its fine grid.
    noise_power
        sigma^2 per element (|h|^2 units); 0 keeps every path.

    Returns
    -------
    theta
        The refined directions, shape (M',), M' <= M, radians.
    s
        Their least-squares complex amplitudes, shape (M',).
    """
    theta, idx = _alternating_projection(h, theta0_rad, table)
    while theta.size > 1 and noise_power > 0:
        a = table.vectors[idx].T
        full = _residual_energy(h, a)
        unique = np.array([_residual_energy(h, np.delete(a, p, axis=1)) - full for p in range(theta.size)])
        weakest = int(np.argmin(unique))
        if unique[weakest] >= _PATH_SIGNIFICANCE * noise_power:
            break
        theta, idx = _alternating_projection(h, np.delete(theta, weakest), table)
    s, *_ = np.linalg.lstsq(table.vectors[idx].T, h, rcond=None)
    return theta, s


def _residual_energy(h: np.ndarray, a: np.ndarray) -> float:
    s, *_ = np.linalg.lstsq(a, h, rcond=None)
    return float(np.sum(np.abs(h - a @ s) ** 2))


def _alternating_projection(h: np.ndarray, theta0_rad: np.ndarray, table: ManifoldTable) -> tuple[
    np.ndarray, np.ndarray
]:
    """The RELAX iterations of :func:`refine_paths`; returns the directions and their table indices."""
    step = table.theta_rad[1] - table.theta_rad[0]
    coarse = table.vectors[::_REFINE_COARSE_STRIDE]
    coarse_theta = table.theta_rad[::_REFINE_COARSE_STRIDE]
    idx = np.clip(np.searchsorted(table.theta_rad, theta0_rad), 0, table.theta_rad.size - 1)
    theta = table.theta_rad[idx].astype(float)
    m = theta.size
    for _ in range(_REFINE_PASSES):
        for p in range(m):
            others = np.delete(np.arange(m), p)
            q = np.linalg.qr(table.vectors[idx[others]].T)[0] if others.size else None
            r = h if q is None else h - q @ (q.conj().T @ h)
            c_lo, c_hi = np.searchsorted(coarse_theta, [theta[p] - _REFINE_HALF_WIDTH_RAD,
                                                       theta[p] + _REFINE_HALF_WIDTH_RAD])
            c_hi = max(c_hi, c_lo + 1)
            coarse_score = projected_beam_power(coarse[c_lo:c_hi], r, q)
            if others.size:
                near_other = np.abs(coarse_theta[c_lo:c_hi, None] - theta[others][None, :]) < _MIN_SEPARATION_RAD
                coarse_score[np.any(near_other, axis=1)] = -1.0
            centre = (c_lo + int(np.argmax(coarse_score))) * _REFINE_COARSE_STRIDE
            lo = max(centre - _REFINE_COARSE_STRIDE, 0)
            hi = min(centre + _REFINE_COARSE_STRIDE + 1, table.theta_rad.size)
            score = projected_beam_power(table.vectors[lo:hi], r, q)
            best = int(np.argmax(score))
            idx[p] = lo + best
            theta[p] = table.theta_rad[idx[p]]
            if 0 < best < score.size - 1:
                theta[p] += step * float(parabolic_offset(score[best - 1], score[best], score[best + 1]))
    return theta, idx


def finish_fix(h: np.ndarray, theta0_rad: np.ndarray, table: ManifoldTable, config: SsdeConfig,
               grid_theta_rad: np.ndarray, spectrum: np.ndarray, eigenvalues: np.ndarray,
               noise_power: float = 0.0) -> DirectionFix:
    """Refine the MUSIC directions, rank the paths and package the fix.

    Paths are ranked by their beamformer power |a^H h|^2 / |a|^2 on the full aperture, not by least-squares
    amplitude: two spurious paths a few degrees apart make the least-squares system ill-conditioned and give
    both large opposite amplitudes, while their beam power stays small.

    With ``path_selection = "beamformer"`` the path reported first is the one nearest the peak of the
    full-aperture beamformer B(theta) = |a^H h|^2 / |a|^2 (on the same array model), when one lies within
    half a beamwidth of it, else B's peak itself: B does not depend on the model order, so a spurious path
    that the order estimate let in, or a true one it left out, cannot move the choice far from where the
    energy arrives.

    Parameters
    ----------
    h
        h^c, shape (N,), complex.
    theta0_rad
        MUSIC's directions, shape (M,), radians.
    table
        The full-aperture model on its fine grid.
    config
        SSDE's options (``refine``, ``path_selection``, the search range).
    grid_theta_rad, spectrum, eigenvalues
        MUSIC's grid (G,), spectrum (G,) and eigenvalues, passed into the fix.
    noise_power
        sigma^2 per element (|h|^2 units).

    Returns
    -------
    The direction fix, its paths ordered as :class:`DirectionFix` says.
    """
    if config.refine:
        theta, amp = refine_paths(h, theta0_rad, table, noise_power)
    else:
        idx = np.clip(np.searchsorted(table.theta_rad, theta0_rad), 0, table.theta_rad.size - 1)
        theta = theta0_rad
        amp, *_ = np.linalg.lstsq(table.vectors[idx].T, h, rcond=None)
    idx = np.clip(np.searchsorted(table.theta_rad, theta), 0, table.theta_rad.size - 1)
    a = table.vectors[idx]
    order = np.argsort(projected_beam_power(a, h, None))[::-1]  # beam power |a^H h|^2 / |a|^2
    theta, amp = theta[order], amp[order]
    if config.path_selection == "beamformer":
        peak = int(np.argmax(projected_beam_power(table.vectors, h, None)))
        anchor = float(table.theta_rad[peak])
        nearest = int(np.argmin(np.abs(theta - anchor)))
        if abs(theta[nearest] - anchor) < 0.5 * beamwidth_rad(table):
            first = np.r_[nearest, np.delete(np.arange(theta.size), nearest)]
            theta, amp = theta[first], amp[first]
        else:  # the order estimate missed the path the energy comes from: report the anchor itself
            a0 = table.vectors[peak]
            theta = np.r_[anchor, theta]
            amp = np.r_[(a0.conj() @ h) / (a0.conj() @ a0), amp]
    flags: list[str] = []
    # A path on the edge of the searched range, or a spectrum peaking at an end, may lie beyond the calibration.
    lo, hi = np.deg2rad([config.search_min_deg + _EDGE_MARGIN_DEG, config.search_max_deg - _EDGE_MARGIN_DEG])
    if not lo < theta[0] < hi or int(np.argmax(spectrum)) in (0, spectrum.size - 1):
        flags.append("outside_calibrated_range")
    return DirectionFix(
        theta_rad=float(theta[0]),
        paths_theta_rad=theta,
        paths_amplitude=amp,
        grid_theta_rad=grid_theta_rad,
        spectrum=spectrum,
        eigenvalues=eigenvalues,
        flags=tuple(flags),
    )


def beamwidth_rad(table: ManifoldTable) -> float:
    """Null-to-null half width at broadside of the tabulated aperture, 2 pi / (k * aperture), from the model's own
    phase slope (the equivalent array's u(theta) or the calibrated manifold's): about lambda / (N d)."""
    i0 = int(np.argmin(np.abs(table.theta_rad)))
    i1 = min(i0 + 1, table.theta_rad.size - 1)
    v0, v1 = table.vectors[i0], table.vectors[i1]
    slope = np.angle(v1 * v0.conj()) / max(table.theta_rad[i1] - table.theta_rad[i0], 1e-12)  # rad/rad per element
    aperture = float(np.ptp(slope))
    return float(2.0 * np.pi / max(aperture, 1e-9))


def checked_subarrays(n_elements: int, config: SsdeConfig) -> tuple[int, int]:
    """K (the paper's K >= (N + 1) / 2 enforced) and the subarray length m = N - K + 1 >= 2."""
    k = config.subarrays if config.subarrays is not None else minimum_subarrays(n_elements)
    if k < minimum_subarrays(n_elements):
        raise EstimationError(
            f"{k} subarrays leave R_bar rank-deficient for {n_elements} elements; use K >= "
            f"{minimum_subarrays(n_elements)}"
        )
    m = n_elements - k + 1
    if m < 2:
        raise EstimationError(f"{n_elements} elements are too few for {k} subarrays; use fewer subarrays")
    return k, m


def check_channel(h: np.ndarray, n_elements: int) -> None:
    if h.shape != (n_elements,):
        raise EstimationError(f"expected {n_elements} channel coefficients, got shape {h.shape}")
    if not np.all(np.isfinite(h)):
        raise EstimationError("channel vector contains NaN or inf; discard this snapshot and measure again")

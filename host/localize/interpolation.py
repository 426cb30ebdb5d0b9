"""Array interpolation for SSDE on strongly coupled arrays (Friedlander & Weiss, "Direction finding using
spatial smoothing with interpolated arrays", IEEE T-AES 1992).

The equivalent uniform array only absorbs a linear phase slope. Where coupling distorts more than that, the
calibrated manifold A(theta) is mapped, sector by sector, onto a virtual uniform array A_v(theta) by the
least-squares matrix B_s = argmin ||B A_s - A_v,s||_F. The virtual data B_s h^c are shift-invariant inside the
sector, so spatial smoothing and MUSIC apply there; peaks are kept only inside their own sector. The final
directions are refined by maximum likelihood on the calibrated manifold itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from polo.array import ArrayDefinition
from polo.localize.doa import (
    DEFAULT_MODEL_ERROR,
    DirectionFix,
    ManifoldTable,
    check_channel,
    checked_subarrays,
    finish_fix,
)
from polo.localize.equivalent_array import CalibratedManifold
from polo.localize.music import (
    count_paths,
    eigen_descending,
    music_spectrum,
    smoothed_covariance,
)
from polo.peaks import find_peaks_1d, parabolic_offset

if TYPE_CHECKING:  # ssde.py builds on this module; the config is only named here
    from polo.localize.ssde import SsdeConfig

# One sector over the whole calibrated span by default: with multipath arriving from every direction, narrow
# sectors leak the sources outside them into the virtual data (measured: mean errors of 9-30 deg with 10-20 deg
# sectors on two coherent paths, 0.003 deg with one sector on an ideal array).
SECTOR_WIDTH_DEG = 150.0
SECTOR_MARGIN_DEG = 2.0
DESIGN_STEP_DEG = 0.25
# A sector's MUSIC peak counts as a path when at least this share of the steering vector's energy lies in the
# signal subspace; sectors without a source still show pseudo-spectrum maxima, far below it.
MIN_SIGNAL_FRACTION = 0.8


@dataclass(frozen=True)
class Sector:
    """One angular sector: its bounds, interpolation matrix and relative interpolation error."""

    lo_rad: float
    hi_rad: float
    mappings: np.ndarray  # (R, N, N), one per truncation rank
    relative_errors: np.ndarray  # (R,)
    noise_gains: np.ndarray  # (R,)
    grid_index: np.ndarray  # indices into the search grid inside this sector

    def best_rank(self, noise_to_signal: float) -> int:
        """Rank index minimising interpolation error power plus amplified noise power, both relative."""
        return int(np.argmin(self.relative_errors**2 + self.noise_gains * noise_to_signal))


def interpolation_matrices(a: np.ndarray, av: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares maps B_r with B_r a ~= av over a sector, one per rank r of a truncated SVD of ``a`` (N, L).

    A sector's manifold has a few strong singular directions and many weak ones; the full-rank least-squares
    B amplifies the weak ones, and the noise with them, by orders of magnitude (measured: noise gain 6000 on
    the default array at rank 11, 1.0 at rank 8). The estimator trades error against noise gain per snapshot.

    Parameters
    ----------
    a
        The calibrated manifold on the sector's design directions, shape (N, L), complex.
    av
        The virtual uniform array on the same directions, shape (N, L), unit modulus.

    Returns
    -------
    maps
        B_r for r = 1..R (R = min(N, L)), shape (R, N, N), complex.
    relative_errors
        ||B_r a - av||_F / ||av||_F, shape (R,).
    noise_gains
        The mean row power of B_r, shape (R,): how much B_r scales white noise power.
    """
    u, sv, vh = np.linalg.svd(a, full_matrices=False)
    norm = np.linalg.norm(av)
    maps, errors, gains = [], [], []
    for rank in range(1, sv.size + 1):
        mapping = (av @ vh[:rank].conj().T / sv[:rank]) @ u[:, :rank].conj().T
        maps.append(mapping)
        errors.append(float(np.linalg.norm(mapping @ a - av) / norm))
        gains.append(float(np.mean(np.sum(np.abs(mapping) ** 2, axis=1))))
    return np.array(maps), np.array(errors), np.array(gains)


class InterpolatedMusic:
    """Spatial smoothing MUSIC on sector-wise interpolated virtual uniform arrays (SSDE's "interpolated" mode).

    Parameters
    ----------
    array
        The array definition: N, the physical spacing (the virtual array's) and the wavenumber.
    manifold
        The calibrated far-field manifold the sectors' maps are designed on.
    config
        SSDE's options (K, grid, search range, model-order cap, refinement, path selection).
    """

    def __init__(self, array: ArrayDefinition, manifold: CalibratedManifold, config: SsdeConfig) -> None:
        n = array.count
        self.n_elements = n
        self.subarrays, self.m = checked_subarrays(n, config)
        self.config = config
        k = array.wavenumber_rad_m
        positions = np.arange(n) * array.spacing_m

        def virtual(theta: np.ndarray) -> np.ndarray:
            return np.exp(1j * k * np.outer(np.sin(theta), positions))

        # The configured search range, within the calibrated span (Ssde clips it there).
        lo_cal = max(config.search_min_deg, float(np.rad2deg(manifold.equivalent.theta_rad[0])))
        hi_cal = min(config.search_max_deg, float(np.rad2deg(manifold.equivalent.theta_rad[-1])))
        self.grid_theta_rad = np.deg2rad(np.arange(lo_cal, hi_cal + 0.5 * config.grid_step_deg, config.grid_step_deg))
        self.steering = virtual(self.grid_theta_rad)[:, : self.m]
        edges = np.arange(lo_cal, hi_cal + 1e-9, SECTOR_WIDTH_DEG)
        if edges[-1] < hi_cal:
            edges = np.append(edges, hi_cal)
        self.sectors: list[Sector] = []
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            design = np.deg2rad(np.arange(lo - SECTOR_MARGIN_DEG, hi + SECTOR_MARGIN_DEG + 1e-9, DESIGN_STEP_DEG))
            a = manifold.vectors(design).T  # (N, L)
            av = virtual(design).T
            maps, errs, gains = interpolation_matrices(a, av)
            inside = np.flatnonzero(
                (self.grid_theta_rad >= np.deg2rad(lo) - 1e-12) & (self.grid_theta_rad <= np.deg2rad(hi) + 1e-12)
            )
            self.sectors.append(Sector(np.deg2rad(lo), np.deg2rad(hi), maps, errs, gains, inside))
        self.table = ManifoldTable.tabulate(manifold.vectors, lo_cal, hi_cal)

    def estimate(self, h: np.ndarray, noise_power: float | None = None) -> DirectionFix:
        """Directions of the paths in one calibrated channel vector.

        Parameters
        ----------
        h
            h^c (eq. 10), shape (N,), complex, finite.
        noise_power
            sigma^2, the per-element noise power of ``h`` (|h|^2 units); None or 0 when unknown.

        Returns
        -------
        The fix: directions in radians from broadside, positive towards +x; ``spectrum`` each sector's MUSIC
        spectrum on its part of the grid (shape (G,)).
        """
        check_channel(h, self.n_elements)
        spectrum = np.zeros(self.grid_theta_rad.size)
        candidates: list[tuple[float, float]] = []
        all_eig = []
        step = self.grid_theta_rad[1] - self.grid_theta_rad[0]
        noise_to_signal = (noise_power or 0.0) / float(np.mean(np.abs(h) ** 2))
        for sector in self.sectors:
            r_best = sector.best_rank(noise_to_signal)
            y = sector.mappings[r_best] @ h
            r = smoothed_covariance(y, self.subarrays)
            eig, vectors = eigen_descending(r)
            all_eig.append(eig)
            # B_s colours and scales the noise: its mean row power is the noise gain of the virtual array.
            n_paths = count_paths(
                eig,
                (noise_power or 0.0) * sector.noise_gains[r_best],
                max(sector.relative_errors[r_best] ** 2, DEFAULT_MODEL_ERROR),
            )
            # Extend the sector by one grid point each side so that a peak on its edge is seen as a maximum.
            lo = max(int(sector.grid_index[0]) - 1, 0)
            hi = min(int(sector.grid_index[-1]) + 2, self.grid_theta_rad.size)
            local = music_spectrum(self.steering[lo:hi], vectors[:, n_paths:])
            spectrum[sector.grid_index] = local[sector.grid_index - lo]
            for p in find_peaks_1d(local, n_paths):
                in_sector = 0 < p < local.size - 1 and sector.grid_index[0] <= lo + p <= sector.grid_index[-1]
                if in_sector and 1.0 - 1.0 / (self.m * local[p]) >= MIN_SIGNAL_FRACTION:
                    theta = self.grid_theta_rad[lo + p] + step * float(
                        parabolic_offset(local[p - 1], local[p], local[p + 1])
                    )
                    candidates.append((theta, float(local[p] / np.max(local))))
        if not candidates:
            candidates.append((float(self.grid_theta_rad[int(np.argmax(spectrum))]), 1.0))
        candidates.sort(key=lambda c: -c[1])
        max_paths = self.m - 1 if self.config.max_paths is None else self.config.max_paths
        theta0 = np.array([c[0] for c in candidates[:max_paths]])
        return finish_fix(h, theta0, self.table, self.config, self.grid_theta_rad, spectrum, np.concatenate(all_eig),
                          noise_power or 0.0)

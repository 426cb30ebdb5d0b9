"""Spatial smoothing direction estimation, SSDE (POLO III-E).

The calibrated channel h^c (eq. 10) is matched against an array model: the equivalent uniform array
(eq. 12-13, mode ``equivalent``, the paper's) or a virtual uniform array obtained by array interpolation
(mode ``interpolated``, :mod:`polo.localize.interpolation`). Spatial smoothing (eq. 16-17) decorrelates the
coherent multipath, MUSIC (eq. 18) finds the path directions, and a maximum-likelihood step on the full
aperture refines them below the grid (:mod:`polo.localize.doa`).

Here: SSDE's options (:class:`SsdeConfig`), smoothing + MUSIC on any shift-invariant model (:class:`SmoothedMusic`,
which the ArrayTrack baseline uses on the nominal array) and the estimator itself (:class:`Ssde`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from polo.array import ArrayDefinition
from polo.calibration.model import CccReference, CimFar
from polo.errors import EstimationError
from polo.localize.doa import (
    DEFAULT_MODEL_ERROR,
    DirectionFix,
    ManifoldTable,
    calibrated_noise_power,
    check_channel,
    checked_subarrays,
    finish_fix,
)
from polo.localize.equivalent_array import CalibratedManifold, EquivalentArray
from polo.localize.interpolation import InterpolatedMusic
from polo.localize.music import count_paths, eigen_descending, music_spectrum, smoothed_covariance
from polo.peaks import find_peaks_1d, parabolic_offset
from polo.sdr.snapshot import ChannelSnapshot

MODES = ("equivalent", "interpolated")
PATH_SELECTIONS = ("strongest", "beamformer")


@dataclass(frozen=True)
class SsdeConfig:
    """SSDE options.

    Attributes
    ----------
    mode
        The array model: "equivalent" (the paper's equivalent uniform array, eq. 12-13) or "interpolated"
        (array interpolation onto a virtual uniform array, for strongly coupled arrays).
    subarrays
        K, the smoothed subarrays; None = the smallest K with K >= (N + 1) / 2 (the paper's condition).
    grid_step_deg
        The MUSIC search grid's step, degrees.
    search_min_deg, search_max_deg
        The searched directions, degrees from broadside (positive towards +x); clipped to the calibrated span.
    max_paths
        A cap on the model order M (None: as the eigenvalues say).
    refine
        Refine MUSIC's directions by maximum likelihood on the full aperture (False: the paper's SSDE).
    path_selection
        Which path is the object's (see the comment below).
    """

    mode: str = "equivalent"
    subarrays: int | None = None
    grid_step_deg: float = 0.1
    # The calibrated span (CIM far, POLO III-D2): beyond it the array model is extrapolated, and a path put
    # there only soaks up model error (measured: spurious endfire paths biasing 2-3 m objects by 2 deg).
    search_min_deg: float = -75.0
    search_max_deg: float = 75.0
    max_paths: int | None = None
    refine: bool = True
    # Which detected path is the object's: "strongest" (the paper's rule: the largest beam power), or
    # "beamformer": the path nearest the full-aperture beamformer's peak, an order-free anchor (see finish_fix).
    path_selection: str = "beamformer"


class SmoothedMusic:
    """Spatial smoothing + MUSIC + refinement over a given shift-invariant subarray model (POLO eq. 16-18).

    Parameters
    ----------
    n_elements
        N, the channel vector's length.
    subarray_steering
        theta (G,) in radians -> the subarray steering vectors, shape (G, m), m = N - K + 1, unit modulus.
    full_manifold
        theta (G,) in radians -> the full-aperture model vectors, shape (G, N), for the refinement.
    config
        The options; ``subarrays`` sets K.
    model_error
        The model's relative misfit power (dimensionless), the floor of the path count.
    """

    def __init__(
        self,
        n_elements: int,
        subarray_steering: Callable[[np.ndarray], np.ndarray],
        full_manifold: Callable[[np.ndarray], np.ndarray],
        config: SsdeConfig,
        model_error: float = DEFAULT_MODEL_ERROR,
    ) -> None:
        self.subarrays, self.m = checked_subarrays(n_elements, config)
        self.n_elements = n_elements
        self.config = config
        self.model_error = model_error
        self.grid_theta_rad = np.deg2rad(
            np.arange(config.search_min_deg, config.search_max_deg + 0.5 * config.grid_step_deg, config.grid_step_deg)
        )
        self.steering = subarray_steering(self.grid_theta_rad)
        self.table = ManifoldTable.tabulate(full_manifold, config.search_min_deg, config.search_max_deg)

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
        The fix: the object's direction and every path's, radians from broadside, positive towards +x, with the
        MUSIC spectrum on the grid (see :class:`polo.localize.doa.DirectionFix`).
        """
        check_channel(h, self.n_elements)
        r = smoothed_covariance(h, self.subarrays)
        eig, vectors = eigen_descending(r)
        n_paths = count_paths(eig, noise_power or 0.0, self.model_error)
        if self.config.max_paths is not None:
            n_paths = min(n_paths, self.config.max_paths)
        spectrum = music_spectrum(self.steering, vectors[:, n_paths:])
        peaks = find_peaks_1d(spectrum, n_paths)
        step = self.grid_theta_rad[1] - self.grid_theta_rad[0]
        inner = np.clip(peaks, 1, spectrum.size - 2)
        theta = self.grid_theta_rad[peaks] + step * parabolic_offset(
            spectrum[inner - 1], spectrum[inner], spectrum[inner + 1]
        ) * (peaks == inner)
        return finish_fix(h, theta, self.table, self.config, self.grid_theta_rad, spectrum, eig, noise_power or 0.0)


class Ssde:
    """SSDE for one array and calibration: CCC (eq. 10), then smoothing + MUSIC on the chosen array model.

    Parameters
    ----------
    array
        The array definition (N elements, spacing, carrier).
    ccc
        The CCC reference h^0 (eq. 10).
    cim_far
        The CIM far model: the calibrated response h_cm(theta_l), shape (L, N), on directions theta_l in radians.
    config
        The options (mode, grid, search range, path selection).
    """

    def __init__(self, array: ArrayDefinition, ccc: CccReference, cim_far: CimFar, config: SsdeConfig = SsdeConfig()):
        if config.mode not in MODES:
            raise EstimationError(f"unknown SSDE mode '{config.mode}'; choose one of {', '.join(MODES)}")
        if config.path_selection not in PATH_SELECTIONS:
            raise EstimationError(f"unknown path selection '{config.path_selection}'; choose one of "
                                  f"{', '.join(PATH_SELECTIONS)}")
        # A geometry-free (plane-wave) far model is given the wavefront of the range SSDE is designed for.
        cim_far = cim_far.with_wavefront(array, ccc)
        # Search only where the array was calibrated: beyond, the model is extrapolated.
        config = replace(
            config,
            search_min_deg=max(config.search_min_deg, float(np.rad2deg(cim_far.theta_rad[0]))),
            search_max_deg=min(config.search_max_deg, float(np.rad2deg(cim_far.theta_rad[-1]))),
        )
        self.array = array
        self.ccc = ccc
        self.config = config
        n = array.count
        self.music: SmoothedMusic | InterpolatedMusic
        self.equivalent = EquivalentArray.fit(cim_far, array.wavelength_m, array.spacing_m)
        if config.mode == "equivalent":
            _, m = checked_subarrays(n, config)
            self.music = SmoothedMusic(
                n,
                lambda t: self.equivalent.steering(t, m),
                lambda t: self.equivalent.steering(t, n),
                config,
                model_error=self.equivalent.model_error,
            )
        else:
            manifold = CalibratedManifold.fit(cim_far, self.equivalent)
            self.music = InterpolatedMusic(array, manifold, config)

    def estimate(self, snapshot: ChannelSnapshot) -> DirectionFix:
        """Direction of the object in one snapshot.

        Parameters
        ----------
        snapshot
            The TCE channel h (N,) with its per-element noise std, as the receiver measured it.

        Returns
        -------
        The fix: ``theta_rad``, the object's direction in radians from broadside, positive towards +x, and every
        path's (``paths_theta_rad``, shape (M,)), with MUSIC's spectrum on its grid (shape (G,)).
        """
        hc = self.ccc.calibrate(snapshot)
        return self.music.estimate(hc, calibrated_noise_power(snapshot, self.ccc))

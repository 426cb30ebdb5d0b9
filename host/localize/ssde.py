"""Spatial smoothing direction estimation, SSDE (POLO III-E).

The calibrated channel h^c (eq. 10) is matched against an array model: the equivalent uniform array
(eq. 12-13, mode ``equivalent``, the paper's) or a virtual uniform array obtained by array interpolation
(mode ``interpolated``, :mod:`polo.localize.interpolation`). Spatial smoothing (eq. 16-17) decorrelates the
coherent multipath, MUSIC (eq. 18) finds the path directions, and a maximum-likelihood step on the full
aperture refines them below the grid (:mod:`polo.localize.doa`).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from polo.array import ArrayDefinition
from polo.calibration.model import CccReference, CimFar
from polo.errors import EstimationError
from polo.localize.doa import DirectionFix, SmoothedMusic, SsdeConfig, calibrated_noise_power, checked_subarrays
from polo.localize.equivalent_array import CalibratedManifold, EquivalentArray
from polo.localize.interpolation import InterpolatedMusic
from polo.sdr.snapshot import ChannelSnapshot

MODES = ("equivalent", "interpolated")
PATH_SELECTIONS = ("strongest", "beamformer")


class Ssde:
    """SSDE for one array and calibration: CCC (eq. 10), then smoothing + MUSIC on the chosen array model."""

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
        """Direction of the object in ``snapshot`` (radians from broadside, positive towards +x)."""
        hc = self.ccc.calibrate(snapshot)
        return self.music.estimate(hc, calibrated_noise_power(snapshot, self.ccc))

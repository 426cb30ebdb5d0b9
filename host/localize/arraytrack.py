"""ArrayTrack baseline (Xiong & Jamieson, NSDI 2013) as POLO section V applies it: spatial-smoothing MUSIC on
the nominal uniform array, with CCC but no coupling model. Same smoothing, order selection and refinement as
SSDE, so the comparison isolates the coupling model."""

from __future__ import annotations

import numpy as np

from polo.array import ArrayDefinition
from polo.calibration.model import CccReference
from polo.localize.doa import DirectionFix, calibrated_noise_power, checked_subarrays
from polo.localize.ssde import SmoothedMusic, SsdeConfig
from polo.sdr.snapshot import ChannelSnapshot


class ArrayTrack:
    """ArrayTrack for one array and CCC reference.

    Parameters
    ----------
    array
        The array definition: its nominal spacing d and wavenumber k give the steering exp(j k d i sin theta).
    ccc
        The CCC reference h^0 (eq. 10).
    config
        SSDE's options for the shared machinery; the paper's rule (the strongest path) by default.
    """

    def __init__(self, array: ArrayDefinition, ccc: CccReference,
                 config: SsdeConfig = SsdeConfig(path_selection="strongest")):
        self.ccc = ccc
        n = array.count
        _, m = checked_subarrays(n, config)
        kd = array.wavenumber_rad_m * array.spacing_m

        def nominal(theta: np.ndarray, size: int) -> np.ndarray:
            return np.exp(1j * kd * np.outer(np.sin(theta), np.arange(size)))

        self.music = SmoothedMusic(n, lambda t: nominal(t, m), lambda t: nominal(t, n), config)

    def estimate(self, snapshot: ChannelSnapshot) -> DirectionFix:
        """Direction of the object in one snapshot.

        Parameters
        ----------
        snapshot
            The TCE channel h (N,) with its per-element noise std.

        Returns
        -------
        The fix: directions in radians from broadside, positive towards +x (see :class:`DirectionFix`).
        """
        hc = self.ccc.calibrate(snapshot)
        return self.music.estimate(hc, calibrated_noise_power(snapshot, self.ccc))

"""The hologram baseline (Tagoram / MobiTagbot style) on relative phase, per channel.

For every cell i and channel n, the reads on n are matched against the theoretical relative phase of a tag
at i: H_n(i) = |sum_{m on n} exp(j (Phi(m, i) - (phi_m - phi_ref(m))))| (PEC eq. 12 without the AoA term).
Channels carry different reader offsets, so their holograms add in magnitude: H(i) = sum_n H_n(i) / M. The
tag is at the maximum. No AoA calibration and no aperture error compensation: the odometry is taken as is.
"""

from __future__ import annotations

import numpy as np

from polo.sar.aoa import PhaseResponse
from polo.sar.aperture import Aperture, Zone
from polo.sar.fix import SarFix, make_fix
from polo.sar.kernels import measurement_matrix

_IDENTITY = PhaseResponse()


def hologram(aperture: Aperture, zone: Zone) -> np.ndarray:
    """H (P, Q) on the zone grid, in [0, 1]."""
    antenna = aperture.to_path_frame(aperture.positions_m)
    a = measurement_matrix(antenna, aperture.wavenumber_rad_m, aperture.reference, zone.cells(), _IDENTITY)
    matched = aperture.relative_signal[:, None].conj() * a
    groups = np.unique(aperture.reference)
    per_channel = (aperture.reference[None, :] == groups[:, None]).astype(float) @ matched
    return (np.abs(per_channel).sum(axis=0) / aperture.size).reshape(zone.shape)


def locate_hologram(aperture: Aperture, zone: Zone) -> SarFix:
    image = hologram(aperture, zone)
    cell = int(np.argmax(image))
    return make_fix(aperture, zone, aperture.to_path_frame(aperture.positions_m), cell, _IDENTITY, "hologram",
                    image)

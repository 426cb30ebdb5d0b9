"""The hologram baseline (Tagoram / MobiTagbot style) on relative phase, per channel.

For every cell i and channel n, the reads on n are matched against the theoretical relative phase of a tag
at i: H_n(i) = |sum_{m on n} exp(j (Phi(m, i) - (phi_m - phi_ref(m))))| (PEC eq. 12; eq. 13 with an AoA
response). Channels carry different reader offsets, so their holograms add in magnitude: H(i) = sum_n H_n(i) / M.
The tag is at the maximum. The baseline takes no AoA calibration and no aperture error compensation: the
odometry is taken as is.
"""

from __future__ import annotations

import numpy as np

from polo.sar.aoa import PhaseResponse
from polo.sar.aperture import Aperture, Zone
from polo.sar.fix import SarFix, make_fix
from polo.sar.kernels import per_channel_hologram

_IDENTITY = PhaseResponse()


def hologram_cells(aperture: Aperture, cells_m: np.ndarray, response: PhaseResponse = _IDENTITY) -> np.ndarray:
    """H (C,) in [0, 1] on arbitrary cells (C, 2) in the antenna positions' frame (so that several apertures'
    maps share one grid, ISAR-SAR eq. 12), theta measured from the aperture's direction of motion."""
    return per_channel_hologram(aperture.to_path_frame(aperture.positions_m), aperture.wavenumber_rad_m,
                                aperture.reference, aperture.phase_rad - aperture.phase_rad[aperture.reference],
                                aperture.to_path_frame(cells_m), response)


def hologram(aperture: Aperture, zone: Zone) -> np.ndarray:
    """H (P, Q) on the zone grid, in [0, 1]."""
    return per_channel_hologram(aperture.to_path_frame(aperture.positions_m), aperture.wavenumber_rad_m,
                                aperture.reference, aperture.phase_rad - aperture.phase_rad[aperture.reference],
                                zone.cells(), _IDENTITY).reshape(zone.shape)


def locate_hologram(aperture: Aperture, zone: Zone) -> SarFix:
    image = hologram(aperture, zone)
    cell = int(np.argmax(image))
    return make_fix(aperture, zone, aperture.to_path_frame(aperture.positions_m), cell, _IDENTITY, "hologram",
                    image)

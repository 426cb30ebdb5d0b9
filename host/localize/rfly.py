"""RFly baseline (Ma et al., SIGCOMM 2017) as POLO section V applies it: a location hologram on the nominal
array geometry, P(x, y) = |sum_i exp(j [phase(h_i^c) + k L_OT(i, x, y)])| / N (phases only, as NRP), with CCC
but no coupling model."""

from __future__ import annotations

import numpy as np

from polo.array import ArrayDefinition, paper_to_world
from polo.calibration.model import CccReference, CimNear
from polo.localize.nrp import LocationFix, grid_peak, unit_phasors
from polo.sdr.snapshot import ChannelSnapshot

COARSE_STEP_M = 0.01
FINE_STEP_M = 0.001
FINE_HALF_WIDTH_M = 0.015


class RFly:
    """Hologram over the near-range area of the calibration's reference grid, scanned at ``COARSE_STEP_M``,
    then at ``FINE_STEP_M`` within ``FINE_HALF_WIDTH_M`` of the coarse peak.

    Parameters
    ----------
    array
        The array definition (nominal element positions, carrier).
    ccc
        The CCC reference h^0 (eq. 10).
    cim_near
        The CIM near model; only its grid's extent (measured rows) is used, never its coupling.
    """

    def __init__(self, array: ArrayDefinition, ccc: CccReference, cim_near: CimNear):
        self.array = array
        self.ccc = ccc
        valid_x = cim_near.x_m[np.any(cim_near.valid, axis=1)]
        xs = np.arange(valid_x[0], cim_near.x_m[-1] + 1e-9, COARSE_STEP_M)
        ys = np.arange(cim_near.y_m[0], cim_near.y_m[-1] + 1e-9, COARSE_STEP_M)
        self.gx, self.gy = np.meshgrid(xs, ys, indexing="ij")
        self.coarse_conj = array.ideal_channel(paper_to_world(self.gx, self.gy)).conj()

    def _hologram(self, z: np.ndarray, ideal_conj: np.ndarray) -> np.ndarray:
        return np.abs(ideal_conj @ z) / z.size

    def estimate(self, snapshot: ChannelSnapshot) -> LocationFix:
        """Position of the object in one snapshot.

        Parameters
        ----------
        snapshot
            The TCE channel h (N,).

        Returns
        -------
        The fix: ``array_xy_m`` in the array frame (metres, shape (2,)); ``gamma`` is the coarse hologram on
        RFly's own grid, ``reference_m`` its coarse peak (paper frame).
        """
        hc = self.ccc.calibrate(snapshot)
        z = unit_phasors(hc)
        coarse = self._hologram(z, self.coarse_conj)
        i, j = np.unravel_index(int(np.argmax(coarse)), coarse.shape)
        off = np.arange(-FINE_HALF_WIDTH_M, FINE_HALF_WIDTH_M + 0.5 * FINE_STEP_M, FINE_STEP_M)
        fx, fy = np.meshgrid(self.gx[i, j] + off, self.gy[i, j] + off, indexing="ij")
        fine = self._hologram(z, self.array.ideal_channel(paper_to_world(fx, fy)).conj())
        x_hat, y_hat, peak = grid_peak(fine, fx, fy, FINE_STEP_M)
        return LocationFix(x_hat, y_hat, (float(self.gx[i, j]), float(self.gy[i, j])), peak, coarse)

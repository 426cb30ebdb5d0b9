"""Near-range positioning, NRP (POLO III-F): reference-point search, coupling elimination, location spectrum.

Positions are in the paper's near-range frame (Fig. 11b): ``x`` away from the array, ``y`` along it.
Phases follow the e^{-jkr} convention of the emulator and the receiver, so the "ideal channel phase"
2 pi L_OT / lambda of eq. (21-22) is written here as the phasor exp(-j k L_OT).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from polo.array import ArrayDefinition
from polo.calibration.model import CccReference, CimNear
from polo.localize.music import parabolic_offset
from polo.sdr.snapshot import ChannelSnapshot


@dataclass(frozen=True)
class NrpConfig:
    """``window_m``: half-width of the fine search around each candidate reference point (the paper's region is
    one grid cell, 5 cm); ``candidates``: how many of the most similar reference points are examined."""

    fine_step_m: float = 0.002
    window_m: float = 0.05
    candidates: int = 3


@dataclass(frozen=True)
class LocationFix:
    """One NRP result in the paper frame (metres)."""

    x_m: float
    y_m: float
    reference_m: tuple[float, float]
    peak: float
    gamma: np.ndarray
    flags: tuple[str, ...] = field(default=())

    @property
    def world_xy_m(self) -> np.ndarray:
        return np.array([self.y_m, self.x_m])


def unit_phasors(h: np.ndarray) -> np.ndarray:
    """exp(j phase(h)), the only part of h^c that Gamma and P_L use."""
    mag = np.abs(h)
    return np.where(mag > 0, h / np.where(mag > 0, mag, 1.0), 1.0)


def to_world(x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
    """Paper near-range frame (x away, y along) to world (x along, y broadside), shape (..., 2)."""
    return np.stack([np.asarray(y_m), np.asarray(x_m)], axis=-1)


class Nrp:
    """NRP for one array and calibration."""

    def __init__(self, array: ArrayDefinition, ccc: CccReference, cim_near: CimNear, config: NrpConfig = NrpConfig()):
        self.array = array
        self.ccc = ccc
        self.cim = cim_near
        self.config = config
        ideal = array.ideal_channel(cim_near.points_world_m)  # (Gx, Gy, N)
        cm = unit_phasors(cim_near.h)
        # eq. (21) as phasors: exp(j phi_delta) = exp(j phi_cm) / exp(j ideal)
        self.delta = cm * ideal.conj()
        self.cm_conj = cm.conj().reshape(-1, array.count)
        offsets = np.arange(-config.window_m, config.window_m + 0.5 * config.fine_step_m, config.fine_step_m)
        self.offsets_m = offsets

    def similarity(self, hc: np.ndarray) -> np.ndarray:
        """Gamma(x_l, y_l) (POLO eq. 19) for a calibrated channel ``hc`` (N,); invalid points are 0."""
        z = unit_phasors(hc)
        gamma = np.abs(self.cm_conj @ z).reshape(self.cim.valid.shape) / self.array.count
        return np.where(self.cim.valid, gamma, 0.0)

    def estimate(self, snapshot: ChannelSnapshot) -> LocationFix:
        return self.estimate_calibrated(self.ccc.apply(snapshot.h))

    def estimate_calibrated(self, hc: np.ndarray) -> LocationFix:
        """Eq. (19)-(23) on one calibrated channel vector."""
        gamma = self.similarity(hc)
        z = unit_phasors(hc)
        flat = np.argsort(gamma, axis=None)[::-1][: self.config.candidates]
        best: tuple[float, float, float, tuple[float, float]] | None = None
        xx, yy = np.meshgrid(self.offsets_m, self.offsets_m, indexing="ij")
        for f in flat:
            ix, iy = np.unravel_index(f, gamma.shape)
            x_l, y_l = float(self.cim.x_m[ix]), float(self.cim.y_m[iy])
            corrected = z * self.delta[ix, iy].conj()  # phi_c - phi_delta
            gx, gy = x_l + xx, y_l + yy
            ideal = self.array.ideal_channel(to_world(gx, gy))  # (W, W, N)
            spectrum = np.abs(ideal.conj() @ corrected) / self.array.count  # eq. (22)
            i, j = np.unravel_index(int(np.argmax(spectrum)), spectrum.shape)
            x_hat, y_hat = float(gx[i, j]), float(gy[i, j])
            step = self.config.fine_step_m
            if 0 < i < spectrum.shape[0] - 1:
                x_hat += step * float(parabolic_offset(spectrum[i - 1, j], spectrum[i, j], spectrum[i + 1, j]))
            if 0 < j < spectrum.shape[1] - 1:
                y_hat += step * float(parabolic_offset(spectrum[i, j - 1], spectrum[i, j], spectrum[i, j + 1]))
            peak = float(spectrum[i, j])
            if best is None or peak > best[2]:
                best = (x_hat, y_hat, peak, (x_l, y_l))
        assert best is not None
        flags: list[str] = []
        xs, ys = self.cim.x_m, self.cim.y_m
        if not (xs[0] <= best[0] <= xs[-1] and ys[0] <= best[1] <= ys[-1]):
            flags.append("outside_near_model")
        if best[2] < 0.9:
            flags.append("low_confidence")
        return LocationFix(best[0], best[1], best[3], best[2], gamma, tuple(flags))

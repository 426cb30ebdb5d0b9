"""Calibration models of the POLO locator: CCC reference and the CIM far and near models (POLO III-C, III-D).

Arrays use the array frame of :mod:`polo.array`; the near model's grid is in the paper's near-range frame
(Fig. 11b): ``x`` away from the array (world y), ``y`` along the array (world x).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from polo.array import paper_to_world
from polo.errors import EstimationError
from polo.sdr.snapshot import ChannelSnapshot


@dataclass(frozen=True)
class CccReference:
    """CCC reference h_hat_i^0 (POLO eq. 9): the object at 0 deg, in the far range, outdoors."""

    h0: np.ndarray  # (N,) complex
    distance_m: float

    def apply(self, h: np.ndarray) -> np.ndarray:
        """Calibrated channel h_i^c = h_hat_i / h_hat_i^0 (POLO eq. 10), for h of shape (..., N)."""
        h = np.asarray(h)
        if h.shape[-1] != self.h0.shape[0]:
            raise EstimationError(
                f"channel vector has {h.shape[-1]} elements, the calibration {self.h0.shape[0]}; "
                "use the calibration made for this array"
            )
        if not np.all(np.isfinite(h)):
            raise EstimationError("channel vector contains NaN or inf; discard this snapshot and measure again")
        return h / self.h0

    def calibrate(self, snapshot: ChannelSnapshot) -> np.ndarray:
        """h^c of a snapshot; a snapshot the receiver marked invalid, or one without a noise estimate or signal,
        is refused rather than turned into a fix (an all-zero h would look like the 0-degree reference)."""
        if "invalid" in snapshot.flags:
            reason = ", ".join(snapshot.flags)
        elif not np.all(np.isfinite(snapshot.h)):
            reason = "channel vector contains NaN or inf"
        elif not np.all(np.isfinite(snapshot.noise_std)):
            reason = "no noise estimate"
        elif not np.any(snapshot.h):
            reason = "no signal"
        else:
            return self.apply(snapshot.h)
        raise EstimationError(f"snapshot of {snapshot.epc} is unusable ({reason}); discard it and measure again")


@dataclass(frozen=True)
class CimFar:
    """Far-range coupling impact model h_cm^alpha(i, theta_l) (POLO III-D2), CCC-calibrated."""

    theta_rad: np.ndarray  # (L,), increasing
    h: np.ndarray  # (L, N) complex
    distance_m: float

    @property
    def phase_rad(self) -> np.ndarray:
        return np.angle(self.h)


@dataclass(frozen=True)
class CimNear:
    """Near-range coupling impact model h_cm^beta(i, x_l, y_l) on the reference grid (POLO III-D2).

    ``valid`` marks the reference points a tag can occupy: points closer to the array than its dipoles'
    reach cannot be measured and are excluded from every search.
    """

    x_m: np.ndarray  # (Gx,) paper frame, away from the array
    y_m: np.ndarray  # (Gy,) paper frame, along the array
    h: np.ndarray  # (Gx, Gy, N) complex
    valid: np.ndarray  # (Gx, Gy) bool

    @property
    def points_world_m(self) -> np.ndarray:
        """Reference points in the world frame (x along the array, y broadside), shape (Gx, Gy, 2)."""
        xx, yy = np.meshgrid(self.x_m, self.y_m, indexing="ij")
        return paper_to_world(xx, yy)


@dataclass(frozen=True)
class NearFarRule:
    """Near/far decision (POLO III-G): near when more than ``count_threshold`` reference points have
    similarity Gamma above ``gamma_level``. The threshold is chosen from calibration data."""

    gamma_level: float
    count_threshold: float
    training_accuracy: float

    def is_near(self, gamma: np.ndarray) -> bool:
        return bool(np.count_nonzero(gamma > self.gamma_level) > self.count_threshold)


@dataclass(frozen=True)
class CalibrationMetadata:
    """What a calibration file says about itself."""

    array_name: str
    array_sha256: str
    frequency_hz: float
    n_elements: int
    packets: int
    created_utc: str
    software_version: str
    scene: str
    method: str


@dataclass(frozen=True)
class Calibration:
    """Everything the localizers need from the one-time outdoor calibration."""

    metadata: CalibrationMetadata
    ccc: CccReference
    cim_far: CimFar
    cim_near: CimNear
    near_far: NearFarRule

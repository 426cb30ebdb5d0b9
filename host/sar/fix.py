"""A synthetic-aperture position fix with its uncertainty and confidence flags.

Uncertainty: the Gauss-Newton covariance of the position at the estimate, sigma^2 (J^T J)^-1, with J the
gradient of the relative phase Phi(m, .) (PEC eq. 13) with respect to the tag position and sigma the rms phase
residual of the fit; plus the grid's own quantisation (spacing^2 / 12). It is the local precision; the
flags say when the estimate itself is doubtful (a short aperture, few reads, an incoherent fit, a peak on the
zone's border).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from polo.sar.aoa import PhaseResponse
from polo.sar.aperture import Aperture, Zone
from polo.sar.model import psi_gradient

# A fit whose phases agree less than this (|mean of exp(j residual)|) is no better than a ~1.2 rad rms
# scatter: the peak may be a sidelobe or a multipath ghost.
MIN_COHERENCE = 0.5
MIN_CONFIDENT_READS = 8
PHASE_SIGMA_FLOOR_RAD = 0.02


@dataclass(frozen=True)
class SarFix:
    """One tag's position: ``position_m`` (2,) and ``covariance_m2`` (2, 2) in the odometry frame,
    ``lateral_radial_m`` in the path frame (from the first read), the fit's coherence in [0, 1], and why it
    is low-confidence (empty when confident). ``image`` is |r| (PEC) or the hologram on the zone grid."""

    epc: str
    method: str
    position_m: np.ndarray
    covariance_m2: np.ndarray
    lateral_radial_m: np.ndarray
    reads: int
    channels: int
    aperture_m: float
    coherence: float
    reasons: tuple[str, ...] = ()
    image: np.ndarray | None = field(default=None, compare=False, repr=False)
    aperture_error_m: np.ndarray | None = field(default=None, compare=False, repr=False)

    @property
    def low_confidence(self) -> bool:
        return bool(self.reasons)

    def to_json(self) -> dict:
        sd = np.sqrt(np.clip(np.diag(self.covariance_m2), 0.0, None))
        return {"epc": self.epc, "method": self.method,
                "x_m": float(self.position_m[0]), "y_m": float(self.position_m[1]),
                "sigma_x_m": float(sd[0]), "sigma_y_m": float(sd[1]),
                "cov_xy_m2": float(self.covariance_m2[0, 1]),
                "reads": self.reads, "channels": self.channels, "aperture_m": round(self.aperture_m, 4),
                "coherence": round(self.coherence, 4), "low_confidence": self.low_confidence,
                "reasons": list(self.reasons)}


def make_fix(aperture: Aperture, zone: Zone, antenna_m: np.ndarray, cell: int, response: PhaseResponse,
             method: str, image: np.ndarray, error_m: np.ndarray | None = None) -> SarFix:
    """The fix at zone cell ``cell`` with antenna positions ``antenna_m`` (path frame, compensated)."""
    point = zone.cells()[cell]
    value, grad = psi_gradient(antenna_m, aperture.wavenumber_rad_m, point[None, :], response)
    ref = aperture.reference
    phi = value[:, 0] - value[ref, 0]
    # d Phi / d tag = -(d psi / d antenna) for both the read and its reference
    jac = -(grad[:, 0] - grad[ref, 0])
    residual = np.angle(aperture.relative_signal * np.exp(1j * phi))
    informative = ref != np.arange(aperture.size)
    coherence = float(np.abs(np.mean(np.exp(1j * residual[informative])))) if informative.any() else 0.0
    dof = max(int(informative.sum()) - 2, 1)
    sigma = max(float(np.sqrt(np.sum(residual[informative] ** 2) / dof)), PHASE_SIGMA_FLOOR_RAD)
    spacing = np.array([_spacing(zone.lateral_m), _spacing(zone.radial_m)])
    info = jac.T @ jac
    if np.linalg.cond(info) < 1e12:
        cov_path = sigma**2 * np.linalg.inv(info)
    else:
        cov_path = np.diag([np.inf, np.inf])
    cov_path = cov_path + np.diag(spacing**2 / 12.0)
    rot = np.stack([aperture.direction, aperture.normal], axis=-1)
    reasons = []
    wavelength = aperture.wavelength_m
    if aperture.length_m < wavelength:
        reasons.append(f"aperture {aperture.length_m:.3f} m is shorter than a wavelength ({wavelength:.3f} m)")
    if aperture.size < MIN_CONFIDENT_READS:
        reasons.append(f"only {aperture.size} usable reads (fewer than {MIN_CONFIDENT_READS})")
    if coherence < MIN_COHERENCE:
        reasons.append(f"phases fit poorly (coherence {coherence:.2f} < {MIN_COHERENCE})")
    row, col = divmod(cell, zone.lateral_m.size)
    if row in (0, zone.radial_m.size - 1) or col in (0, zone.lateral_m.size - 1):
        reasons.append("the peak lies on the search zone's border; widen the zone")
    return SarFix(epc=aperture.epc, method=method, position_m=aperture.from_path_frame(point),
                  covariance_m2=rot @ cov_path @ rot.T, lateral_radial_m=point, reads=aperture.size,
                  channels=aperture.channels, aperture_m=aperture.length_m, coherence=coherence,
                  reasons=tuple(reasons), image=image.reshape(zone.shape), aperture_error_m=error_m)


def _spacing(axis: np.ndarray) -> float:
    return float(np.mean(np.diff(axis))) if axis.size > 1 else 0.0

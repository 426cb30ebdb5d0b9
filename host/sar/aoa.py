"""The reader antenna's AoA phase response p(theta) (PEC eq. 13, Fig. 4) and its measurement.

A real antenna's phase centre moves with the direction it radiates to, so the reported phase carries an
offset that depends on the angle of arrival. PEC measures it once: a static tag, the antenna moved along a
line past it on one fixed channel; the reported phase minus the propagation phase 4 pi d / lambda is the
antenna and tag constants plus p(theta). Unwrapped along the path and referenced to broadside, a polynomial
fit of it is p(theta). theta is PEC's angle between the direction of motion and the ray to the tag
(0 .. pi, broadside pi/2).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from polo.array import SPEED_OF_LIGHT_M_S
from polo.calibration.fileformat import write_atomically
from polo.errors import PoloError

FORMAT = "polo.sar.aoa-response"


@dataclass(frozen=True)
class PhaseResponse:
    """p(theta) = sum_k coef[k] (theta - pi/2)^k for theta in [theta_min, theta_max], held at the edge values
    outside the measured range (an extrapolated polynomial would invent a response)."""

    coefficients: tuple[float, ...] = ()
    theta_min_rad: float = 0.0
    theta_max_rad: float = np.pi

    @property
    def is_identity(self) -> bool:
        return not any(self.coefficients)

    @cached_property
    def _coef(self) -> np.ndarray:
        return np.asarray(self.coefficients or (0.0,), dtype=float)

    @cached_property
    def _slope_coef(self) -> np.ndarray:
        return np.polynomial.polynomial.polyder(self._coef)

    def __call__(self, theta_rad: np.ndarray) -> np.ndarray:
        u = np.clip(theta_rad, self.theta_min_rad, self.theta_max_rad) - np.pi / 2
        return np.polynomial.polynomial.polyval(u, self._coef)

    def derivative(self, theta_rad: np.ndarray) -> np.ndarray:
        """dp/dtheta (zero outside the measured range, where p is held constant)."""
        inside = (theta_rad > self.theta_min_rad) & (theta_rad < self.theta_max_rad)
        return np.where(inside, np.polynomial.polynomial.polyval(theta_rad - np.pi / 2, self._slope_coef), 0.0)

    def to_json(self) -> str:
        return json.dumps({"format": FORMAT, "version": 1, "coefficients": list(self.coefficients),
                           "theta_min_rad": self.theta_min_rad, "theta_max_rad": self.theta_max_rad})


def save_response(path: str | Path, response: PhaseResponse) -> Path:
    return write_atomically(path, (response.to_json() + "\n").encode())


def load_response(path: str | Path) -> PhaseResponse:
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise PoloError(f"{path}: no such AoA response file; measure one with `polo sar calibrate-aoa`") from None
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise PoloError(f"{path}: not an AoA response file (not JSON); measure one with `polo sar calibrate-aoa`"
                        ) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise PoloError(f"{path}: not an AoA response file; measure one with `polo sar calibrate-aoa`")
    try:
        coef = tuple(float(c) for c in doc["coefficients"])
        lo, hi = float(doc["theta_min_rad"]), float(doc["theta_max_rad"])
    except (KeyError, TypeError, ValueError):
        raise PoloError(f"{path}: AoA response file is incomplete; measure it again") from None
    if not (np.all(np.isfinite(coef)) and 0.0 <= lo < hi <= np.pi):
        raise PoloError(f"{path}: AoA response values out of range; measure it again")
    return PhaseResponse(coef, lo, hi)


def aoa_rad(antenna_m: np.ndarray, target_m: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """theta between the direction of motion (unit (2,)) and the ray antenna -> target; broadcasts (..., 2)."""
    ray = target_m - antenna_m
    along = ray @ direction
    return np.arctan2(np.abs(ray @ np.array([-direction[1], direction[0]])), along)


def fit_response(positions_m: np.ndarray, phase_rad: np.ndarray, channel_hz: float, tag_m: np.ndarray,
                 *, degree: int = 4) -> PhaseResponse:
    """PEC's measurement of p(theta): reads of one static tag at a known position ``tag_m`` (2,) on one
    channel, the antenna at ``positions_m`` (M, 2) along a straight line (known accurately, e.g. a linear
    guide). The reads must be dense enough that the residual phase moves less than pi between neighbours."""
    positions_m = np.asarray(positions_m, dtype=float)
    if positions_m.shape[0] < degree + 2:
        raise PoloError(f"AoA calibration needs at least {degree + 2} reads; it has {positions_m.shape[0]}")
    direction = positions_m[-1] - positions_m[0]
    length = float(np.linalg.norm(direction))
    if length <= 0.0:
        raise PoloError("AoA calibration needs the antenna to move along a line; all positions are equal")
    direction = direction / length
    k = 2.0 * np.pi * channel_hz / SPEED_OF_LIGHT_M_S
    d = np.linalg.norm(positions_m - tag_m, axis=-1)
    theta = aoa_rad(positions_m, np.asarray(tag_m, dtype=float), direction)
    order = np.argsort(theta)
    residual = np.unwrap((np.asarray(phase_rad) - 2.0 * k * d)[order])
    theta = theta[order]
    fit = np.polynomial.Polynomial.fit(theta - np.pi / 2, residual, degree).convert()
    # the constants (reader, tag) are whatever p(pi/2) is: reference the response to broadside
    coef = fit.coef.copy()
    coef[0] = 0.0
    return PhaseResponse(tuple(float(c) for c in coef), float(theta[0]), float(theta[-1]))

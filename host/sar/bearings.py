"""Bearings from POLO's per-element channels when the locator rides on the reader antenna's support.

Each snapshot of a tag (TCE, POLO eq. 6-8) goes through the calibrated far-range pipeline (CCC, equivalent
array, SSDE: POLO eq. 9-17, `polo.localize.locator.Locator.direction`) to a direction theta in the array's frame
(from broadside, positive towards the array's +x). With the antenna's boresight beta (the log's heading, rad from
the world's +x) the world direction from the antenna to the tag is alpha = beta - theta. A bearing constrains the
tag to a ray from the antenna's pose of that moment: unlike a phase, which repeats every half wavelength and which
a strong reflection can mimic, it has one basin, so it decides between SAR's ambiguous peaks.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from polo.localize.locator import Locator
from polo.protocol.phase_reports import PhaseReports
from polo.sdr.snapshot import ChannelSnapshot

# SSDE is calibrated over +-75 deg (`polo.calibration.plan.CalibrationPlan`); a fix at its edge is the arc's end,
# not a direction.
MAX_THETA_RAD = np.deg2rad(70.0)


@dataclass(frozen=True)
class Bearings:
    """Bearings (M,): the tag, the time (s, the phase log's clock), theta (rad, array frame) and the antenna's
    boresight (rad from the world's +x) of each."""

    epc: np.ndarray
    t_s: np.ndarray
    theta_rad: np.ndarray
    boresight_rad: np.ndarray

    def __len__(self) -> int:
        return int(self.t_s.size)

    def select(self, mask: np.ndarray) -> Bearings:
        return Bearings(self.epc[mask], self.t_s[mask], self.theta_rad[mask], self.boresight_rad[mask])

    @property
    def world_rad(self) -> np.ndarray:
        """alpha = beta - theta: the direction from the antenna to the tag, rad from the world's +x."""
        return self.boresight_rad - self.theta_rad


def predicted_theta_rad(antenna_m: np.ndarray, tags_m: np.ndarray, boresight_rad: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """theta = beta - atan2(dy, dx) (M,) for antenna (M, 2) to tag (M, 2), and d theta / d tag (M, 2) (the
    gradient with respect to the antenna is its negative)."""
    d = tags_m - antenna_m
    rho2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
    theta = np.angle(np.exp(1j * (boresight_rad - np.arctan2(d[:, 1], d[:, 0]))))
    return theta, np.stack([d[:, 1], -d[:, 0]], axis=-1) / rho2[:, None]


def bearings_from_snapshots(snapshots: Iterable[ChannelSnapshot], locator: Locator, reports: PhaseReports,
                            max_theta_rad: float = MAX_THETA_RAD) -> Bearings:
    """SSDE's direction of every valid snapshot within +-``max_theta_rad`` of broadside, with the boresight of
    the phase log's nearest read (the robot's declared heading)."""
    epc, t, theta = [], [], []
    for s in snapshots:
        if not s.valid:
            continue
        fix = locator.direction(s)
        if abs(fix.theta_rad) <= max_theta_rad:
            epc.append(s.epc)
            t.append(s.time_s)
            theta.append(fix.theta_rad)
    t_s = np.asarray(t, dtype=float)
    if len(reports):
        nearest = np.clip(np.searchsorted(reports.t_s, t_s), 0, len(reports) - 1)
        boresight = reports.heading_rad[nearest]
    else:
        boresight = np.full(t_s.size, np.nan)
    keep = np.isfinite(boresight)
    return Bearings(np.asarray(epc, dtype=str)[keep], t_s[keep], np.asarray(theta, dtype=float)[keep],
                    boresight[keep])


def cauchy_residual(r: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """g(r) = c sgn(r) sqrt(log(1 + (r / c)^2)) and g'(r): squared, the Cauchy loss, so a bearing a reflection
    turned pulls with a bounded force; g(r) ~ r for |r| << c."""
    z = (r / scale) ** 2
    root = np.sqrt(np.log1p(z))
    g = scale * np.sign(r) * root
    safe = np.where(root > 1e-9, root, 1.0)
    slope = np.where(root > 1e-9, np.abs(r) / (scale * safe * (1.0 + z)), 1.0)
    return g, slope


def triangulate(antenna_m: np.ndarray, world_rad: np.ndarray, scale_m: float = 0.05, iterations: int = 5
                ) -> np.ndarray:
    """The point (2,) nearest all rays from ``antenna_m`` (M, 2) along ``world_rad`` (M,) in the Cauchy sense
    (perpendicular distances, scale ``scale_m``), by iteratively reweighted least squares."""
    n = np.stack([-np.sin(world_rad), np.cos(world_rad)], axis=-1)
    offset = np.einsum("ij,ij->i", n, antenna_m)
    weight = np.ones(world_rad.size)
    point = np.zeros(2)
    for _ in range(iterations):
        a = np.einsum("i,ij,ik->jk", weight, n, n)
        point = np.linalg.solve(a + 1e-9 * np.eye(2), np.einsum("i,ij,i->j", weight, n, offset))
        weight = 1.0 / (1.0 + ((n @ point - offset) / scale_m) ** 2)
    return point

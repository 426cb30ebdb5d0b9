"""Bearing fusion beyond the paper: far-range directions taken from several robot poses along the path,
triangulated into a 2-D world position with a covariance.

POLO only follows the single-shot direction (III-E); a robot that has moved has seen the object from several
places, and the rays from those poses cross at the object. Each bearing is weighted by its own uncertainty
(`polo.localize.uncertainty`) plus the odometry's: a heading error turns the ray, a position error moves it
sideways by its component across the ray, which at range r is an angle of (u_perp . dp) / r. The fit is a
weighted nonlinear least squares with a robust loss; bearings whose normalised residual stays beyond the gate
(reflections, POLO's NLOS paths, whose image sources lie elsewhere) are dropped one at a time and the rest refit.

Bearings are world angles measured like the array's directions: from +y towards +x, so the unit ray is
(sin b, cos b). Odometry errors of successive poses are correlated (drift); they are treated as independent
here, which is optimistic for long paths but keeps the fit a 2-parameter problem.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares


@dataclass(frozen=True)
class Bearing:
    """One far-range direction in the world (odometry) frame, seen from a robot pose."""

    pose_xy_m: np.ndarray        # (2,) where the array centre was, from odometry
    pose_cov_m2: np.ndarray      # (2, 2) odometry position covariance
    bearing_rad: float           # world bearing: array direction + odometry heading
    std_rad: float               # the fix's own direction uncertainty
    heading_std_rad: float = 0.0  # odometry heading uncertainty


@dataclass(frozen=True)
class FusionConfig:
    """``gate``: normalised residual beyond which a bearing is rejected (3 sigma); ``f_scale``: where the
    soft-L1 loss turns linear, in sigmas; ``max_std_m``: the largest position standard deviation (major axis)
    still called observable; ``min_crossing_rad``: rays closer than this in angle do not define a start point."""

    gate: float = 3.0
    f_scale: float = 1.5
    max_std_m: float = 1.5
    min_crossing_rad: float = float(np.deg2rad(1.0))
    reweight_passes: int = 3


@dataclass(frozen=True)
class FusedPosition:
    """The triangulated object. ``observable`` False means "not yet": too few bearings or the rays do not
    cross (the robot moved along the bearing line); position and covariance are then NaN or too wide to use.
    ``used`` and ``rejected`` index the bearings given."""

    position_m: np.ndarray
    cov_m2: np.ndarray
    used: tuple[int, ...]
    rejected: tuple[int, ...]
    n: int
    observable: bool
    reason: str = ""

    def bearing_from(self, xy_m: np.ndarray) -> float:
        """World bearing of the fused position seen from ``xy_m``."""
        d = self.position_m - np.asarray(xy_m, dtype=float)
        return float(np.arctan2(d[0], d[1]))


def _not_observable(n: int, reason: str, position: np.ndarray | None = None, cov: np.ndarray | None = None,
                    used: tuple[int, ...] = (), rejected: tuple[int, ...] = ()) -> FusedPosition:
    return FusedPosition(np.full(2, np.nan) if position is None else position,
                         np.full((2, 2), np.nan) if cov is None else cov, used, rejected, n, False, reason)


def wrap_rad(a: np.ndarray | float) -> np.ndarray:
    """Angles folded into [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _start_point(poses: np.ndarray, bearings: np.ndarray, min_crossing_rad: float) -> np.ndarray | None:
    """Median of the pairwise ray crossings that lie ahead of both rays (None if no two rays cross)."""
    u = np.column_stack([np.sin(bearings), np.cos(bearings)])
    points = []
    for i in range(len(bearings)):
        for j in range(i + 1, len(bearings)):
            if abs(wrap_rad(bearings[i] - bearings[j])) < min_crossing_rad:
                continue
            a = np.column_stack([u[i], -u[j]])
            if abs(np.linalg.det(a)) < 1e-9:
                continue
            s, t = np.linalg.solve(a, poses[j] - poses[i])
            if s > 0 and t > 0:
                points.append(poses[i] + s * u[i])
    return np.median(np.array(points), axis=0) if points else None


def _sigmas(p: np.ndarray, poses: np.ndarray, covs: np.ndarray, base_var: np.ndarray) -> np.ndarray:
    """Per-bearing angular std at the candidate point: measurement, heading and the pose error across the ray."""
    d = p - poses
    r2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-4)
    perp = np.column_stack([d[:, 1], -d[:, 0]])  # across the ray, |perp| = r
    across = np.einsum("ni,nij,nj->n", perp, covs, perp) / r2**2
    return np.asarray(np.sqrt(base_var + across))


def _residuals(q: np.ndarray, poses: np.ndarray, angles: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Normalised bearing residuals of a candidate point ``q``."""
    d = q - poses
    return np.asarray(wrap_rad(np.arctan2(d[:, 0], d[:, 1]) - angles) / sigma)


def fuse_bearings(bearings: Sequence[Bearing], config: FusionConfig = FusionConfig()) -> FusedPosition:
    """Weighted robust triangulation with NLOS rejection; see the module docstring."""
    n = len(bearings)
    if n < 2:
        return _not_observable(n, "fewer than 2 bearings")
    poses = np.array([np.asarray(b.pose_xy_m, dtype=float) for b in bearings])
    covs = np.array([np.asarray(b.pose_cov_m2, dtype=float) for b in bearings])
    angles = np.array([b.bearing_rad for b in bearings])
    base_var = np.array([b.std_rad**2 + b.heading_std_rad**2 for b in bearings])
    active = list(range(n))
    rejected: list[int] = []
    while True:
        idx = np.array(active)
        p = _start_point(poses[idx], angles[idx], config.min_crossing_rad)
        if p is None:
            return _not_observable(n, "the rays do not cross (poses along the bearing line)",
                                   used=tuple(active), rejected=tuple(rejected))
        sigma = _sigmas(p, poses[idx], covs[idx], base_var[idx])
        for _ in range(config.reweight_passes):
            fit = least_squares(_residuals, p, loss="soft_l1", f_scale=config.f_scale,
                                args=(poses[idx], angles[idx], sigma))
            p = fit.x
            sigma = _sigmas(p, poses[idx], covs[idx], base_var[idx])
        d = p - poses[idx]
        normalised = wrap_rad(np.arctan2(d[:, 0], d[:, 1]) - angles[idx]) / sigma
        worst = int(np.argmax(np.abs(normalised)))
        if idx.size > 2 and abs(normalised[worst]) > config.gate:
            rejected.append(active.pop(worst))
            continue
        break
    r2 = np.einsum("ij,ij->i", d, d)
    # d(atan2(dx, dy))/dp = (dy, -dx) / r^2
    jac = np.column_stack([d[:, 1], -d[:, 0]]) / (r2 * sigma)[:, None]
    info = jac.T @ jac
    used, rej = tuple(sorted(active)), tuple(sorted(rejected))
    if np.linalg.cond(info) > 1e12:
        return _not_observable(n, "the rays do not cross (poses along the bearing line)", used=used, rejected=rej)
    cov = np.linalg.inv(info)
    major = float(np.sqrt(np.max(np.linalg.eigvalsh(cov))))
    if major > config.max_std_m:
        return _not_observable(n, f"range not yet observable (major-axis std {major:.2f} m)", p, cov, used, rej)
    return FusedPosition(p, cov, used, rej, n, True)

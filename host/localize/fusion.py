"""Bearing fusion beyond the paper: far-range directions taken from several robot poses along the path,
triangulated into a 2-D world position with a covariance.

POLO only follows the single-shot direction (III-E); a robot that has moved has seen the object from several
places, and the rays from those poses cross at the object. Bearings are world angles measured like the array's
directions: from +y towards +x, so the unit ray is (sin b, cos b).

Odometry errors of successive poses are strongly correlated (drift), so only their part RELATIVE TO THE LATEST
POSE enters: a common heading error turns every ray and every integrated displacement alike, which the
odometry frame absorbs, while what the heading drifted between a pose and the latest one turns that pose's ray
alone. The drift is modelled as systematic (a heading rate error, UMBmark's dominant term: Borenstein & Feng,
IEEE T-RA 12(6), 1996): bearing k is off by eps * s_k, where s_k is the growth of the heading standard deviation
from pose k to the latest (exact for a rate error, whose std grows linearly) and eps ~ N(0, 1) is one unknown
shared by the window, estimated jointly with the position (the residuals of a drifting window are consistent
with a rotation that grows along the path). The relative position error moves a ray sideways by its component
across the ray, an angle (u_perp . dp) / r.

The fit is a weighted nonlinear least squares over (x, y, eps) with a Cauchy loss; the bearings' stds are the
core of the fixes' error distribution (`polo.localize.uncertainty.direction_core_std_rad`: the stated std is an
RMS set by a few wrong-path fixes, which the loss and the gate handle instead); bearings whose normalised
residual stays beyond the gate (reflections, POLO's NLOS paths, whose image sources lie elsewhere) are dropped
one at a time and the rest refit. The covariance is the Gauss-Newton inverse at the solution, marginal over eps.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares


@dataclass(frozen=True)
class Bearing:
    """One far-range direction in the world (odometry) frame, seen from a robot pose. The odometry's
    uncertainties are those it reports at that pose (grown since its start)."""

    pose_xy_m: np.ndarray        # (2,) where the array centre was, from odometry
    pose_cov_m2: np.ndarray      # (2, 2) odometry position covariance
    bearing_rad: float           # world bearing: array direction + odometry heading
    std_rad: float               # the fix's own direction uncertainty
    heading_std_rad: float = 0.0  # odometry heading uncertainty


@dataclass(frozen=True)
class FusionConfig:
    """``gate``: normalised residual beyond which a bearing is rejected (3 sigma); ``f_scale``: where the
    Cauchy loss turns, in sigmas; ``max_std_m`` / ``max_relative_std``: the largest position standard
    deviation (major axis), absolute and as a share of the range from the latest pose, still called
    observable; ``min_bearings``: fewer used bearings are not observable (two rays always cross, a wrong one
    included, and leave no residual to test); ``min_crossing_rad``: rays closer than this in angle do not
    define a start point; ``min_range_m``: a crossing nearer than this to the latest pose contradicts its far
    fix (the near/far decision sends objects within NRP's 1 m model to NRP); ``estimate_drift``: fit the
    heading-drift factor eps (else eps = 0)."""

    gate: float = 3.0
    f_scale: float = 1.0
    max_std_m: float = 1.5
    max_relative_std: float = 0.5
    min_bearings: int = 3
    min_range_m: float = 1.0
    min_crossing_rad: float = float(np.deg2rad(1.0))
    reweight_passes: int = 3
    estimate_drift: bool = True


@dataclass(frozen=True)
class FusedPosition:
    """The triangulated object. ``observable`` False means "not yet": too few bearings or the rays do not
    cross (the robot moved along the bearing line); position and covariance are then NaN or too wide to use.
    ``used`` and ``rejected`` index the bearings given; ``drift_rad``: the fitted heading drift of the oldest
    used bearing relative to the latest."""

    position_m: np.ndarray
    cov_m2: np.ndarray
    used: tuple[int, ...]
    rejected: tuple[int, ...]
    n: int
    observable: bool
    reason: str = ""
    drift_rad: float = 0.0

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
    i, j = np.triu_indices(len(bearings), 1)
    keep = np.abs(wrap_rad(bearings[i] - bearings[j])) >= min_crossing_rad
    i, j = i[keep], j[keep]
    a = np.stack([u[i], -u[j]], axis=-1)  # (pairs, 2, 2): columns u_i, -u_j
    det = np.linalg.det(a) if i.size else np.empty(0)
    ok = np.abs(det) > 1e-9
    if not np.any(ok):
        return None
    st = np.linalg.solve(a[ok], (poses[j[ok]] - poses[i[ok]])[..., None])[..., 0]
    ahead = (st[:, 0] > 0) & (st[:, 1] > 0)
    if not np.any(ahead):
        return None
    return np.asarray(np.median(poses[i[ok]][ahead] + st[ahead, :1] * u[i[ok]][ahead], axis=0))


@dataclass(frozen=True)
class _Window:
    """The active bearings with their odometry uncertainty relative to the latest pose."""

    poses: np.ndarray      # (n, 2)
    angles: np.ndarray     # (n,)
    meas_var: np.ndarray   # (n,) the fixes' own variance
    drift: np.ndarray      # (n,) heading-std growth from each pose to the latest (the eps coefficient)
    pose_var: np.ndarray   # (n,) isotropic position variance relative to the latest pose

    def sigmas(self, p: np.ndarray) -> np.ndarray:
        """Per-bearing angular std at the candidate point: measurement and the relative pose error across the
        ray (the heading drift is a parameter, not noise)."""
        d = p - self.poses
        r2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-4)
        return np.asarray(np.sqrt(self.meas_var + self.pose_var / r2))

    def residuals(self, q: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        """Normalised bearing residuals of ``q`` = (x, y, eps), with eps's N(0, 1) prior as the last entry."""
        d = q[:2] - self.poses
        r = wrap_rad(np.arctan2(d[:, 0], d[:, 1]) - self.angles - q[2] * self.drift) / sigma
        return np.append(r, q[2])

    def jacobian(self, q: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        """d residuals / d (x, y, eps); d atan2(dx, dy) / dp = (dy, -dx) / r^2."""
        d = q[:2] - self.poses
        r2 = np.einsum("ij,ij->i", d, d)
        rows = np.column_stack([d[:, 1] / r2, -d[:, 0] / r2, -self.drift]) / sigma[:, None]
        return np.vstack([rows, [0.0, 0.0, 1.0]])


def _window(bearings: Sequence[Bearing], idx: np.ndarray) -> _Window:
    latest = bearings[-1]
    heading_std = np.array([bearings[i].heading_std_rad for i in idx])
    trace = np.array([np.trace(np.asarray(bearings[i].pose_cov_m2, dtype=float)) for i in idx])
    return _Window(
        poses=np.array([np.asarray(bearings[i].pose_xy_m, dtype=float) for i in idx]),
        angles=np.array([bearings[i].bearing_rad for i in idx]),
        meas_var=np.array([bearings[i].std_rad ** 2 for i in idx]),
        # a heading-rate error grows the std linearly with the distance travelled: its growth from pose k to
        # the latest is the drift between them per unit of eps
        drift=np.maximum(latest.heading_std_rad - heading_std, 0.0),
        pose_var=np.maximum(float(np.trace(np.asarray(latest.pose_cov_m2, dtype=float))) - trace, 0.0) / 2,
    )


def fuse_bearings(bearings: Sequence[Bearing], config: FusionConfig = FusionConfig()) -> FusedPosition:
    """Weighted robust triangulation with joint heading drift and NLOS rejection; see the module docstring."""
    n = len(bearings)
    if n < 2:
        return _not_observable(n, "fewer than 2 bearings")
    active = list(range(n))
    rejected: list[int] = []
    while True:
        idx = np.array(active)
        win = _window(bearings, idx)
        start = _start_point(win.poses, win.angles, config.min_crossing_rad)
        if start is None:
            return _not_observable(n, "the rays do not cross (poses along the bearing line)",
                                   used=tuple(active), rejected=tuple(rejected))
        q = np.r_[start, 0.0]
        if not config.estimate_drift:
            win = _Window(win.poses, win.angles, win.meas_var, np.zeros_like(win.drift), win.pose_var)
        sigma = win.sigmas(q[:2])
        for _ in range(config.reweight_passes):
            fit = least_squares(win.residuals, q, jac=win.jacobian, loss="cauchy", f_scale=config.f_scale,
                                args=(sigma,))
            q = fit.x
            sigma = win.sigmas(q[:2])
        normalised = win.residuals(q, sigma)[:-1]
        worst = int(np.argmax(np.abs(normalised)))
        if idx.size > 2 and abs(normalised[worst]) > config.gate:
            rejected.append(active.pop(worst))
            continue
        break
    jac = win.jacobian(q, sigma)
    info = jac.T @ jac
    used, rej = tuple(sorted(active)), tuple(sorted(rejected))
    p = q[:2]
    if np.linalg.cond(info) > 1e12:
        return _not_observable(n, "the rays do not cross (poses along the bearing line)", used=used, rejected=rej)
    cov = np.linalg.inv(info)[:2, :2]
    dof = idx.size - 2
    if dof > 0:
        # Residuals wider than the stated stds say the fixes' errors are (as measured) larger or correlated
        # along the path: the covariance is scaled by the reduced chi-square (Birge ratio), never shrunk.
        cov = cov * max(1.0, float(np.sum(normalised**2)) / dof)
    major = float(np.sqrt(np.max(np.linalg.eigvalsh(cov))))
    ahead = np.einsum("ij,ij->i", p - win.poses, np.column_stack([np.sin(win.angles), np.cos(win.angles)]))
    if np.any(ahead <= 0):
        return _not_observable(n, "the crossing lies behind a ray", p, cov, used, rej)
    if idx.size < config.min_bearings:
        return _not_observable(n, f"{idx.size} consistent bearings, {config.min_bearings} needed", p, cov, used, rej)
    span = float(np.hypot(*(p - np.asarray(bearings[-1].pose_xy_m, dtype=float))))
    if span < config.min_range_m:
        return _not_observable(n, f"the crossing is {span:.2f} m away, nearer than a far fix", p, cov, used, rej)
    if major > min(config.max_std_m, config.max_relative_std * span):
        return _not_observable(n, f"range not yet observable (major-axis std {major:.2f} m)", p, cov, used, rej)
    return FusedPosition(p, cov, used, rej, n, True, drift_rad=float(q[2] * np.max(win.drift)))


@dataclass(frozen=True)
class PathBearings:
    """Every path of one far fix (SSDE's paths, strongest first) as world bearings, seen from a robot pose."""

    pose_xy_m: np.ndarray
    pose_cov_m2: np.ndarray
    bearings_rad: np.ndarray
    std_rad: float
    heading_std_rad: float = 0.0


@dataclass(frozen=True)
class SourceConfig:
    """``ranges_m``: the ranges scanned along each path of the latest fix; ``gate_sigmas``: a path of an
    earlier fix supports a candidate source within this many core stds of its ray; ``min_support``: the share
    of the window's fixes that must support a source before it is fused."""

    ranges_m: tuple[float, ...] = tuple(float(r) for r in np.geomspace(0.5, 15.0, 80))
    gate_sigmas: float = 3.0
    min_support: float = 0.6


def path_sources(fixes: Sequence[PathBearings], config: SourceConfig = SourceConfig(),
                 fusion: FusionConfig = FusionConfig()) -> list[tuple[int, FusedPosition]]:
    """The static sources the paths of successive fixes triangulate: for each path j of the latest fix, the
    range along its ray that most earlier fixes support with one of their paths (truncated quadratic score),
    those paths fused by `fuse_bearings`. Returns (j, fused) for the observable sources with enough support.

    Every path comes from a fixed point: the tag (direct path) or one of its mirror images in the walls and
    furniture (POLO's NLOS paths, eq. 14), so the rays of a path meet at its source wherever the robot goes.
    """
    if len(fixes) < 2:
        return []
    latest = fixes[-1]
    earlier = fixes[:-1]
    width = max(f.bearings_rad.size for f in fixes)
    paths = np.full((len(earlier), width), np.nan)
    for k, f in enumerate(earlier):
        paths[k, :f.bearings_rad.size] = f.bearings_rad
    poses = np.array([np.asarray(f.pose_xy_m, dtype=float) for f in earlier])
    gate = config.gate_sigmas * np.array([f.std_rad for f in earlier])
    ranges = np.asarray(config.ranges_m)
    need = max(fusion.min_bearings - 1, int(np.ceil(config.min_support * len(earlier))))
    out = []
    for j, b in enumerate(latest.bearings_rad):
        q = np.asarray(latest.pose_xy_m, dtype=float) + ranges[:, None] * np.array([np.sin(b), np.cos(b)])
        d = q[:, None, :] - poses[None, :, :]                                  # (R, K, 2)
        seen = np.arctan2(d[..., 0], d[..., 1])                                 # (R, K)
        miss = np.abs(wrap_rad(seen[..., None] - paths[None, :, :]))            # (R, K, P)
        miss = np.where(np.isfinite(miss), miss, np.inf)
        best = np.min(miss, axis=-1)                                            # (R, K)
        score = np.sum(np.minimum(best / gate, 1.0) ** 2, axis=1)
        r = int(np.argmin(score))
        match = np.argmin(miss[r], axis=-1)
        support = np.flatnonzero(best[r] < gate)
        if support.size < need:
            continue
        chosen = [Bearing(earlier[k].pose_xy_m, earlier[k].pose_cov_m2, float(paths[k, match[k]]), earlier[k].std_rad,
                          earlier[k].heading_std_rad) for k in support]
        chosen.append(Bearing(latest.pose_xy_m, latest.pose_cov_m2, float(b), latest.std_rad, latest.heading_std_rad))
        fused = fuse_bearings(chosen, fusion)
        if fused.observable:
            out.append((j, fused))
    return out

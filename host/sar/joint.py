"""The joint estimator: trajectory, odometry drift and target positions from every read at once (beyond
ISAR-SAR and PEC, issue 14 deliverable 3).

Unknowns:
- the antenna's true path a(t), piecewise linear in time on knots ``knot_s`` apart, its first knot at the
  known initial pose (ISAR-SAR's start, eq. 14);
- the odometry's drift D(s), piecewise linear in the odometry's arc length s with knots at the segments' ends
  and about every ``drift_knot_m`` between (zero at the start), so that odometry = a(t) + D(s) + white noise;
- every target tag's position (the reference tags stay at their known places);
- one phase offset per (tag, channel, straight segment): the reader's and the tag's offsets differ by channel
  (PEC eq. 12) and the antenna's phase centre changes when it turns (PEC eq. 13's response is per boresight),
  so these nuisance offsets take the place of ISAR-SAR's reference reads (eq. 19) without tying every read to
  one noisy read.

Residuals, all whitened:
- each read's phase, wrap(phi_m - psi(a(t_m), x_tag) - o_g) / sigma_phi with psi = 2 k d + p(theta) (PEC eq.
  1, 13; ISAR-SAR eq. 21), under a soft-L1 loss (multipath bends a few reads far more than the noise);
- each read's odometry position, (odo_m - a(t_m) - D(s_m)) / sigma_noise, sigma_noise the declared error
  model's floor;
- the drift's increments between knots against the growth of the declared drift covariance (the odometry
  error model as a prior; without a declared covariance, ``fallback_drift_per_m`` of the distance);
- optionally, when the locator carries POLO's tag array, each tag's bearings from its per-element channels
  (`polo.sar.bearings`): wrap(theta_m - (beta_m - atan2(x_tag - a(t_m)))) under a Cauchy loss, whitened by the
  reference tags' own bearing scatter on ISAR-SAR's path (times the square root of its correlation length: the
  room's reflections bend neighbouring bearings alike).

Solved by scipy's trust-region least squares with the analytic sparse Jacobian, started from ISAR-SAR. Each
target is then searched again in a box around its estimate on the new path (SAR, eq. 12-13) and, with bearings,
also around the point its bearings triangulate to; the candidate with the lower score (its phases' misfit per
independent read plus its bearings' misfit) starts a second solve. The covariance of the estimate is s^2 (J^T J)^-1
at the solution (s^2 the residual variance per degree of freedom, times the residuals' correlation length): per
target and per trajectory knot.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.optimize import least_squares

from polo.array import SPEED_OF_LIGHT_M_S
from polo.errors import EstimationError
from polo.protocol.phase_reports import PhaseReports
from polo.sar.aoa import PhaseResponse
from polo.sar.bearings import Bearings, cauchy_residual, predicted_theta_rad, triangulate
from polo.sar.isar_sar import IsarSarConfig, IsarSarResult, Segment, sar_refine
from polo.sar.model import psi_gradient

# A target whose reads agree with its fitted phase less than this (|mean exp(j residual)|) is flagged, as for
# a SAR fix (`polo.sar.fix.MIN_COHERENCE`).
MIN_COHERENCE = 0.5
MIN_TARGET_READS = 8
# A reference tag misplaced by a few centimetres or more leaves its phases nearly incoherent (a wrong known position
# bends the trajectory); multipath alone keeps a correct one above this on the emulated hall.
MIN_REFERENCE_COHERENCE = 0.3
# A target that fits clearly worse than the reference tags on the same pass is flagged.
REFERENCE_COHERENCE_SHARE = 0.8


@dataclass(frozen=True)
class JointConfig:
    """Knot spacings of the path (s) and of the drift (m of odometry arc length), the phase noise (rad), the
    loss and its scale (in sigmas), the odometry's noise and drift when the log declares no covariance, the
    solver's evaluation budget, the half-width (m) of the box each target is searched in again on the
    first solution's path, and for bearings: the Cauchy loss's scale (rad), the floor of their sigma (rad), the
    sigma used when too few reference bearings show it, and that least number."""

    knot_s: float = 0.5
    drift_knot_m: float = 1.5
    phase_sigma_rad: float = 0.1
    loss: str = "linear"
    loss_scale: float = 3.0
    fallback_noise_sigma_m: float = 0.01
    fallback_drift_per_m: float = 0.05
    max_nfev: int = 40
    reseed_box_m: float = 0.3
    bearing_loss_scale_rad: float = float(np.deg2rad(5.0))
    bearing_sigma_floor_rad: float = float(np.deg2rad(0.5))
    bearing_fallback_sigma_rad: float = float(np.deg2rad(4.0))
    min_reference_bearings: int = 10


@dataclass(frozen=True)
class JointResult:
    """The estimate: the antenna position of every read (N, 2) and its covariance (N, 2, 2), the path's knots
    (K,) s and (K, 2) m, each target's position (2,) and covariance (2, 2), the targets' coherence and the
    reasons a target is low-confidence (empty when confident), the rms phase residual, the solver's status,
    the bearings used with the sigma they were weighted by (0 and NaN without bearings), and the path's local
    precision alone (N, 2, 2): ``antenna_covariance_m2`` adds the floor the reference tags' residuals show."""

    antenna_m: np.ndarray
    antenna_covariance_m2: np.ndarray
    knot_t_s: np.ndarray
    knot_m: np.ndarray
    targets_m: dict[str, np.ndarray]
    target_covariance_m2: dict[str, np.ndarray]
    coherence: dict[str, float]
    reasons: dict[str, tuple[str, ...]]
    phase_rms_rad: float
    success: bool
    warnings: tuple[str, ...] = ()
    bearings_used: int = 0
    bearing_sigma_rad: float = float("nan")
    antenna_local_covariance_m2: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))

    def to_json(self) -> dict:
        targets = []
        for epc, xy in self.targets_m.items():
            sd = np.sqrt(np.clip(np.diag(self.target_covariance_m2[epc]), 0.0, None))
            targets.append({"epc": epc, "x_m": float(xy[0]), "y_m": float(xy[1]), "sigma_x_m": float(sd[0]),
                            "sigma_y_m": float(sd[1]), "coherence": round(self.coherence[epc], 4),
                            "low_confidence": bool(self.reasons[epc]), "reasons": list(self.reasons[epc])})
        sd = np.sqrt(np.clip(np.trace(self.antenna_covariance_m2, axis1=1, axis2=2), 0.0, None))
        return {"targets": targets, "trajectory_sigma_m_mean": float(sd.mean()),
                "trajectory_sigma_m_max": float(sd.max()), "phase_rms_rad": self.phase_rms_rad,
                "success": self.success, "warnings": list(self.warnings), "bearings_used": self.bearings_used,
                "bearing_sigma_deg": float(np.rad2deg(self.bearing_sigma_rad)) if self.bearings_used else None}


def _hat(x: np.ndarray, knots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left knot index (N,) and the weight of the right knot (N,) of piecewise-linear interpolation."""
    i = np.clip(np.searchsorted(knots, x, side="right") - 1, 0, knots.size - 2)
    w = np.clip((x - knots[i]) / (knots[i + 1] - knots[i]), 0.0, 1.0)
    return i, w


def _basis(x: np.ndarray, knots: np.ndarray) -> sparse.csr_matrix:
    i, w = _hat(x, knots)
    rows = np.repeat(np.arange(x.size), 2)
    return sparse.csr_matrix((np.stack([1.0 - w, w], axis=1).ravel(), (rows, np.stack([i, i + 1], 1).ravel())),
                             shape=(x.size, knots.size))


def _drift_knots(arc_m: np.ndarray, t_s: np.ndarray, segments: list[Segment], spacing_m: float) -> np.ndarray:
    """Arc-length knots: 0, every segment's end, and evenly between at most ``spacing_m`` apart."""
    ends = [0.0] + [float(np.interp(seg.t1_s, t_s, arc_m)) for seg in segments]
    ends[-1] = max(ends[-1], float(arc_m.max()))
    knots = [0.0]
    for a, b in zip(ends[:-1], ends[1:], strict=True):
        if b - a <= 1e-6:
            continue
        n = max(int(np.ceil((b - a) / spacing_m)), 1)
        knots.extend(np.linspace(a, b, n + 1)[1:].tolist())
    if len(knots) < 2:
        knots.append(max(float(arc_m.max()), 1e-3))
    return np.asarray(knots)


def _drift_prior(reports: PhaseReports, arc_m: np.ndarray, knots_m: np.ndarray, config: JointConfig
                 ) -> tuple[float, np.ndarray]:
    """The odometry's white-noise sigma (m) and the whitening (J - 1, 2, 2) of each drift increment, from the
    declared covariance's floor and growth (PEC's `error_prior` reads the same model)."""
    cov = reports.covariances_m2
    declared = np.all(np.isfinite(cov.reshape(len(cov), -1)), axis=1).all()
    if declared:
        eig = np.linalg.eigvalsh(cov)
        noise_var = max(float(eig[:, 0].min()), 1e-8)
        at = np.array([cov[int(np.argmin(np.abs(arc_m - s)))] for s in knots_m]) - noise_var * np.eye(2)
        at[0] = 0.0
    else:
        noise_var = config.fallback_noise_sigma_m**2
        at = (config.fallback_drift_per_m * knots_m)[:, None, None] ** 2 * np.eye(2)
    floor = (1e-3 * config.fallback_drift_per_m * np.diff(knots_m)) ** 2 + 1e-8
    whiten = np.empty((knots_m.size - 1, 2, 2))
    for j in range(knots_m.size - 1):
        w, v = np.linalg.eigh(at[j + 1] - at[j])
        # the declared covariance restarts at a new pass: an increment is never less than the floor
        w = np.maximum(np.abs(w), floor[j])
        whiten[j] = (v / np.sqrt(w)).T
    return float(np.sqrt(noise_var)), whiten


@dataclass(frozen=True)
class _Problem:
    """The fixed parts of the least-squares problem."""

    n_knots: int
    n_drift: int
    n_targets: int
    n_groups: int
    knot_of: np.ndarray
    knot_w: np.ndarray
    tag_of: np.ndarray
    is_target: np.ndarray
    group_of: np.ndarray
    segment_of: np.ndarray
    directions: np.ndarray
    k_rad_m: np.ndarray
    phase_rad: np.ndarray
    tags_m: np.ndarray
    start_m: np.ndarray
    sigma_phase: float
    b_knot_of: np.ndarray
    b_knot_w: np.ndarray
    b_tag_of: np.ndarray
    b_theta: np.ndarray
    b_boresight: np.ndarray
    sigma_bearing: float
    bearing_scale: float

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        a = 2 * (self.n_knots - 1)
        b = a + 2 * (self.n_drift - 1)
        c = b + 2 * self.n_targets
        knots = np.vstack([self.start_m, x[:a].reshape(-1, 2)])
        drift = np.vstack([np.zeros(2), x[a:b].reshape(-1, 2)])
        tags = self.tags_m.copy()
        tags[self.is_target] = x[b:c].reshape(-1, 2)
        return knots, drift, tags, x[c:]

    def antenna(self, knots: np.ndarray) -> np.ndarray:
        w = self.knot_w[:, None]
        return (1.0 - w) * knots[self.knot_of] + w * knots[self.knot_of + 1]

    def psi(self, antenna: np.ndarray, tags: np.ndarray, response: PhaseResponse) -> tuple[np.ndarray, np.ndarray]:
        """psi per read (N,) and its gradient with respect to the antenna (N, 2), in each segment's frame of
        motion (PEC eq. 13's theta is measured from the direction of motion)."""
        return self.psi_rows(np.arange(antenna.shape[0]), antenna, tags[self.tag_of], response)

    def psi_rows(self, rows: np.ndarray, antenna: np.ndarray, tags: np.ndarray, response: PhaseResponse
                 ) -> tuple[np.ndarray, np.ndarray]:
        """psi and its antenna gradient for the phase rows ``rows``, the antenna (R, 2) and tag (R, 2) of each."""
        value = np.empty(rows.size)
        grad = np.empty((rows.size, 2))
        segment = self.segment_of[rows]
        for s, direction in enumerate(self.directions):
            mine = np.flatnonzero(segment == s)
            if not mine.size:
                continue
            c, si = np.cos(direction), np.sin(direction)
            rot = np.array([[c, si], [-si, c]])
            v, g = _pairs(antenna[mine] @ rot.T, tags[mine] @ rot.T, self.k_rad_m[rows[mine]], response)
            value[mine] = v
            grad[mine] = g @ rot
        return value, grad

    def phase_residual(self, x: np.ndarray, response: PhaseResponse) -> tuple[np.ndarray, np.ndarray]:
        """Each read's wrapped phase residual (rad) and the gradient of psi with respect to the antenna."""
        knots, _, tags, offsets = self.unpack(x)
        value, grad = self.psi(self.antenna(knots), tags, response)
        return np.angle(np.exp(1j * (self.phase_rad - value - offsets[self.group_of]))), grad

    def bearing_antenna(self, knots: np.ndarray) -> np.ndarray:
        w = self.b_knot_w[:, None]
        return (1.0 - w) * knots[self.b_knot_of] + w * knots[self.b_knot_of + 1]

    def bearing_residual(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each bearing's whitened Cauchy residual, its slope d g / d r over sigma, and d theta / d tag (B, 2)."""
        knots, _, tags, _ = self.unpack(x)
        theta, grad = predicted_theta_rad(self.bearing_antenna(knots), tags[self.b_tag_of], self.b_boresight)
        g, slope = cauchy_residual(np.angle(np.exp(1j * (self.b_theta - theta))), self.bearing_scale)
        return g / self.sigma_bearing, slope / self.sigma_bearing, grad


def _pairs(antenna: np.ndarray, tags: np.ndarray, k: np.ndarray, response: PhaseResponse
           ) -> tuple[np.ndarray, np.ndarray]:
    """psi and its antenna gradient for each (antenna, tag) pair, from `polo.sar.model.psi_gradient` on the
    tag-relative antenna positions (one cell at the origin)."""
    value, grad = psi_gradient(antenna - tags, k, np.zeros((1, 2)), response)
    return value[:, 0], grad[:, 0]


def _chord(wrapped_rad: np.ndarray) -> np.ndarray:
    """2 sin(r / 2): its square 2 (1 - cos r) is the hologram's per-read mismatch (von Mises), smooth across
    +-pi and bounded, so a read bent by multipath pulls no harder than one at the opposite phase."""
    return 2.0 * np.sin(wrapped_rad / 2.0)


def joint_estimate(reports: PhaseReports, references_m: dict[str, np.ndarray], start_m: np.ndarray,
                   initial: IsarSarResult, sar: IsarSarConfig = IsarSarConfig(),
                   config: JointConfig = JointConfig(), *, start_t_s: float | None = None,
                   bearings: Bearings | None = None) -> JointResult:
    """The joint least-squares estimate from ISAR-SAR's ``initial`` (its antenna path and targets, found with
    ``sar``, whose AoA response the phase model uses) and every read of ``reports``, the reference tags at
    ``references_m``, the path starting at ``start_m``; with ``bearings`` (POLO's per-element channels, on the
    phase log's clock) their directions too."""
    response = sar.response
    t_s = reports.t_s
    t0 = float(t_s[0]) if start_t_s is None else float(start_t_s)
    span = float(t_s[-1]) - t0
    knot_t = t0 + config.knot_s * np.arange(int(np.ceil(span / config.knot_s)) + 1)
    if knot_t.size < 3:
        raise EstimationError(f"the joint estimate needs a pass of at least {2 * config.knot_s} s; this one lasts "
                              f"{span:.2f} s")
    b = _basis(t_s, knot_t)
    odo = reports.positions_m
    # the arc length of the smoothed odometry, where its drift grows
    smooth = sparse.linalg.lsqr(b, odo[:, 0])[0], sparse.linalg.lsqr(b, odo[:, 1])[0]
    knot_arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(smooth[0]), np.diff(smooth[1])))])
    arc = np.interp(t_s, knot_t, knot_arc)
    drift_knots = _drift_knots(arc, t_s, initial.segments, config.drift_knot_m)
    h = _basis(arc, drift_knots)
    sigma_noise, whiten = _drift_prior(reports, arc, drift_knots, config)

    targets = sorted(e for e in initial.targets_m if e not in references_m)
    names = sorted(set(references_m)) + targets
    index = {e: i for i, e in enumerate(names)}
    known = np.isin(reports.epc, names)
    tag_of = np.array([index.get(str(e), -1) for e in reports.epc])
    seg_t1 = np.array([s.t1_s for s in initial.segments])
    segment_of = np.minimum(np.searchsorted(seg_t1, t_s, side="left"), len(seg_t1) - 1)
    channel = np.unique(np.round(reports.channel_hz), return_inverse=True)[1]
    key = (tag_of * (channel.max() + 1) + channel) * len(seg_t1) + segment_of
    _, group_of, counts = np.unique(np.where(known, key, -1), return_inverse=True, return_counts=True)
    phase_rows = np.flatnonzero(known & (counts[group_of] >= 2))
    if not phase_rows.size:
        raise EstimationError("no tag was read twice on one channel; the joint estimate has no phase to use")
    groups, group_of = np.unique(group_of[phase_rows], return_inverse=True)

    n_lin = 2 * (knot_t.size - 1) + 2 * (drift_knots.size - 1)
    kron = sparse.kron
    eye = sparse.identity(2, format="csr")
    odo_block = sparse.hstack([kron(b[:, 1:], eye), kron(h[:, 1:], eye)]) / sigma_noise
    nd = drift_knots.size - 1
    diff = sparse.identity(nd, format="csr") - sparse.eye(nd, k=-1, format="csr")
    prior_block = sparse.hstack([sparse.csr_matrix((2 * nd, 2 * (knot_t.size - 1))),
                                 sparse.block_diag(list(whiten), format="csr") @ kron(diff, eye)])
    start = np.asarray(start_m, dtype=float)[:2]
    lin = sparse.vstack([odo_block, prior_block]).tocsr()
    lin_target = np.concatenate([((odo - b[:, :1].toarray() * start) / sigma_noise).ravel(), np.zeros(2 * nd)])

    tags_m = np.array([np.asarray(references_m[e], dtype=float)[:2] for e in sorted(set(references_m))]
                      + [initial.targets_m[e] for e in targets]).reshape(-1, 2)
    first = len(names) - len(targets)
    used = _bearings_used(bearings, index, knot_t)
    b_tag_of = np.array([index[str(e)] for e in used.epc], dtype=int)
    b_knot_of, b_knot_w = _hat(used.t_s, knot_t)
    sigma_bearing = _bearing_sigma(used, b_tag_of < first, initial, t_s, tags_m[b_tag_of], config)
    problem = _Problem(
        n_knots=knot_t.size, n_drift=drift_knots.size, n_targets=len(targets), n_groups=groups.size,
        knot_of=_hat(t_s[phase_rows], knot_t)[0], knot_w=_hat(t_s[phase_rows], knot_t)[1],
        tag_of=tag_of[phase_rows], is_target=np.arange(len(names)) >= first, group_of=group_of,
        segment_of=segment_of[phase_rows], directions=np.array([s.direction_rad for s in initial.segments]),
        k_rad_m=2.0 * np.pi * reports.channel_hz[phase_rows] / SPEED_OF_LIGHT_M_S,
        phase_rad=reports.phase_rad[phase_rows], tags_m=tags_m, start_m=start, sigma_phase=config.phase_sigma_rad,
        b_knot_of=b_knot_of, b_knot_w=b_knot_w, b_tag_of=b_tag_of, b_theta=used.theta_rad,
        b_boresight=used.boresight_rad, sigma_bearing=sigma_bearing, bearing_scale=config.bearing_loss_scale_rad)

    # the start: ISAR-SAR's path on the knots, the drift that explains the odometry around it
    isar_knots = np.stack([np.interp(knot_t, t_s, initial.antenna_m[:, c]) for c in range(2)], axis=-1)
    isar_knots[0] = start
    residual = odo - b @ isar_knots
    drift0 = np.stack([sparse.linalg.lsqr(h[:, 1:], residual[:, c])[0] for c in range(2)], axis=-1)
    n_tgt = 2 * len(targets)

    def start_from(geometry: np.ndarray) -> np.ndarray:
        """Knots, drift and targets followed by each group's offset: the circular mean of its residuals."""
        knots, _, tags, _ = problem.unpack(np.concatenate([geometry, np.zeros(groups.size)]))
        value, _ = problem.psi(problem.antenna(knots), tags, response)
        offsets = np.angle(np.bincount(group_of, np.cos(problem.phase_rad - value), groups.size)
                           + 1j * np.bincount(group_of, np.sin(problem.phase_rad - value), groups.size))
        return np.concatenate([geometry, offsets])

    x0 = start_from(np.concatenate([isar_knots[1:].ravel(), drift0.ravel(), tags_m[first:].ravel()]))
    m = phase_rows.size
    nb = b_tag_of.size

    def fun(x: np.ndarray) -> np.ndarray:
        wrapped, _ = problem.phase_residual(x, response)
        return np.concatenate([_chord(wrapped) / problem.sigma_phase, problem.bearing_residual(x)[0],
                               lin @ x[:n_lin] - lin_target])

    def geometry_entries(row0: int, knot_of: np.ndarray, knot_w: np.ndarray, tag: np.ndarray,
                         d_antenna: np.ndarray, d_tag: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Jacobian entries (rows, columns, values) of residuals row0.. on the path's knots and the targets."""
        rows = row0 + np.arange(knot_of.size)
        out: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        for side, weight in ((0, 1.0 - knot_w), (1, knot_w)):
            knot = knot_of + side
            free = knot >= 1
            out.extend((rows[free], 2 * (knot[free] - 1) + d, d_antenna[free, d] * weight[free]) for d in range(2))
        tgt = problem.is_target[tag]
        col0 = n_lin + 2 * (tag[tgt] - first)
        out.extend((rows[tgt], col0 + d, d_tag[tgt, d]) for d in range(2))
        return out

    def jac(x: np.ndarray) -> sparse.csr_matrix:
        wrapped, grad = problem.phase_residual(x, response)
        slope = np.cos(wrapped / 2.0) / problem.sigma_phase
        g = -grad * slope[:, None]
        entries = geometry_entries(0, problem.knot_of, problem.knot_w, problem.tag_of, g, -g)
        entries.append((np.arange(m), n_lin + n_tgt + group_of, -slope))
        if nb:
            # r = theta_measured - theta(a, x): d r / d x = -d theta / d x, d r / d a = +d theta / d x
            _, b_slope, b_grad = problem.bearing_residual(x)
            gb = b_grad * b_slope[:, None]
            entries.extend(geometry_entries(m, problem.b_knot_of, problem.b_knot_w, problem.b_tag_of, gb, -gb))
        r_idx, c_idx, vals = (np.concatenate(v) for v in zip(*entries, strict=True))
        top = sparse.csr_matrix((vals, (r_idx, c_idx)), shape=(m + nb, x.size))
        bottom = sparse.hstack([lin, sparse.csr_matrix((lin.shape[0], x.size - n_lin))])
        return sparse.vstack([top, bottom]).tocsr()

    def solve(x_start: np.ndarray):
        return least_squares(fun, x_start, jac=jac, method="trf", tr_solver="lsmr", loss=config.loss,
                             f_scale=config.loss_scale, x_scale="jac", max_nfev=config.max_nfev)

    solution = solve(x0)
    if targets:
        # a target started a phase wrap or more from its place stays in that basin: search the box around it
        # again on the joint path (which no longer carries ISAR's error), and around where its bearings meet;
        # the better-scoring candidate starts the second solve
        knots, _, tags, _ = problem.unpack(solution.x)
        antenna = b @ knots
        current = {e: tags[first + i] for i, e in enumerate(targets)}
        moved = sar_refine(reports, antenna, initial.segments, current, config.reseed_box_m, sar)
        chosen = {e: moved.get(e, current[e]) for e in targets}
        if nb:
            other = sar_refine(reports, antenna, initial.segments, _bearing_crossings(problem, knots, first, targets),
                               config.reseed_box_m, sar)
            tau = _correlation_reads(problem.phase_residual(solution.x, response)[0], problem.tag_of)
            for e, p in other.items():
                t = first + targets.index(e)
                if (_target_score(problem, knots, t, p, response, tau)
                        < _target_score(problem, knots, t, chosen[e], response, tau)):
                    chosen[e] = p
        reseeded = solution.x[:n_lin + n_tgt].copy()
        reseeded[n_lin:] = np.concatenate([chosen[e] for e in targets])
        second = solve(start_from(reseeded))
        if second.cost < solution.cost:
            solution = second
    return _result(problem, solution, reports, b, knot_t, names, targets, response, n_lin)


def _bearings_used(bearings: Bearings | None, index: dict[str, int], knot_t: np.ndarray) -> Bearings:
    """The bearings of the estimate's tags within the path's time span (none without bearings)."""
    if bearings is None:
        return Bearings(np.zeros(0, dtype=str), np.zeros(0), np.zeros(0), np.zeros(0))
    keep = (np.isin(bearings.epc, list(index)) & (bearings.t_s >= knot_t[0]) & (bearings.t_s <= knot_t[-1])
            & np.isfinite(bearings.theta_rad) & np.isfinite(bearings.boresight_rad))
    return bearings.select(keep)


def _bearing_sigma(used: Bearings, reference: np.ndarray, initial: IsarSarResult, t_s: np.ndarray,
                   tags_m: np.ndarray, config: JointConfig) -> float:
    """The bearings' sigma (rad) from the reference tags: their robust scatter (1.4826 median |r|) about the
    direction from ISAR-SAR's path to their known places, floored, times the square root of the residuals'
    correlation length in bearings (multipath bends a tag's neighbouring bearings alike); the fallback when
    fewer than ``min_reference_bearings`` show it."""
    if int(reference.sum()) < config.min_reference_bearings:
        return config.bearing_fallback_sigma_rad
    antenna = np.stack([np.interp(used.t_s, t_s, initial.antenna_m[:, c]) for c in range(2)], axis=-1)
    theta, _ = predicted_theta_rad(antenna[reference], tags_m[reference], used.boresight_rad[reference])
    r = np.angle(np.exp(1j * (used.theta_rad[reference] - theta)))
    tag = np.unique(used.epc[reference], return_inverse=True)[1]
    spread = max(1.4826 * float(np.median(np.abs(r))), config.bearing_sigma_floor_rad)
    return spread * float(np.sqrt(_correlation_reads(r, tag)))


def _bearing_crossings(problem: _Problem, knots: np.ndarray, first: int, targets: list[str]
                       ) -> dict[str, np.ndarray]:
    """Where each target's bearings meet (`polo.sar.bearings.triangulate`), from the path ``knots``; targets
    with fewer than three bearings are left out."""
    antenna = problem.bearing_antenna(knots)
    world = problem.b_boresight - problem.b_theta
    out = {}
    for i, e in enumerate(targets):
        mine = problem.b_tag_of == first + i
        if mine.sum() >= 3:
            out[e] = triangulate(antenna[mine], world[mine])
    return out


def _target_score(problem: _Problem, knots: np.ndarray, tag: int, position_m: np.ndarray,
                  response: PhaseResponse, correlation_reads: float) -> float:
    """A target's misfit at ``position_m`` on the path ``knots``: its phases' chord misfit (offsets per group
    at their circular means) per independent read (over ``correlation_reads``), plus its bearings' misfit."""
    rows = np.flatnonzero(problem.tag_of == tag)
    antenna = problem.antenna(knots)[rows]
    value, _ = problem.psi_rows(rows, antenna, np.repeat(position_m[None, :], rows.size, axis=0), response)
    res = problem.phase_rad[rows] - value
    _, group = np.unique(problem.group_of[rows], return_inverse=True)
    offset = np.angle(np.bincount(group, np.cos(res)) + 1j * np.bincount(group, np.sin(res)))
    phase = float(np.sum(_chord(np.angle(np.exp(1j * (res - offset[group])))) ** 2)) / problem.sigma_phase**2
    mine = problem.b_tag_of == tag
    theta, _ = predicted_theta_rad(problem.bearing_antenna(knots)[mine],
                                   np.repeat(position_m[None, :], int(mine.sum()), axis=0), problem.b_boresight[mine])
    g, _ = cauchy_residual(np.angle(np.exp(1j * (problem.b_theta[mine] - theta))), problem.bearing_scale)
    return phase / correlation_reads + float(np.sum(g**2)) / problem.sigma_bearing**2


def _correlation_reads(residual_rad: np.ndarray, tag_of: np.ndarray, max_lag: int = 200) -> float:
    """The integrated autocorrelation time (in reads, >= 1) of each tag's residuals in time order, 1 + 2 sum of
    the autocorrelation up to its first non-positive lag, averaged over the tags weighted by their reads."""
    total, weight = 0.0, 0
    for t in np.unique(tag_of):
        r = residual_rad[tag_of == t]
        r = r - r.mean()
        var = float(r @ r)
        if r.size < 4 or var <= 0.0:
            continue
        lags = min(max_lag, r.size - 1)
        rho = np.array([float(r[:-lag] @ r[lag:]) / var for lag in range(1, lags + 1)])
        stop = int(np.argmax(rho <= 0.0)) if (rho <= 0.0).any() else rho.size
        total += r.size * (1.0 + 2.0 * float(rho[:stop].sum()))
        weight += r.size
    return max(total / weight, 1.0) if weight else 1.0


def _reference_check(problem: _Problem, knots: np.ndarray, tags: np.ndarray, references: int,
                     response: PhaseResponse, iterations: int = 5) -> np.ndarray:
    """The reference tags as check points: each one located by Gauss-Newton on the joint path as if its place
    were unknown (its channel offsets eliminated); their displacements (R, 2) from the known places are the error
    that no residual shows (multipath bends a tag's phase history smoothly). The path was fitted to these tags,
    so they are a lower bound of that error for a target."""
    antenna = problem.antenna(knots)
    mine = problem.tag_of < references
    tag_of, group = problem.tag_of[mine], problem.group_of[mine]
    groups = problem.n_groups
    moved = tags.copy()
    for _ in range(iterations):
        value, grad = problem.psi(antenna, moved, response)
        res = problem.phase_rad[mine] - value[mine]
        off = np.angle(np.bincount(group, np.cos(res), groups) + 1j * np.bincount(group, np.sin(res), groups))
        r = np.angle(np.exp(1j * (res - off[group])))
        count = np.maximum(np.bincount(group, minlength=groups), 1)
        j = -grad[mine]
        j = j - np.stack([np.bincount(group, j[:, c], groups) / count for c in range(2)], axis=-1)[group]
        a = np.zeros((references, 2, 2))
        np.add.at(a, tag_of, j[:, :, None] * j[:, None, :])
        b = np.zeros((references, 2))
        np.add.at(b, tag_of, j * r[:, None])
        step = np.linalg.solve(a + 1e-9 * np.eye(2), b[..., None])[..., 0]
        moved[:references] += np.clip(step, -0.05, 0.05)
    return moved[:references] - tags[:references]


def _path_floor(problem: _Problem, knots: np.ndarray, tags: np.ndarray, displacement_m: np.ndarray) -> np.ndarray:
    """The path's error floor at each knot (K, 2, 2) from the reference tags' displacements: a translation of the
    path moves every SAR image by as much, while the room's multipath moves each tag's image its own way. So the
    floor is the outer product of the weighted mean displacement of the reference tags seen from near the knot
    (the path's offset the residuals cannot show) plus their scatter about it over the effective number of tags
    (that mean's own uncertainty). Each reference tag read on the knot's segment weighs by cos^2 of its angle off
    the path's normal (the broadside part of an aperture carries its position); knot 0 is the known start."""
    references = displacement_m.shape[0]
    seen = np.zeros((problem.directions.size, references), dtype=bool)
    mine = problem.tag_of < references
    seen[problem.segment_of[mine], problem.tag_of[mine]] = True
    knot_segment = np.zeros(knots.shape[0], dtype=int)
    knot_segment[problem.knot_of] = problem.segment_of
    knot_segment[problem.knot_of + 1] = np.maximum(knot_segment[problem.knot_of + 1], problem.segment_of)
    u = np.stack([np.cos(problem.directions), np.sin(problem.directions)], axis=-1)[knot_segment]
    rel = tags[None, :references] - knots[:, None, :]
    along = np.einsum("krc,kc->kr", rel, u)
    across = rel[..., 0] * u[:, None, 1] - rel[..., 1] * u[:, None, 0]
    weight = across**2 / np.maximum(along**2 + across**2, 1e-12) * seen[knot_segment]
    total = weight.sum(axis=1)
    ok = total > 0
    w = weight[ok] / total[ok, None]
    mean = w @ displacement_m
    spread = displacement_m[None, :, :] - mean[:, None, :]
    scatter = np.einsum("kr,kri,krj->kij", w, spread, spread)
    effective = 1.0 / np.maximum(np.sum(w**2, axis=1), 1e-12)
    floor = np.zeros((knots.shape[0], 2, 2))
    floor[ok] = np.einsum("ki,kj->kij", mean, mean) + scatter / effective[:, None, None]
    floor[0] = 0.0
    return floor


def _result(problem: _Problem, solution, reports: PhaseReports, b: sparse.csr_matrix, knot_t: np.ndarray,
            names: list[str], targets: list[str], response: PhaseResponse, n_lin: int) -> JointResult:
    """Positions, covariances s^2 (J^T J)^-1 and the targets' confidence at the solution."""
    x = solution.x
    knots, _, tags, _ = problem.unpack(x)
    j = solution.jac
    info = (j.T @ j).toarray() if sparse.issparse(j) else j.T @ j
    dof = max(solution.fun.size - x.size, 1)
    phase = problem.phase_residual(x, response)[0]
    # multipath bends neighbouring reads alike: (J^T J)^-1 counts them as independent, so the covariance is
    # scaled by the residuals' integrated autocorrelation time as well (the reads per independent one)
    scale = max(float(np.sum(solution.fun**2)) / dof, 1.0) * _correlation_reads(phase, problem.tag_of)
    cov = scale * np.linalg.pinv(info, rcond=1e-12, hermitian=True)
    # trajectory: knot 0 is the known start (no variance); a read's position mixes its two knots
    nk = knot_t.size - 1
    knot_cov = np.zeros((knot_t.size, knot_t.size, 2, 2))
    knot_cov[1:, 1:] = cov[:2 * nk, :2 * nk].reshape(nk, 2, nk, 2).transpose(0, 2, 1, 3)
    i, w = _hat(reports.t_s, knot_t)
    wa, wb = (1.0 - w)[:, None, None], w[:, None, None]
    local_cov = (wa**2 * knot_cov[i, i] + wa * wb * (knot_cov[i, i + 1] + knot_cov[i + 1, i])
                 + wb**2 * knot_cov[i + 1, i + 1])
    first = len(names) - len(targets)
    out_m, out_cov, coherence, reasons = {}, {}, {}, {}
    displacement = _reference_check(problem, knots, tags, first, response)
    seen = np.isin(np.arange(first), problem.tag_of)
    floor = (np.einsum("ri,rj->ij", displacement[seen], displacement[seen]) / seen.sum() if seen.any()
             else np.zeros((2, 2)))
    knot_floor = _path_floor(problem, knots, tags, displacement)
    antenna_cov = local_cov + (1.0 - w)[:, None, None] * knot_floor[i] + w[:, None, None] * knot_floor[i + 1]

    def coherence_of(tag: int) -> tuple[float, int]:
        mine = problem.tag_of == tag
        return (float(np.abs(np.mean(np.exp(1j * phase[mine])))) if mine.any() else 0.0), int(mine.sum())

    warnings = []
    reference_coherence = []
    for r, epc in enumerate(names[:first]):
        coh, reads = coherence_of(r)
        if reads:
            reference_coherence.append(coh)
        if reads and coh < MIN_REFERENCE_COHERENCE:
            warnings.append(f"reference tag {epc} fits poorly at its known place (coherence {coh:.2f}): check its "
                            "position, or leave it out")
    # the reference tags show how well a tag at its true place fits in this room on this pass
    threshold = max(MIN_COHERENCE, REFERENCE_COHERENCE_SHARE * float(np.median(reference_coherence))
                    if reference_coherence else MIN_COHERENCE)
    for t, epc in enumerate(targets):
        c = n_lin + 2 * t
        coh, reads = coherence_of(first + t)
        why = []
        if reads < MIN_TARGET_READS:
            why.append(f"only {reads} usable reads (fewer than {MIN_TARGET_READS})")
        if coh < threshold:
            why.append(f"phases fit poorly (coherence {coh:.2f} < {threshold:.2f}, {REFERENCE_COHERENCE_SHARE} of "
                       "the reference tags' median)")
        out_m[epc] = tags[first + t].copy()
        out_cov[epc] = cov[c:c + 2, c:c + 2] + floor
        coherence[epc] = coh
        reasons[epc] = tuple(why)
    if not solution.success:
        warnings.append(f"the solver stopped before converging ({solution.message})")
    return JointResult(antenna_m=b @ knots, antenna_covariance_m2=antenna_cov,
                       knot_t_s=knot_t, knot_m=knots, targets_m=out_m, target_covariance_m2=out_cov,
                       coherence=coherence, reasons=reasons, phase_rms_rad=float(np.sqrt(np.mean(phase**2))),
                       success=bool(solution.success), warnings=tuple(warnings), bearings_used=problem.b_tag_of.size,
                       bearing_sigma_rad=problem.sigma_bearing if problem.b_tag_of.size else float("nan"),
                       antenna_local_covariance_m2=local_cov)

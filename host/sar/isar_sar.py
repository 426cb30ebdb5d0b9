"""ISAR-SAR: the loop that tunes ISAR against the reference tags, then SAR of the targets on its trajectory.

For each straight segment of the path (an L-shaped path splits at its turn, ISAR-SAR Sec. III-B) the loop of
Sec. III-C runs ISAR (`polo.sar.isar`) over a grid of step ranges (l_min, l_max) and direction ranges
theta +- w, locates every reference tag by SAR on each estimated trajectory and keeps the trajectory whose
reference tags land closest to their known places (Fig. 3.2; the full grid is searched, so no expected
error E is needed). A later segment starts where the earlier one ended. Targets are then located by SAR
(eq. 1-13) on the kept trajectory: one hologram per segment on a common grid, multiplied (eq. 12), the
maximum is the tag (eq. 13). The step ranges are scaled by the odometry's mean speed and the direction range
is centred on the odometry's direction of each segment: odometry sets the scale, ISAR the positions.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace

import numba
import numpy as np

from polo.array import SPEED_OF_LIGHT_M_S
from polo.errors import EstimationError, PoloError
from polo.sar.aoa import PhaseResponse
from polo.sar.aperture import Aperture, build_aperture
from polo.sar.isar import IsarConfig, ReferenceReads, Trajectory, isar
from polo.sar.reports import PhaseReports


@dataclass(frozen=True)
class IsarSarConfig:
    """The loop's grid (step range factors of the odometry's step, direction half-widths), the epoch, the SAR
    grids (coarse, fine, m), the reach of the target search zone in front of the antenna and its nearest
    range (m), the reference tags' search box half-width (m), and the turn (rad) and the corner's offset from
    the chord (m) that split a path."""

    epoch_s: float = 0.25
    l_min_factors: tuple[float, ...] = (0.9, 0.95)
    l_max_factors: tuple[float, ...] = (1.05, 1.1)
    theta_half_widths_rad: tuple[float, ...] = tuple(np.deg2rad([1.0, 3.0]))
    coarse_m: float = 0.03
    fine_m: float = 0.005
    reach_m: float = 2.6
    min_range_m: float = 0.3
    reference_box_m: float = 0.3
    split_turn_rad: float = np.deg2rad(30.0)
    split_offset_m: float = 0.15
    response: PhaseResponse = field(default_factory=PhaseResponse)


@dataclass(frozen=True)
class Segment:
    """A straight part of the path: reads with t0_s <= t <= t1_s, the odometry's direction of motion and the
    antenna boresight (rad from +x; NaN when the log has no heading)."""

    t0_s: float
    t1_s: float
    direction_rad: float
    boresight_rad: float

    def mask(self, reports: PhaseReports) -> np.ndarray:
        return (reports.t_s >= self.t0_s) & (reports.t_s <= self.t1_s)


@dataclass(frozen=True)
class IsarSarResult:
    """The segments, each one's kept trajectory, its ISAR parameters and its reference tags' mean SAR error
    (m, the loop's residual), the antenna position of every read (N, 2) and the targets' positions."""

    segments: list[Segment]
    trajectories: list[Trajectory]
    parameters: list[IsarConfig]
    reference_error_m: list[float]
    antenna_m: np.ndarray
    targets_m: dict[str, np.ndarray]


def split_path(reports: PhaseReports, turn_rad: float = np.deg2rad(30.0), offset_m: float = 0.15) -> list[Segment]:
    """Straight segments of the odometry path: split at the read farthest from the chord while it lies more
    than ``offset_m`` off it (well above odometry noise) and the legs either side turn by more than
    ``turn_rad`` (Sec. V: the L splits at its turning point)."""
    pos, t = reports.positions_m, reports.t_s
    length = float(np.linalg.norm(pos[-1] - pos[0])) if len(reports) else 0.0
    wavelength = float(np.median(SPEED_OF_LIGHT_M_S / reports.channel_hz)) if len(reports) else np.nan
    if not length >= wavelength:
        raise PoloError(f"the path is {length:.3f} m long, shorter than a wavelength ({wavelength:.3f} m); "
                        "ISAR-SAR needs the robot to drive at least a wavelength past the tags")
    cuts = [0, len(reports) - 1]
    changed = True
    while changed:
        changed = False
        for a, b in itertools.pairwise(list(cuts)):
            chord = pos[b] - pos[a]
            rel = pos[a:b + 1] - pos[a]
            off = np.abs(rel[:, 0] * chord[1] - rel[:, 1] * chord[0]) / max(np.linalg.norm(chord), 1e-9)
            i = a + int(np.argmax(off))
            if a < i < b and off[i - a] > offset_m and _turn(pos[i] - pos[a], pos[b] - pos[i]) > turn_rad:
                cuts = sorted([*cuts, i])
                changed = True
                break
    heading = reports.heading_rad
    segments = []
    for a, b in itertools.pairwise(cuts):
        start = a if a == 0 else a + 1
        d = pos[b] - pos[start]
        h = heading[start:b + 1]
        h = h[np.isfinite(h)]
        boresight = float(np.arctan2(np.sin(h).mean(), np.cos(h).mean())) if h.size else float("nan")
        segments.append(Segment(float(t[start]), float(t[b]), float(np.arctan2(d[1], d[0])), boresight))
    return segments


def _turn(u: np.ndarray, v: np.ndarray) -> float:
    return float(abs(np.arctan2(u[0] * v[1] - u[1] * v[0], u @ v)))


@numba.njit(cache=True, nogil=True, fastmath=True)
def _hologram(positions, k2, reference, group, groups, measured, cells, out):  # pragma: no cover
    acc = np.empty(groups, dtype=np.complex128)
    d_ref = np.empty(groups)
    first = np.empty(groups, dtype=np.int64)
    for m in range(positions.shape[0]):
        first[group[m]] = reference[m]
    for i in range(cells.shape[0]):
        acc[:] = 0.0
        cx = cells[i, 0]
        cy = cells[i, 1]
        # each channel's reference distance once: every read on that channel shares it
        for g in range(groups):
            r = first[g]
            d_ref[g] = np.sqrt((cx - positions[r, 0]) ** 2 + (cy - positions[r, 1]) ** 2)
        for m in range(positions.shape[0]):
            d = np.sqrt((cx - positions[m, 0]) ** 2 + (cy - positions[m, 1]) ** 2)
            phi = k2[m] * (d - d_ref[group[m]]) - measured[m]
            acc[group[m]] += complex(np.cos(phi), -np.sin(phi))
        total = 0.0
        for g in range(groups):
            total += abs(acc[g])
        out[i] = total / positions.shape[0]


def hologram_cells(aperture: Aperture, cells_m: np.ndarray) -> np.ndarray:
    """The per-channel hologram of `polo.sar.hologram` (eq. 10-11 per channel, magnitudes summed over channels)
    on arbitrary cells (C, 2) in the antenna positions' frame, so that segments' maps share one grid; (C,) in
    [0, 1]."""
    _, group = np.unique(aperture.reference, return_inverse=True)
    out = np.empty(cells_m.shape[0])
    _hologram(np.ascontiguousarray(aperture.positions_m), 2.0 * aperture.wavenumber_rad_m,
              aperture.reference.astype(np.int64), group.astype(np.int64), int(group.max()) + 1,
              aperture.phase_rad - aperture.phase_rad[aperture.reference], np.ascontiguousarray(cells_m), out)
    return out


def _box(centre_m: np.ndarray, half_m: float, spacing_m: float) -> np.ndarray:
    axis = np.arange(-half_m, half_m + spacing_m / 2, spacing_m)
    gx, gy = np.meshgrid(centre_m[0] + axis, centre_m[1] + axis)
    return np.stack([gx.ravel(), gy.ravel()], axis=-1)


def _locate(apertures: list[Aperture], cells_m: np.ndarray, fine_m: float, coarse_m: float) -> np.ndarray:
    """argmax of the product of the segments' holograms (eq. 12-13), coarse grid then a fine box."""
    def product(cells: np.ndarray) -> np.ndarray:
        p = np.ones(cells.shape[0])
        for ap in apertures:
            p *= hologram_cells(ap, cells)
        return p

    coarse = cells_m[int(np.argmax(product(cells_m)))]
    fine = _box(coarse, coarse_m, fine_m)
    return fine[int(np.argmax(product(fine)))]


def _apertures(reports: PhaseReports, epc: str, segments: list[Segment]) -> list[Aperture]:
    out = []
    for seg in segments:
        try:
            out.append(build_aperture(reports.select(seg.mask(reports)), epc))
        except EstimationError:
            continue
    return out


def _zone(antenna_m: np.ndarray, reports: PhaseReports, segments: list[Segment], config: IsarSarConfig
          ) -> np.ndarray:
    """Target search cells: in front of every segment's antenna (its boresight side, both sides without a
    heading), from ``min_range_m`` to ``reach_m``, on the coarse grid."""
    lo = antenna_m.min(axis=0) - config.reach_m
    hi = antenna_m.max(axis=0) + config.reach_m
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], config.coarse_m), np.arange(lo[1], hi[1], config.coarse_m))
    cells = np.stack([gx.ravel(), gy.ravel()], axis=-1)
    keep = np.ones(cells.shape[0], dtype=bool)
    for seg in segments:
        p = antenna_m[seg.mask(reports)]
        u = np.array([np.cos(seg.direction_rad), np.sin(seg.direction_rad)])
        n = np.array([-u[1], u[0]])
        if np.isfinite(seg.boresight_rad) and np.array([np.cos(seg.boresight_rad), np.sin(seg.boresight_rad)]
                                                       ) @ n < 0:
            n = -n
        depth = (cells - p[0]) @ n
        if not np.isfinite(seg.boresight_rad):
            depth = np.abs(depth)
        along = (cells - p[0]) @ u
        span = (p - p[0]) @ u
        keep &= (depth >= config.min_range_m) & (depth <= config.reach_m)
        keep &= (along >= span.min() - config.reach_m / 2) & (along <= span.max() + config.reach_m / 2)
    if not keep.any():
        raise PoloError("the target search zone is empty: the path's segments face away from each other")
    return cells[keep]


def sar_targets(reports: PhaseReports, antenna_m: np.ndarray, segments: list[Segment], epcs: set[str],
                config: IsarSarConfig = IsarSarConfig()) -> dict[str, np.ndarray]:
    """SAR (eq. 1-13) of tags ``epcs`` with the antenna at ``antenna_m`` (N, 2) for every read of ``reports``."""
    moved = replace(reports, x_m=antenna_m[:, 0].copy(), y_m=antenna_m[:, 1].copy())
    cells = _zone(antenna_m, reports, segments, config)
    out = {}
    for epc in sorted(epcs):
        apertures = _apertures(moved, epc, segments)
        if apertures:
            out[epc] = _locate(apertures, cells, config.fine_m, config.coarse_m)
    return out


def _reference_error(reports: PhaseReports, positions_m: np.ndarray, references_m: dict[str, np.ndarray],
                     config: IsarSarConfig) -> float:
    """Mean distance of the reference tags' SAR positions from their known places (Sec. III-C's check)."""
    moved = replace(reports, x_m=positions_m[:, 0].copy(), y_m=positions_m[:, 1].copy())
    errors = []
    for epc, known in references_m.items():
        try:
            ap = build_aperture(moved, epc)
        except EstimationError:
            continue
        known = np.asarray(known, dtype=float)[:2]
        cells = _box(known, config.reference_box_m, config.coarse_m)
        errors.append(np.linalg.norm(_locate([ap], cells, config.fine_m, config.coarse_m) - known))
    return float(np.mean(errors)) if errors else float("inf")


def isar_sar(reports: PhaseReports, references_m: dict[str, np.ndarray], start_m: np.ndarray,
             config: IsarSarConfig = IsarSarConfig(), *, start_t_s: float | None = None) -> IsarSarResult:
    """The ISAR-SAR loop from the known initial position ``start_m`` (at ``start_t_s``, default the first
    read), then SAR of every tag that is not a reference."""
    if len(reports) == 0:
        raise PoloError("the phase log is empty; ISAR-SAR needs the reads of a drive past the tags")
    segments = split_path(reports, config.split_turn_rad, config.split_offset_m)
    antenna = np.full((len(reports), 2), np.nan)
    trajectories, parameters, residuals = [], [], []
    position = np.asarray(start_m, dtype=float)
    t_start = float(reports.t_s[0]) if start_t_s is None else start_t_s
    odo = reports.positions_m
    for i, seg in enumerate(segments):
        mask = seg.mask(reports)
        part = reports.select(mask)
        reads = ReferenceReads.from_reports(part, references_m)
        t0 = t_start if i == 0 else seg.t0_s
        if i:
            # the robot's motion between segments (a turn in place, ideally nothing) from odometry
            position = position + odo[np.flatnonzero(mask)[0]] - odo[np.flatnonzero(segments[i - 1].mask(
                reports))[-1]]
        speed = np.linalg.norm(part.positions_m[-1] - part.positions_m[0]) / max(seg.t1_s - seg.t0_s, 1e-9)
        step = speed * config.epoch_s
        best: tuple[float, Trajectory, IsarConfig] | None = None
        for lo, hi, w in itertools.product(config.l_min_factors, config.l_max_factors, config.theta_half_widths_rad):
            isar_config = IsarConfig(config.epoch_s, (lo * step, hi * step),
                                     (seg.direction_rad - w, seg.direction_rad + w))
            trajectory = isar(reads, position, t0, seg.t1_s, isar_config, config.response)
            error = _reference_error(part, trajectory.at(part.t_s), references_m, config)
            if best is None or error < best[0]:
                best = (error, trajectory, isar_config)
        assert best is not None
        residuals.append(best[0])
        trajectories.append(best[1])
        parameters.append(best[2])
        antenna[mask] = best[1].at(reports.t_s[mask])
        position = best[1].at(np.array([seg.t1_s]))[0]
    targets = set(reports.epcs()) - set(references_m)
    return IsarSarResult(segments, trajectories, parameters, residuals, antenna,
                         sar_targets(reports, antenna, segments, targets, config))

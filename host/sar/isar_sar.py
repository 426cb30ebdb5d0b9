"""ISAR-SAR: the loop that tunes ISAR against the reference tags, then SAR of the targets on its trajectory.

For each straight segment of the path (an L-shaped path splits at its turn, ISAR-SAR Sec. III-B) the loop of
Sec. III-C runs ISAR (`polo.sar.isar`) over a grid of step ranges (l_min, l_max) and direction ranges
theta +- w, locates every reference tag by SAR on each estimated trajectory and keeps the trajectory whose
reference tags land closest to their known places (Fig. 3.2; the full grid is searched, so no expected
error E is needed). A later segment starts where the earlier one ended. Targets are then located by SAR
(eq. 1-13) on the kept trajectory: one hologram per segment on a common grid, multiplied (eq. 12), the
maximum is the tag (eq. 13). The step ranges are scaled by the odometry's mean speed and the direction range
is centred on the odometry's direction of each segment: odometry sets the scale, ISAR the positions.

Where this departs from the paper, and why:
- SAR uses the antenna's AoA phase response (PEC eq. 13), as ISAR does (eq. 21): on the L's second leg the
  nearer targets are seen up to ~75 deg off broadside, where the phase centre's response is of the order of
  a radian (the emulated antenna's: 0.9 rad at 45 deg); on the emulated L (seeds 0-3) the targets' mean error
  went from 5.4 to 3.7 cm.
- The target zone keeps cells in front of every segment but within reach of any one: the L's far tags lie
  farther from its second leg than from its first, and an intersection of reaches cut them out (20-44 cm errors).
- The coarse grid is scored on every ``coarse_stride``-th read (the main lobe is as wide, the sidelobes a
  little higher), the fine boxes on every read, in two steps (3 cm -> 1 cm -> 5 mm): the same fixes at a
  fraction of the CPU time.
- A later segment starts where the earlier one was estimated to end and inherits that error as an offset of its
  whole trajectory (the paper's L is searched from the turn's estimated position and nothing corrects it). The
  reference tags seen from that segment show the offset: after the loop, the segment's trajectory is shifted by
  their mean SAR displacement (``reanchor``). On the emulated L (seeds 100-105, not the reported 0-9) the
  targets' mean error went from 5.4 to 1.9 cm. The first segment keeps its known start.
- A reference tag that lands on its search box's edge, or a segment whose reference tags land on average
  more than ``max_reference_error_m`` off, is reported in ``IsarSarResult.reasons`` (a wrong known place, a
  moved tag, or a path that turns more than the step search allows).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace

import numpy as np

from polo.array import SPEED_OF_LIGHT_M_S
from polo.errors import EstimationError, PoloError
from polo.protocol.phase_reports import PhaseReports
from polo.sar.aoa import PhaseResponse
from polo.sar.aperture import Aperture, build_aperture
from polo.sar.hologram import hologram_cells
from polo.sar.isar import IsarConfig, ReferenceReads, Trajectory, isar


@dataclass(frozen=True)
class IsarSarConfig:
    """The loop's grid (step range factors of the odometry's step, direction half-widths), the epoch, the SAR
    grids (coarse, fine, m) and the thinning of the reads for the coarse one, the reach of the target search
    zone in front of the antenna and its nearest range (m), the reference tags' search box half-width (m), the
    turn (rad) and the corner's offset from the chord (m) that split a path, the loop's residual above which the
    trajectory is flagged (m), whether later segments are re-anchored on the reference tags, and the antenna's AoA
    phase response (PEC eq. 13), used by ISAR and by SAR alike."""

    epoch_s: float = 0.25
    l_min_factors: tuple[float, ...] = (0.9, 0.95)
    l_max_factors: tuple[float, ...] = (1.05, 1.1)
    theta_half_widths_rad: tuple[float, ...] = tuple(np.deg2rad([1.0, 3.0]))
    coarse_m: float = 0.03
    coarse_stride: int = 6
    fine_m: float = 0.005
    reach_m: float = 2.6
    min_range_m: float = 0.3
    reference_box_m: float = 0.2
    split_turn_rad: float = np.deg2rad(30.0)
    split_offset_m: float = 0.15
    max_reference_error_m: float = 0.1
    reanchor: bool = True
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
    (m, the loop's residual), the antenna position of every read (N, 2), the targets' positions, and why the
    trajectory is low-confidence (empty when the loop's residual is small)."""

    segments: list[Segment]
    trajectories: list[Trajectory]
    parameters: list[IsarConfig]
    reference_error_m: list[float]
    antenna_m: np.ndarray
    targets_m: dict[str, np.ndarray]
    reasons: tuple[str, ...] = ()

    @property
    def low_confidence(self) -> bool:
        return bool(self.reasons)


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


def _box(centre_m: np.ndarray, half_m: float, spacing_m: float) -> np.ndarray:
    """A square grid ``spacing_m`` apart, symmetric about ``centre_m``, at least ``half_m`` to each side."""
    axis = spacing_m * np.arange(-np.ceil(half_m / spacing_m - 1e-9), np.ceil(half_m / spacing_m - 1e-9) + 1)
    gx, gy = np.meshgrid(centre_m[0] + axis, centre_m[1] + axis)
    return np.stack([gx.ravel(), gy.ravel()], axis=-1)


def _locate(apertures: list[tuple[Aperture, Aperture]], cells_m: np.ndarray, config: IsarSarConfig) -> np.ndarray:
    """argmax of the product of the segments' holograms (eq. 12-13, with ISAR's AoA response: eq. 21's phase
    model): on the coarse grid from the thinned apertures, then on a fine box from every read."""
    def product(cells: np.ndarray, which: int) -> np.ndarray:
        p = np.ones(cells.shape[0])
        for pair in apertures:
            p *= hologram_cells(pair[which], cells, config.response)
        return p

    best = cells_m[int(np.argmax(product(cells_m, 0)))]
    # two refinements (coarse -> twice fine -> fine): a third of the cells of one fine box of the coarse cell
    for half, spacing in ((config.coarse_m, 2.0 * config.fine_m), (2.0 * config.fine_m, config.fine_m)):
        box = _box(best, half, spacing)
        best = box[int(np.argmax(product(box, 1)))]
    return best


def _aperture_pair(reports: PhaseReports, epc: str, stride: int) -> tuple[Aperture, Aperture]:
    """Tag ``epc``'s aperture thinned to every ``stride``-th read (for the coarse grid: the main lobe is as
    wide with fewer reads, the sidelobes a little higher) and whole; EstimationError when too few reads."""
    full = build_aperture(reports, epc)
    tag = reports.tag(epc)
    try:
        return build_aperture(tag.select(np.arange(len(tag)) % stride == 0), epc), full
    except EstimationError:
        return full, full


def _apertures(reports: PhaseReports, epc: str, segments: list[Segment], stride: int
               ) -> list[tuple[Aperture, Aperture]]:
    out = []
    for seg in segments:
        try:
            out.append(_aperture_pair(reports.select(seg.mask(reports)), epc, stride))
        except EstimationError:
            continue
    return out


def _zone(antenna_m: np.ndarray, reports: PhaseReports, segments: list[Segment], config: IsarSarConfig
          ) -> np.ndarray:
    """Target search cells on the coarse grid: on the boresight side of every segment (both sides without a
    heading) at least ``min_range_m`` from it, and within ``reach_m`` of at least one segment (a tag
    in front of the L's first leg can lie farther than that from its second leg: every segment must see it
    from the front, not from near)."""
    lo = antenna_m.min(axis=0) - config.reach_m
    hi = antenna_m.max(axis=0) + config.reach_m
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], config.coarse_m), np.arange(lo[1], hi[1], config.coarse_m))
    cells = np.stack([gx.ravel(), gy.ravel()], axis=-1)
    front = np.ones(cells.shape[0], dtype=bool)
    near = np.zeros(cells.shape[0], dtype=bool)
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
        front &= depth >= config.min_range_m
        near |= ((depth <= config.reach_m) & (along >= span.min() - config.reach_m / 2)
                 & (along <= span.max() + config.reach_m / 2))
    keep = front & near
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
        apertures = _apertures(moved, epc, segments, config.coarse_stride)
        if apertures:
            out[epc] = _locate(apertures, cells, config)
    return out


def sar_refine(reports: PhaseReports, antenna_m: np.ndarray, segments: list[Segment],
               around_m: dict[str, np.ndarray], half_m: float, config: IsarSarConfig = IsarSarConfig()
               ) -> dict[str, np.ndarray]:
    """SAR of each tag of ``around_m`` in a box of half-width ``half_m`` around its given position."""
    moved = replace(reports, x_m=antenna_m[:, 0].copy(), y_m=antenna_m[:, 1].copy())
    out = {}
    for epc, centre in around_m.items():
        apertures = _apertures(moved, epc, segments, config.coarse_stride)
        if apertures:
            out[epc] = _locate(apertures, _box(np.asarray(centre, dtype=float), half_m, config.coarse_m), config)
    return out


def _reference_errors(reports: PhaseReports, positions_m: np.ndarray, references_m: dict[str, np.ndarray],
                      config: IsarSarConfig) -> dict[str, np.ndarray]:
    """Each reference tag's displacement (2,) m from its known place to its SAR position (Sec. III-C's check)."""
    moved = replace(reports, x_m=positions_m[:, 0].copy(), y_m=positions_m[:, 1].copy())
    errors = {}
    for epc, known in references_m.items():
        try:
            pair = _aperture_pair(moved, epc, config.coarse_stride)
        except EstimationError:
            continue
        known = np.asarray(known, dtype=float)[:2]
        cells = _box(known, config.reference_box_m, config.coarse_m)
        errors[epc] = _locate([pair], cells, config) - known
    return errors


def _mean_error(displacements: dict[str, np.ndarray]) -> float:
    return float(np.mean([np.linalg.norm(d) for d in displacements.values()])) if displacements else float("inf")


def _reanchor(best: tuple[float, Trajectory, IsarConfig, dict[str, np.ndarray]], config: IsarSarConfig
              ) -> tuple[float, Trajectory, IsarConfig, dict[str, np.ndarray]]:
    """A later segment starts where the earlier one was estimated to end and inherits that error as an offset
    of its whole trajectory; the reference tags seen from it show the offset: a translation of the antenna path
    moves every SAR image by as much, so the path is shifted back by the reference tags' mean displacement
    (those found inside their search box) and their displacements follow (those on its edge stay there, to be
    reported)."""
    error, trajectory, isar_config, each = best
    inside = {e for e, d in each.items() if np.linalg.norm(d) < 0.9 * config.reference_box_m}
    if len(inside) < 3:
        return best
    shift = np.mean([each[e] for e in inside], axis=0)
    moved = {e: d - shift if e in inside else d for e, d in each.items()}
    return (_mean_error(moved), replace(trajectory, positions_m=trajectory.positions_m - shift), isar_config, moved)


def isar_sar(reports: PhaseReports, references_m: dict[str, np.ndarray], start_m: np.ndarray,
             config: IsarSarConfig = IsarSarConfig(), *, start_t_s: float | None = None) -> IsarSarResult:
    """The ISAR-SAR loop from the known initial position ``start_m`` (at ``start_t_s``, default the first
    read), then SAR of every tag that is not a reference."""
    if len(reports) == 0:
        raise PoloError("the phase log is empty; ISAR-SAR needs the reads of a drive past the tags")
    segments = split_path(reports, config.split_turn_rad, config.split_offset_m)
    antenna = np.full((len(reports), 2), np.nan)
    trajectories, parameters, residuals = [], [], []
    misplaced: list[str] = []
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
        best: tuple[float, Trajectory, IsarConfig, dict[str, np.ndarray]] | None = None
        for lo, hi, w in itertools.product(config.l_min_factors, config.l_max_factors, config.theta_half_widths_rad):
            isar_config = IsarConfig(config.epoch_s, (lo * step, hi * step),
                                     (seg.direction_rad - w, seg.direction_rad + w))
            trajectory = isar(reads, position, t0, seg.t1_s, isar_config, config.response)
            each = _reference_errors(part, trajectory.at(part.t_s), references_m, config)
            error = _mean_error(each)
            if best is None or error < best[0]:
                best = (error, trajectory, isar_config, each)
        assert best is not None
        if i and config.reanchor:
            best = _reanchor(best, config)
        residuals.append(best[0])
        off = {e: float(np.linalg.norm(d)) for e, d in best[3].items()
               if np.linalg.norm(d) >= 0.9 * config.reference_box_m}
        misplaced.extend(f"reference tag {e} was not found within {config.reference_box_m} m of its known place "
                         f"(segment {i + 1}, {d:.2f} m off): check its position, or leave it out"
                         for e, d in sorted(off.items()))
        trajectories.append(best[1])
        parameters.append(best[2])
        antenna[mask] = best[1].at(reports.t_s[mask])
        position = best[1].at(np.array([seg.t1_s]))[0]
    targets = set(reports.epcs()) - set(references_m)
    misplaced.extend(f"segment {i + 1}: the reference tags land {e:.3f} m from their known places on the best "
                     f"trajectory (more than {config.max_reference_error_m} m): a known position may be wrong, a "
                     "reference tag moved, or the path turns more than the step search allows"
                     for i, e in enumerate(residuals) if not e <= config.max_reference_error_m)
    reasons = tuple(misplaced)
    return IsarSarResult(segments, trajectories, parameters, residuals, antenna,
                         sar_targets(reports, antenna, segments, targets, config), reasons)

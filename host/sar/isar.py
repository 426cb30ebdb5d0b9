"""ISAR: the reader antenna's trajectory from the phases of reference tags at known places (ISAR-SAR eq. 14-27).

Time is cut into epochs. From the position a_{t-1} at the start of epoch t the antenna makes one of the
hypothetical steps v_{t,j} = l (cos theta, sin theta) with l in [l_min, l_max] and theta in [theta_min,
theta_max] on a grid (eq. 15-16); a read at a fraction f of the epoch was taken at a_{t-1} + f v_{t,j}. Each
step is scored by the match of the reference tags' expected relative phases with the measured ones,
P_{t,j} = |sum exp(-j (dphi'_{t,j} - dphi_t))| over the epoch's reads (eq. 19-25); the best step gives a_t
(eq. 26) and the search moves on (eq. 27).

Relative phase: the paper refers each tag's phase to its first read (eq. 19); a hopping reader's offset
differs per channel, so here each read is referred to the first read of the same tag on the same channel
(PEC eq. 12). That reference read's position is the one ISAR estimated when it was read (or the hypothesis,
when it lies in the current epoch), so the estimate stays anchored to the start rather than drifting as a
random walk of step errors. The antenna's AoA phase response (PEC eq. 13) is optional; theta is measured from
the segment's direction of motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from polo.array import SPEED_OF_LIGHT_M_S
from polo.errors import EstimationError
from polo.protocol.phase_reports import PhaseReports
from polo.sar.aoa import PhaseResponse
from polo.sar.kernels import psi_at

MIN_REFERENCE_TAGS = 3
# a reference tag read fewer times than this over the pass is left out: a handful of reads ties down no epoch
MIN_REFERENCE_READS = 8


@dataclass(frozen=True)
class IsarConfig:
    """The step search: epoch length (s), step length range (m per epoch), direction range (rad from +x) and
    the number of grid values over each (eq. 15)."""

    epoch_s: float
    l_range_m: tuple[float, float]
    theta_range_rad: tuple[float, float]
    l_steps: int = 11
    theta_steps: int = 11

    def steps_m(self) -> np.ndarray:
        """The hypothetical steps v_j (J, 2) of eq. 15."""
        lengths = np.linspace(*self.l_range_m, self.l_steps)
        angles = np.linspace(*self.theta_range_rad, self.theta_steps)
        l_grid, a_grid = np.meshgrid(lengths, angles)
        return np.stack([l_grid.ravel() * np.cos(a_grid.ravel()), l_grid.ravel() * np.sin(a_grid.ravel())], axis=-1)


@dataclass(frozen=True)
class Trajectory:
    """Antenna positions (T + 1, 2) at the epoch boundaries ``t_s`` (T + 1,), and each epoch's best match
    P_{t,j} / reads in [0, 1] (NaN for an epoch without informative reads, bridged at constant velocity)."""

    t_s: np.ndarray
    positions_m: np.ndarray
    match: np.ndarray

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """Positions (N, 2) at times ``t_s``, linear between epoch boundaries (the motion within an epoch)."""
        t = np.asarray(t_s, dtype=float)
        return np.stack([np.interp(t, self.t_s, self.positions_m[:, 0]),
                         np.interp(t, self.t_s, self.positions_m[:, 1])], axis=-1)


@dataclass(frozen=True)
class ReferenceReads:
    """Reference tags' reads prepared for ISAR: time, wavenumber, tag position, channel reference index and
    measured relative phase (eq. 19) per read."""

    t_s: np.ndarray
    wavenumber_rad_m: np.ndarray
    tag_m: np.ndarray
    reference: np.ndarray
    relative_phase_rad: np.ndarray

    @classmethod
    def from_reports(cls, reports: PhaseReports, references_m: dict[str, np.ndarray]) -> ReferenceReads:
        """The reads of the known tags read at least ``MIN_REFERENCE_READS`` times in ``reports``;
        EstimationError with fewer than three such tags."""
        epcs, counts = np.unique(reports.epc[np.isin(reports.epc, list(references_m))], return_counts=True)
        seen = epcs[counts >= MIN_REFERENCE_READS]
        if seen.size < MIN_REFERENCE_TAGS:
            raise EstimationError(f"ISAR needs at least {MIN_REFERENCE_TAGS} reference tags at known places read "
                                  f"{MIN_REFERENCE_READS} times or more; {seen.size} were (of {len(references_m)} "
                                  "known; place more reference tags, drive closer or slower)")
        known = np.isin(reports.epc, seen)
        r = reports.select(known)
        tag_m = np.array([np.asarray(references_m[e], dtype=float)[:2] for e in r.epc])
        key = np.char.add(r.epc.astype(str), np.round(r.channel_hz).astype(np.int64).astype(str))
        _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
        reference = first[inverse]
        return cls(t_s=r.t_s, wavenumber_rad_m=2.0 * np.pi * r.channel_hz / SPEED_OF_LIGHT_M_S, tag_m=tag_m,
                   reference=reference, relative_phase_rad=r.phase_rad - r.phase_rad[reference])


@numba.njit(cache=True, nogil=True, fastmath=True)
def _scores(steps, start, fraction, k, tag, ref_pos, ref_fraction, moving, measured, ux, uy, coef, theta_lo,
            theta_hi, out):  # pragma: no cover
    """P_{t,j} of eq. 25 for every hypothetical step j (eq. 16-24)."""
    n = fraction.shape[0]
    anchored_psi = np.zeros(n)
    for r in range(n):
        if not moving[r]:
            anchored_psi[r] = psi_at(ref_pos[r, 0], ref_pos[r, 1], tag[r, 0], tag[r, 1], 2.0 * k[r], ux, uy, coef,
                                   theta_lo, theta_hi)
    for j in range(steps.shape[0]):
        re = 0.0
        im = 0.0
        for r in range(n):
            k2 = 2.0 * k[r]
            phi = psi_at(start[0] + fraction[r] * steps[j, 0], start[1] + fraction[r] * steps[j, 1], tag[r, 0],
                       tag[r, 1], k2, ux, uy, coef, theta_lo, theta_hi) - measured[r]
            if moving[r]:
                phi -= psi_at(start[0] + ref_fraction[r] * steps[j, 0], start[1] + ref_fraction[r] * steps[j, 1],
                            tag[r, 0], tag[r, 1], k2, ux, uy, coef, theta_lo, theta_hi)
            else:
                phi -= anchored_psi[r]
            re += np.cos(phi)
            im -= np.sin(phi)
        out[j] = np.sqrt(re * re + im * im)


def isar(reads: ReferenceReads, start_m: np.ndarray, t0_s: float, t1_s: float, config: IsarConfig,
         response: PhaseResponse = PhaseResponse()) -> Trajectory:
    """The step search of eq. 14-27 from the known pose ``start_m`` at ``t0_s`` to ``t1_s``."""
    if t1_s - t0_s < config.epoch_s:
        raise EstimationError(f"ISAR over {t1_s - t0_s:.3f} s is shorter than one epoch ({config.epoch_s} s)")
    epochs = int(np.ceil((t1_s - t0_s) / config.epoch_s))
    bounds = t0_s + config.epoch_s * np.arange(epochs + 1)
    steps = config.steps_m()
    mid = np.mean(config.theta_range_rad)
    direction = np.array([np.cos(mid), np.sin(mid)])
    inside = (reads.t_s >= t0_s) & (reads.t_s <= t1_s)
    epoch_of = np.where(inside, np.minimum(((reads.t_s - t0_s) // config.epoch_s).astype(int), epochs - 1), -1)
    fraction = (reads.t_s - bounds[np.clip(epoch_of, 0, epochs)]) / config.epoch_s
    read_pos = np.full((reads.t_s.size, 2), np.nan)
    positions = np.empty((epochs + 1, 2))
    positions[0] = start_m
    match = np.full(epochs, np.nan)
    velocity = np.array([np.mean(config.l_range_m) * np.cos(mid), np.mean(config.l_range_m) * np.sin(mid)])
    coef = np.zeros(0) if response.is_identity else np.asarray(response.coefficients, dtype=float)
    theta_lo, theta_hi = float(response.theta_min_rad), float(response.theta_max_rad)
    score = np.empty(steps.shape[0])
    order = np.argsort(epoch_of, kind="stable")
    cuts = np.searchsorted(epoch_of[order], np.arange(epochs + 1))
    for e in range(epochs):
        rows = order[cuts[e]:cuts[e + 1]]
        ref = reads.reference[rows]
        informative = ref != rows
        # a reference read earlier than this epoch is anchored where ISAR put it; one inside moves with v_j
        anchored = informative & (epoch_of[ref] < e)
        moving = informative & ~anchored
        if informative.any():
            use = rows[informative]
            ref_use = ref[informative]
            _scores(steps, positions[e], fraction[use], reads.wavenumber_rad_m[use], reads.tag_m[use],
                    read_pos[ref_use], fraction[ref_use], np.ascontiguousarray(moving[informative]),
                    reads.relative_phase_rad[use], direction[0], direction[1], coef, theta_lo, theta_hi, score)
            best = int(np.argmax(score))
            velocity = steps[best]
            match[e] = score[best] / use.size
        positions[e + 1] = positions[e] + velocity
        read_pos[rows] = positions[e] + fraction[rows, None] * velocity
    return Trajectory(t_s=bounds, positions_m=positions, match=match)

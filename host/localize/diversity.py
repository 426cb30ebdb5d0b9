"""Frequency and motion diversity beyond the paper: one far-range direction from several snapshots of one object,
taken on a hopping reader's channels (POLO's future work, section VIII) and from robot poses along the path.

Each snapshot ("look") is matched against the calibrated far-field manifold, element amplitudes included
(:class:`~polo.localize.equivalent_array.CalibratedManifold`), as a normalised beamformer
B_l(theta) = |a_l(theta)^H h^c_l|^2 / (|a_l|^2 |h^c_l|^2) in [0, 1], the single-path maximum-likelihood
criterion. In a room the coherent reflections bias each look's peak by an amount that depends on their phase
against the line of sight; the phase changes with the carrier (by 2 pi delta_f delta_L / c for an excess path
delta_L) and with the pose, so the bias averages out of the sum of the looks' spectra while the line of sight,
common to all of them, stays (frequency and spatial smoothing of the interference, Shan, Wax & Kailath,
IEEE T-ASSP 33(4), 1985, in its incoherent form).

Channels: a look on carrier f is calibrated with its channel's CCC reference and matched against the envelope
and equivalent array u(theta) of its channel's far model (:meth:`polo.calibration.model.Calibration.far_model`,
fitted at that channel's wavelength), with the phase ramp exp(j k_f u(theta) i) at f (eq. 12 with k = 2 pi f / c;
u(theta) is a path difference in metres). A channel the file does not hold is served by the nearest calibrated
one, its ramp moved to f; with a one-channel file that is every look, and the coupling's own change over the band
is then not modelled.

Poses: looks from poses other than the first are mapped through odometry. For an object at (theta, r) from the
first pose, look l at believed pose p_l and heading psi_l sees it at the bearing of R(-psi_l)(r u(theta) - p_l);
the fused spectrum S(theta, r) = sum_l B_l(bearing_l(theta, r)) is maximised over a range grid too, and the
direction from the first pose is reported.

Line of sight by delay: the sum of spectra resolves an aisle's wall images but cannot tell which path is the
line of sight, and a 1.2-1.5 m excess path turns by only ~0.8 rad across the FCC band, so it does not average
out. When the looks span three channels or more, the paths are fitted jointly to all looks and the earliest one
with adequate power is taken (:mod:`polo.localize.delay`; with motion, each path's phase change with the pose is
taken out by odometry first). Measured on development rooms (seeds 2000-2001, 20 objects, --hop fcc): warehouse
17.2 -> 1.8 deg and 29.5 -> 2.9 deg, corridor 6.8 -> 2.7, room 3.5 -> 2.4 (with 0.5 m of motion 2.1 -> 1.2).

Near range (:class:`NearFusion`): each look's NRP fix (POLO III-F) is mapped through odometry into the first
look's near-range frame, x_0 = p_l + R(psi_l) x_l, and the fixes are fused by their geometric median (Weiszfeld's
iteration), which a single look pulled away by a reflection cannot drag along as it would a mean. Driving up to
0.3 m towards a near object moves its reflections by centimetres against the line of sight, so each look's
multipath bias differs (measured, 10 rooms x 40 objects, seeds 1000-1009, 9 poses within 0.3 m: room 5.40 -> 2.01 cm,
corridor 5.47 -> 2.80 cm mean). Each look is located with the near model of its own channel: the coupling of the
elements changes across a hopping reader's band (measured outdoors, one calibration at 922 MHz: NRP errors of
3-20 cm at 904 MHz against 0-4 cm at 924.75 MHz), so a hopping reader needs a near model per channel
(``polo calibrate --channels PLAN --near-channels``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from polo.array import SPEED_OF_LIGHT_M_S, ArrayDefinition
from polo.calibration.model import Calibration, FarChoice, at_channel
from polo.errors import EstimationError
from polo.localize.delay import DelayConfig, PathDelays, delay_choice
from polo.localize.doa import DirectionFix, projected_beam_power
from polo.localize.equivalent_array import CalibratedManifold, EquivalentArray
from polo.localize.nrp import LocationFix, Nrp
from polo.peaks import refined_peak
from polo.sdr.snapshot import ChannelSnapshot


@dataclass(frozen=True)
class Look:
    """One snapshot of the object with where the robot believed it was (odometry, relative to the first look)."""

    snapshot: ChannelSnapshot
    pose_xy_m: np.ndarray = field(default_factory=lambda: np.zeros(2))
    heading_rad: float = 0.0


@dataclass(frozen=True)
class DiversityConfig:
    """Search grid of the fused spectrum; ``ranges_m``: the range hypotheses used when the looks moved;
    ``delay``: the line of sight chosen by its delay over the looks' channels (:mod:`polo.localize.delay`;
    None: the fused spectrum's peak), on a grid of ``delay_grid_step``
    fused-spectrum steps; with motion the chosen path's direction is then the fused spectrum's maximum within
    ``peak_window_deg`` of it (:func:`with_earliest_path`)."""

    grid_step_deg: float = 0.05
    ranges_m: tuple[float, ...] = (1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0, 6.0, 8.0, 12.0)
    delay: DelayConfig | None = DelayConfig()
    delay_grid_step: int = 5
    peak_window_deg: float = 4.0  # under half the paths' least separation (DelayConfig.min_separation_deg)


class DiversityFusion:
    """Fused far-range direction over looks on several channels and poses, each on its channel's far model."""

    def __init__(self, array: ArrayDefinition, calibration: Calibration, config: DiversityConfig = DiversityConfig()):
        lo, hi = np.rad2deg(calibration.cim_far.theta_rad[[0, -1]])
        self.grid_theta_rad = np.deg2rad(np.arange(lo, hi + 0.5 * config.grid_step_deg, config.grid_step_deg))
        self.array = array
        self.calibration = calibration
        self.config = config
        self._models: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._tables: dict[float, np.ndarray] = {}

    def _model(self, choice: FarChoice) -> tuple[np.ndarray, np.ndarray]:
        """Envelope (G, N) and u(theta) (G,) of one calibrated channel's far model, fitted at its wavelength."""
        if choice.channel_hz not in self._models:
            array = at_channel(self.array, choice.channel_hz)
            far = choice.cim_far.with_wavefront(array, choice.ccc)
            equivalent = EquivalentArray.fit(far, array.wavelength_m, array.spacing_m)
            manifold = CalibratedManifold.fit(far, equivalent)
            self._models[choice.channel_hz] = (manifold.envelope_spline(self.grid_theta_rad),
                                               equivalent.u_at(self.grid_theta_rad))
        return self._models[choice.channel_hz]

    def vectors(self, frequency_hz: float | None) -> np.ndarray:
        """The calibrated manifold on the search grid at carrier ``frequency_hz`` (None: the calibration's): the
        envelope and u(theta) of that channel's far model (the nearest calibrated channel's), ramped at the
        carrier."""
        choice = self.calibration.far_model(frequency_hz)
        f = choice.channel_hz if frequency_hz is None else float(frequency_hz)
        if f not in self._tables:
            envelope, u_m = self._model(choice)
            k = 2.0 * np.pi * f / SPEED_OF_LIGHT_M_S
            self._tables[f] = envelope * np.exp(1j * k * np.outer(u_m, np.arange(self.array.count)))
        return self._tables[f]

    def calibrated(self, snapshot: ChannelSnapshot) -> np.ndarray:
        """h^c of one look, calibrated with the CCC reference of the look's channel (eq. 10)."""
        return self.calibration.far_model(snapshot.channel_hz).ccc.calibrate(snapshot)

    def spectrum(self, hc: np.ndarray, channel_hz: float | None) -> np.ndarray:
        """Normalised beamformer B(theta) of one look's calibrated channel ``hc`` on the search grid, in [0, 1]."""
        return projected_beam_power(self.vectors(channel_hz), hc, None) / float(np.sum(np.abs(hc) ** 2))

    def path_delays(self, looks: Sequence[Look], h: np.ndarray, moved: bool) -> PathDelays | None:
        """The looks' paths with their delays (:func:`~polo.localize.delay.delay_choice`; ``h``: the looks'
        calibrated channels (L, N); ``moved``: the looks' odometry taken into the paths' phases), or None when the
        delay choice is off or the looks do not span three channels (a delay needs a slope over carriers)."""
        channels = [look.snapshot.channel_hz for look in looks]
        if self.config.delay is None or None in channels or len(set(channels)) < 3:
            return None
        step = self.config.delay_grid_step
        f = np.array(channels, dtype=float)
        tables = np.array([self.vectors(x)[::step] for x in f])
        displacement = np.array([look.pose_xy_m for look in looks], dtype=float) if moved else None
        return delay_choice(tables, h, f, self.grid_theta_rad[::step], self.config.delay, displacement)

    def estimate(self, looks: Sequence[Look]) -> DirectionFix:
        """Direction of the object from the first look's pose (radians from broadside)."""
        if not looks:
            raise EstimationError("no snapshot of the object to fuse; measure it again")
        grid = self.grid_theta_rad
        h = np.array([self.calibrated(look.snapshot) for look in looks])              # (L, N)
        spectra = np.array([self.spectrum(hc, look.snapshot.channel_hz) for hc, look in zip(h, looks, strict=True)])
        poses = np.array([look.pose_xy_m for look in looks], dtype=float)              # (L, 2)
        headings = np.array([look.heading_rad for look in looks], dtype=float)
        static = np.allclose(poses, 0.0) and np.allclose(headings, 0.0)
        fused = spectra.sum(axis=0) if static else self._fused_over_ranges(spectra, poses, headings)
        best = int(np.argmax(fused))
        theta = refined_peak(grid, fused, best)
        flags = ("outside_calibrated_range",) if best in (0, grid.size - 1) else ()
        fix = DirectionFix(theta_rad=theta, paths_theta_rad=np.array([theta]), paths_amplitude=np.array([1.0 + 0j]),
                           grid_theta_rad=grid, spectrum=fused / len(looks), eigenvalues=np.empty(0), flags=flags)
        paths = self.path_delays(looks, h, moved=not static)
        if paths is None:
            return fix
        return with_earliest_path(fix, paths, None if static else np.deg2rad(self.config.peak_window_deg))

    def _fused_over_ranges(self, spectra: np.ndarray, poses: np.ndarray, headings: np.ndarray) -> np.ndarray:
        """max over the range hypotheses of sum_l B_l(bearing_l(theta, r)), per theta."""
        grid = self.grid_theta_rad
        r = np.asarray(self.config.ranges_m)[:, None]                                   # (R, 1)
        obj = np.stack([r * np.sin(grid), r * np.cos(grid)], axis=-1)                   # (R, G, 2)
        fused = np.zeros((r.size, grid.size))
        for spec, pose, psi in zip(spectra, poses, headings, strict=True):
            d = obj - pose
            c, s = np.cos(psi), np.sin(psi)
            # body frame: bearings from broadside towards +x, the robot turned by psi
            bx, by = c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1]
            fused += np.interp(np.arctan2(bx, by), grid, spec, left=0.0, right=0.0)
        return fused.max(axis=0)


def with_earliest_path(fix: DirectionFix, paths: PathDelays, window_rad: float | None) -> DirectionFix:
    """The fused fix moved to the path the delays chose (:func:`~polo.localize.delay.earliest_path`) when the
    channels resolved the paths' delays; the fused spectrum's peak kept when they did not. The chosen path's
    direction is the path fit's, or with ``window_rad`` (looks that moved) the fused spectrum's maximum within
    that of it: the fit holds the paths still across the looks, the spectrum maps each look through its
    odometry. Without motion the fit's direction is the better one, since fitting the paths jointly undoes the
    pull the neighbouring paths give the spectrum's peak (measured on the development rooms, 20 objects, seed
    2000, --hop fcc: aisle 1.82 deg against 2.26, corridor 2.69 against 3.77; with 0.5 m of motion, aisle 2.45
    against 1.82, room 1.58 against 1.21). Every fitted path is listed, the chosen one first, with its mean
    power as amplitude."""
    if not paths.resolved:
        return fix
    theta = float(paths.theta_rad[paths.chosen])
    if window_rad is not None:
        grid, spectrum = fix.grid_theta_rad, fix.spectrum
        window = np.flatnonzero(np.abs(grid - theta) <= window_rad)
        theta = refined_peak(grid, spectrum, int(window[np.argmax(spectrum[window])]))
    order = np.r_[paths.chosen, np.delete(np.arange(paths.theta_rad.size), paths.chosen)]
    return replace(fix, theta_rad=theta, paths_theta_rad=np.r_[theta, paths.theta_rad[order[1:]]],
                   paths_amplitude=np.sqrt(paths.power[order]).astype(complex),
                   flags=("outside_calibrated_range",) if paths.at_edge[paths.chosen] else ())


def geometric_median(points: np.ndarray, iterations: int = 100, tolerance: float = 1e-7) -> np.ndarray:
    """The point minimising the sum of Euclidean distances to ``points`` (K, D), by Weiszfeld's iteration
    (started at the coordinate-wise median; a point that coincides with an iterate is kept from dividing by 0)."""
    pts = np.asarray(points, dtype=float)
    guess = np.median(pts, axis=0)
    for _ in range(iterations):
        w = 1.0 / np.maximum(np.linalg.norm(pts - guess, axis=1), tolerance)
        step = (w[:, None] * pts).sum(axis=0) / w.sum()
        if np.linalg.norm(step - guess) < tolerance:
            return step
        guess = step
    return guess


def in_first_frame(looks: Sequence[Look], fixes: Sequence[LocationFix]) -> np.ndarray:
    """Each look's near fix in the first look's paper frame, (L, 2): x_0 = p_l + R(psi_l) x_l in the array frame
    (the inverse of the body-frame mapping of :meth:`DiversityFusion._fused_over_ranges`)."""
    b = np.array([f.array_xy_m for f in fixes])                             # (L, 2) each look's array frame
    pose = np.array([look.pose_xy_m for look in looks], dtype=float)
    psi = np.array([look.heading_rad for look in looks], dtype=float)
    c, s = np.cos(psi), np.sin(psi)
    return np.stack([-s * b[:, 0] + c * b[:, 1] + pose[:, 1], c * b[:, 0] + s * b[:, 1] + pose[:, 0]], axis=1)


class NearFusion:
    """Near-range position over looks from several poses and channels, each look located by the NRP of its channel
    (``nrp_for``: a carrier, None when unknown, to its NRP), in the first look's paper frame (x away from the
    array, y along it)."""

    def __init__(self, nrp_for: Callable[[float | None], Nrp]):
        self.nrp_for = nrp_for

    def estimate(self, looks: Sequence[Look]) -> LocationFix:
        """The geometric median of the looks' fixes; the first look's similarity map and reference point."""
        if not looks:
            raise EstimationError("no snapshot of the object to fuse; measure it again")
        fixes = [self.nrp_for(look.snapshot.channel_hz).estimate(look.snapshot) for look in looks]
        x_m, y_m = geometric_median(in_first_frame(looks, fixes))
        first = fixes[0]
        return LocationFix(float(x_m), float(y_m), first.reference_m, first.peak, first.gamma, first.flags)

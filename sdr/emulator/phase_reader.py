"""The reader's own phase reports, emulated: what an Impinj-class reader reports while the robot drives.

Per read (PEC eq. 1): phi = (-arg(h^2) + phi_r(f) + phi_t(f) + noise) mod 2 pi, quantised to 4096 steps, with
- h the one-way channel from the tag to the reader antenna in the scene (`Scene.field`: LOS, walls and floor
  by the image method, bodies), including the antenna's complex pattern; round trip h^2 by reciprocity, so
  LOS alone gives 4 pi d / lambda and multipath bends it;
- the antenna's complex pattern: a patch's amplitude ((1 + cos g) / 2)^q (q = 3.7: 70 deg half-power beam,
  the Laird S9025PR class PEC used) over a -20 dB back level, and the phase-centre motion as a phase
  p(psi) / 2 per pass (psi off boresight, counter-clockwise): PEC's AoA response (eq. 13, Fig. 4: about 1 rad
  over pi/4 .. 3 pi/4, stable near broadside);
- phi_r(f) = 2 pi f tau (the cable, both ways) + a constant: a reader offset that differs per channel;
  phi_t(f) = a per-tag constant plus a small slope (the chip's reflection phase moves with frequency);
- channels hopping over the region's plan (`polo.sdr.gen2.regions`), a pseudo-random order, one dwell each;
- reads as Poisson attempts per tag, each lost with a miss probability or when the tag is not powered
  (forward link budget against the chip's sensitivity); peak RSSI from the round-trip link budget.

Odometry: where the robot believes the antenna is, the truth plus an accumulated drift growing linearly with
the distance driven plus independent Gaussian noise per report. The drift has the two parts of a wheeled
robot's dead reckoning: a wheel-scale error along the track (its end value uniform up to ``drift_m``, either
sign) and a heading error across it (Gaussian, ``heading_sigma_rad`` of a gyro-aided heading, ~1 deg). The
cross-track part rotates the whole aperture about its start, which no phase measurement can see. The
reported covariance is the robot's declared error model (its spec), never the realisation. Ground truth
stays in `PhaseRun` for the evaluation.

The locator on the antenna's support (`CarriedArray`, `carried_array_snapshots`): when the robot carries POLO's
tag array beside the reader antenna, POLO's receiver turns the tags' replies into per-element channels (TCE,
POLO eq. 6-8). They are rendered by the channel-level TCE model (`polo.sdr.emulator.measure.ChannelLevelTce`:
the array's N-port physics, the scene's multipath, the reader's field, receiver noise) with the world moved
about the array's true pose (`polo.sdr.emulator.robot.scene_seen_from`), at regular poses along the pass, on the
reader's channel of that moment, for each tag whose reply the reader gets there.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from polo.array import SPEED_OF_LIGHT_M_S
from polo.protocol.impinj import quantised_phase_rad
from polo.protocol.phase_reports import PhaseReports
from polo.sdr.emulator.measure import ChannelLevelTce, MeasurementConfig
from polo.sdr.emulator.physics import ArrayPhysics
from polo.sdr.emulator.robot import scene_seen_from
from polo.sdr.emulator.scene import Scene
from polo.sdr.gen2.regions import channel_plan
from polo.sdr.snapshot import ChannelSnapshot


@dataclass(frozen=True)
class ReaderAntenna:
    """The reader antenna's field pattern and phase-centre response p(psi) = sum_k c_k psi^k (rad)."""

    gain_dbi: float = 8.0
    beam_exponent: float = 3.7
    back_level: float = 0.1
    phase_response: tuple[float, ...] = (0.0, 0.0, 1.2, 0.3)

    def phase_rad(self, psi_rad: np.ndarray) -> np.ndarray:
        return np.polynomial.Polynomial(self.phase_response)(psi_rad)

    def pattern(self, boresight_rad: float):
        """The complex one-way field gain towards unit vectors (..., 3), boresight in the xy plane."""
        b = np.array([np.cos(boresight_rad), np.sin(boresight_rad), 0.0])
        left = np.array([-b[1], b[0], 0.0])

        def gain(unit: np.ndarray) -> np.ndarray:
            cos_g = unit @ b
            amplitude = np.maximum(((1.0 + cos_g) / 2.0) ** self.beam_exponent, self.back_level)
            psi = np.arctan2(unit @ left, cos_g)
            return amplitude * np.exp(-0.5j * self.phase_rad(psi))

        return gain


@dataclass(frozen=True)
class PhaseReaderConfig:
    """The emulated reader: its region, dwell, per-tag read attempt rate, misses, link budget and phase noise."""

    region: str = "fcc"
    dwell_s: float | None = None
    reads_per_s: float = 13.0
    miss_probability: float = 0.1
    phase_sigma_rad: float = 0.1
    tx_power_dbm: float = 30.0
    tag_gain_dbi: float = 2.0
    tag_sensitivity_dbm: float = -18.0
    backscatter_loss_db: float = 6.0
    rssi_sigma_db: float = 0.5
    cable_delay_s: float = 15e-9
    tag_slope_rad_per_hz: float = 0.02e-6
    antenna: ReaderAntenna = ReaderAntenna()


@dataclass(frozen=True)
class Drive:
    """A straight pass: from ``start_m`` along ``direction_rad`` for ``length_m``, trapezoidal speed with a
    small ripple, a few mm of lateral wobble, the antenna's boresight at ``boresight_rad``."""

    start_m: tuple[float, float] = (0.0, 0.0)
    direction_rad: float = 0.0
    length_m: float = 1.0
    speed_m_s: float = 0.5
    accel_m_s2: float = 1.0
    boresight_rad: float = np.pi / 2
    speed_ripple: float = 0.05
    wobble_m: float = 0.003


@dataclass(frozen=True)
class Odometry:
    """Odometry error: Gaussian per report (``noise_sigma_m``) plus accumulated drift, along the track up to
    ``drift_m`` at the end of ``Drive.length_m`` and across it from a heading error of ``heading_sigma_rad``;
    ``report_covariance`` puts the declared error model in the log."""

    noise_sigma_m: float = 0.01
    drift_m: float = 0.1
    heading_sigma_rad: float = np.deg2rad(1.0)
    report_covariance: bool = True


@dataclass(frozen=True)
class PhaseRun:
    """What the reader logged, and the ground truth the localizers never see."""

    reports: PhaseReports
    tags_m: dict[str, np.ndarray]
    true_antenna_m: np.ndarray
    drift_end_m: np.ndarray = field(default_factory=lambda: np.zeros(2))


def drive_path(drive: Drive, rng: np.random.Generator, dt_s: float = 1e-3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times (K,), true antenna positions (K, 2), distance driven (K,) of the pass."""
    v, a, length = drive.speed_m_s, drive.accel_m_s2, drive.length_m
    ramp = min(v / a, np.sqrt(length / a))
    peak = a * ramp
    cruise = max(length - a * ramp**2, 0.0) / peak
    t = np.arange(0.0, 2 * ramp + cruise + dt_s, dt_s)
    speed = np.minimum.reduce([a * t, np.full_like(t, peak), a * np.maximum(2 * ramp + cruise - t, 0.0)])
    phases = rng.uniform(0, 2 * np.pi, 3)
    ripple = 1.0 + drive.speed_ripple * np.mean([np.sin(2 * np.pi * f * t + p) for f, p in
                                                  zip((0.7, 1.3, 2.9), phases, strict=True)], axis=0)
    s = np.concatenate([[0.0], np.cumsum(speed[1:] * ripple[1:]) * dt_s])
    s *= length / s[-1]
    u = np.array([np.cos(drive.direction_rad), np.sin(drive.direction_rad)])
    n = np.array([-u[1], u[0]])
    wob = drive.wobble_m * np.sin(2 * np.pi * s / rng.uniform(0.4, 0.8) + rng.uniform(0, 2 * np.pi))
    pos = np.asarray(drive.start_m) + s[:, None] * u + wob[:, None] * n
    return t, pos, s


def simulate_pass(scene: Scene, tags_m: dict[str, np.ndarray], drive: Drive, odometry: Odometry,
                  config: PhaseReaderConfig, rng: np.random.Generator, *, height_m: float = 0.0,
                  fixed_channel: int | None = None, exact_poses: bool = False) -> PhaseRun:
    """One pass of the robot past tags (EPC -> (2,) position, same height as the antenna) in ``scene``.

    ``fixed_channel`` pins the reader to one channel of the plan; ``exact_poses`` logs the true antenna
    positions (a linear guide, as in PEC's AoA response measurement)."""
    plan = channel_plan(config.region)
    centres = plan.centres_hz
    dwell = config.dwell_s if config.dwell_s is not None else plan.max_dwell_s
    t_path, true_path, dist = drive_path(drive, rng)
    duration = float(t_path[-1])
    epcs = list(tags_m)
    tag_xy = np.array([np.asarray(tags_m[e], dtype=float)[:2] for e in epcs])
    counts = rng.poisson(config.reads_per_s * duration, size=len(epcs))
    tag_of = np.repeat(np.arange(len(epcs)), counts)
    t = rng.uniform(0.0, duration, tag_of.size)
    order = np.argsort(t)
    t, tag_of = t[order], tag_of[order]
    antenna = np.stack([np.interp(t, t_path, true_path[:, 0]), np.interp(t, t_path, true_path[:, 1])], axis=-1)
    hops = rng.permutation(plan.count)
    if fixed_channel is not None:
        channel = np.full(t.size, fixed_channel)
    else:
        slot = np.floor((t + rng.uniform(0, dwell)) / dwell).astype(int)
        channel = hops[slot % plan.count] if plan.hopping or plan.count > 1 else np.zeros(t.size, dtype=int)
    freq = centres[channel]
    h = np.empty(t.size, dtype=complex)
    pattern = config.antenna.pattern(drive.boresight_rad)
    tag_3d = np.concatenate([tag_xy, np.full((len(epcs), 1), height_m)], axis=1)
    ant_3d = np.concatenate([antenna, np.full((t.size, 1), height_m)], axis=1)
    # Each read needs only its own tag's field: one solve per (channel, tag), not every tag at every read.
    for c in np.unique(channel):
        k = 2.0 * np.pi * centres[c] / SPEED_OF_LIGHT_M_S
        for tag in np.unique(tag_of[channel == c]):
            rows = np.flatnonzero((channel == c) & (tag_of == tag))
            h[rows] = scene.field(tag_3d[tag : tag + 1], ant_3d[rows], k, float(centres[c]),
                                  observer_pattern=pattern)[0]
    wavelength = SPEED_OF_LIGHT_M_S / freq
    one_way_db = 20.0 * np.log10(np.abs(h) * wavelength / (4.0 * np.pi) + 1e-30)
    forward_dbm = config.tx_power_dbm + config.antenna.gain_dbi + config.tag_gain_dbi + one_way_db
    powered = forward_dbm >= config.tag_sensitivity_dbm
    kept = powered & (rng.random(t.size) >= config.miss_probability)
    rssi = (forward_dbm + config.tag_gain_dbi + config.antenna.gain_dbi + one_way_db - config.backscatter_loss_db
            + rng.normal(0.0, config.rssi_sigma_db, t.size))
    reader_offset = rng.uniform(0, 2 * np.pi) + 2.0 * np.pi * freq * 2.0 * config.cable_delay_s
    tag_offset = rng.uniform(0, 2 * np.pi, len(epcs))[tag_of] + rng.normal(
        0.0, config.tag_slope_rad_per_hz, len(epcs))[tag_of] * (freq - centres.mean())
    phase = quantised_phase_rad(-np.angle(h * h) + reader_offset + tag_offset
                                + rng.normal(0.0, config.phase_sigma_rad, t.size))
    driven = np.interp(t, t_path, dist)
    fraction = driven / drive.length_m
    u = np.array([np.cos(drive.direction_rad), np.sin(drive.direction_rad)])
    n = np.array([-u[1], u[0]])
    along_end = rng.uniform(-odometry.drift_m, odometry.drift_m)
    across_end = rng.normal(0.0, odometry.heading_sigma_rad) * drive.length_m
    drift_end = along_end * u + across_end * n
    if exact_poses:
        odo = antenna.copy()
        var_along = var_across = np.zeros(t.size)
    else:
        odo = antenna + fraction[:, None] * drift_end + rng.normal(0.0, odometry.noise_sigma_m, antenna.shape)
        var_along = odometry.noise_sigma_m**2 + fraction**2 * odometry.drift_m**2 / 3.0
        var_across = odometry.noise_sigma_m**2 + (fraction * odometry.heading_sigma_rad * drive.length_m) ** 2
    cov = (var_along[:, None, None] * np.outer(u, u) + var_across[:, None, None] * np.outer(n, n)
           if odometry.report_covariance else np.full((t.size, 2, 2), np.nan))
    reports = PhaseReports(
        epc=np.array(epcs, dtype=str)[tag_of][kept], t_s=t[kept], channel_hz=freq[kept], phase_rad=phase[kept],
        rssi_dbm=np.round(rssi[kept] * 2.0) / 2.0, x_m=odo[kept, 0], y_m=odo[kept, 1],
        heading_rad=np.full(int(kept.sum()), drive.boresight_rad),
        cov_xx_m2=cov[kept, 0, 0], cov_xy_m2=cov[kept, 0, 1], cov_yy_m2=cov[kept, 1, 1])
    reports.validate("emulated phase reader")
    return PhaseRun(reports=reports, tags_m={e: tag_xy[i] for i, e in enumerate(epcs)},
                    true_antenna_m=antenna[kept], drift_end_m=drift_end)


AOA_CALIBRATION_TAG_M = (0.5, 0.13)


def aoa_calibration_pass(config: PhaseReaderConfig, rng: np.random.Generator, scene: Scene,
                         *, reads: int = 200, epc: str = "CA11B0A0") -> PhaseRun:
    """PEC's AoA response measurement (Sec. III-B): in open space a static tag at (0.5 m, 0.13 m), the antenna
    moved 0 -> 1 m on a linear guide (exact positions) on one fixed channel, densely read."""
    drive = Drive(start_m=(0.0, 0.0), length_m=1.0, speed_m_s=0.5, speed_ripple=0.0, wobble_m=0.0)
    duration = 2.0 * drive.speed_m_s / drive.accel_m_s2 + (drive.length_m - drive.speed_m_s**2 / drive.accel_m_s2
                                                           ) / drive.speed_m_s
    dense = replace(config, reads_per_s=reads / duration, miss_probability=0.0)
    plan = channel_plan(config.region)
    return simulate_pass(scene, {epc: np.array(AOA_CALIBRATION_TAG_M)}, drive, Odometry(drift_m=0.0), dense, rng,
                         fixed_channel=plan.count // 2, exact_poses=True)


@dataclass(frozen=True)
class CarriedArray:
    """POLO's tag array on the reader antenna's support, centred on the antenna, broadside along its boresight:
    a snapshot of ``packets`` replies of each answering tag every ``every_s`` of the pass."""

    physics: ArrayPhysics
    every_s: float = 0.5
    packets: int = 1
    measurement: MeasurementConfig = MeasurementConfig()


# The emulated world moves about the array by translation only (`scene_seen_from`), so the array is rendered
# where its broadside is the scene's +y (the array frame of `polo.sdr.emulator.measure`).
ARRAY_BORESIGHT_RAD = np.pi / 2


def carried_array_snapshots(scene: Scene, run: PhaseRun, carried: CarriedArray, rng: np.random.Generator,
                            *, miss_probability: float = 0.1) -> list[ChannelSnapshot]:
    """The per-element channels POLO's receiver measures of the tags of ``run`` while the robot drives it: every
    ``carried.every_s`` at the antenna's true pose (interpolated between reads), on the channel of the nearest
    read, each tag answering with probability 1 - ``miss_probability`` (and only if the reader powers it, as
    `ChannelLevelTce` judges). Poses where the antenna's boresight is not the scene's +y are not rendered
    (`ARRAY_BORESIGHT_RAD`)."""
    r = run.reports
    if len(r) == 0:
        return []
    epcs = list(run.tags_m)
    tags = np.array([np.asarray(run.tags_m[e], dtype=float)[:2] for e in epcs])
    times = np.arange(float(r.t_s[0]), float(r.t_s[-1]), carried.every_s)
    nearest = np.clip(np.searchsorted(r.t_s, times), 0, len(r) - 1)
    out: list[ChannelSnapshot] = []
    for t, i in zip(times, nearest, strict=True):
        answering = rng.random(len(epcs)) >= miss_probability
        if abs(np.angle(np.exp(1j * (r.heading_rad[i] - ARRAY_BORESIGHT_RAD)))) > 1e-6 or not answering.any():
            continue
        pose = np.array([np.interp(t, r.t_s, run.true_antenna_m[:, c]) for c in range(2)])
        meter = ChannelLevelTce(carried.physics, scene_seen_from(scene, pose), carried.measurement,
                                channel_hz=float(r.channel_hz[i]))
        rel = np.column_stack([tags[answering] - pose, np.zeros(int(answering.sum()))])
        shots = meter.snapshots(rel, carried.packets, rng, start_times_s=np.full(len(rel), t))
        out.extend(replace(s, epc=e) for s, e in zip(shots, np.array(epcs)[answering], strict=True) if s.valid)
    return out

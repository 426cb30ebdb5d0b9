"""ISAR-SAR's set-ups on the emulator, and the errors against its ground truth (ISAR-SAR Sec. IV-V).

Straight line (Sec. IV, Fig. 4.1): two rows of reference tags 1.2 m and 2.0 m from a 3 m path, a row of
targets between them at 1.6 m, 0.4 m apart within rows, the rows' first tags 0.1 / 0.2 / 0.3 m along the path
from its start. L shape (Sec. V): the same rows (one tag shorter, so the second leg clears them), a 3 m leg
along +x, then a 2 m leg along +y with the antenna turned towards the tags. The reader is a European
(ETSI, four channels: the paper's lab is in the UK) Impinj-class reader on a robot at 0.1 m/s (the paper's
robot: 5 cm/s); odometry has Part 1's error model with along-track drift up to 5 % of the distance driven.
The turn is two emulated passes: the second's odometry carries the first's accumulated drift. On the same
runs: ISAR-SAR, the joint estimator (`polo.sar.joint`), PEC (`polo.sar.pec`, with its own compensation, on the
first straight leg's odometry) and SAR on the raw odometry path. With ``bearings`` the robot also carries POLO's
tag array on the antenna's support (`polo.sdr.emulator.phase_reader.CarriedArray`, the default array, calibrated
outdoors on the ETSI reader's four channels as a user would): the joint estimate is run again with the bearings
of its per-element channels (`polo.sar.bearings`), on the same reads. Only this module and the emulator see the
truth.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from polo.array import load_array
from polo.calibration.plan import CalibrationPlan
from polo.calibration.procedure import run_calibration
from polo.errors import EstimationError, PoloError
from polo.localize.locator import Locator
from polo.protocol.phase_reports import concat
from polo.sar.aoa import PhaseResponse
from polo.sar.aperture import Zone, build_aperture
from polo.sar.bearings import Bearings, bearings_from_snapshots, predicted_theta_rad
from polo.sar.evaluation import measure_aoa_response
from polo.sar.isar_sar import IsarSarConfig, IsarSarResult, isar_sar, sar_targets
from polo.sar.joint import JointConfig, JointResult, joint_estimate
from polo.sar.pec import locate_pec
from polo.sdr.emulator.measure import ChannelLevelTce
from polo.sdr.emulator.phase_reader import (
    CarriedArray,
    Drive,
    Odometry,
    PhaseReaderConfig,
    PhaseRun,
    carried_array_snapshots,
    simulate_pass,
)
from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
from polo.sdr.emulator.scene import make_scene
from polo.sdr.gen2.regions import channel_plan

PATHS = ("line", "lshape")
# PEC's search zone around the target row (radial from the path, m) and its grid (m): PEC builds a dense
# measurement matrix, so its grid is ISAR-SAR's coarse one
PEC_RADIAL_M = (0.8, 2.4)
PEC_SPACING_M = 0.03
ROW_DISTANCES_M = (1.2, 1.6, 2.0)
ROW_OFFSETS_M = (0.1, 0.2, 0.3)
TAG_SPACING_M = 0.4
START_M = (-1.5, 0.0)
SPEED_M_S = 0.1
QUICK_SPEED_M_S = 0.5
DRIFT_PER_M = 0.05
READER = PhaseReaderConfig(region="etsi")


@dataclass(frozen=True)
class IsarRun:
    """An emulated run: the log, the reference tags' known places, the initial pose, and the truth."""

    run: PhaseRun
    references_m: dict[str, np.ndarray]
    targets_m: dict[str, np.ndarray]
    start_m: np.ndarray
    scene: str = "room"
    seed: int = 0


def _tags(seed: int, per_row: int) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    references: dict[str, np.ndarray] = {}
    targets: dict[str, np.ndarray] = {}
    for row, (distance, offset) in enumerate(zip(ROW_DISTANCES_M, ROW_OFFSETS_M, strict=True)):
        for i in range(per_row):
            xy = np.array([START_M[0] + offset + TAG_SPACING_M * i, START_M[1] + distance])
            epc = f"15A{row}{seed:04X}{i:04X}"
            (targets if row == 1 else references)[epc] = xy
    return references, targets


def isar_run(seed: int, path: str = "line", *, drift_per_m: float = DRIFT_PER_M, scene: str = "room",
             speed_m_s: float = SPEED_M_S, config: PhaseReaderConfig = READER) -> IsarRun:
    """One emulated run of ``path`` ('line' or 'lshape') in the emulated ``scene``, along-track odometry drift
    up to ``drift_per_m`` of the distance driven."""
    rng = np.random.default_rng([seed, 1401])
    room = make_scene(scene, seed=seed)
    references, targets = _tags(seed, 8 if path == "line" else 7)
    tags = {**references, **targets}
    first = Drive(start_m=START_M, length_m=3.0, speed_m_s=speed_m_s)
    run = simulate_pass(room, tags, first, Odometry(drift_m=drift_per_m * first.length_m), config, rng)
    if path == "lshape":
        corner = (START_M[0] + first.length_m, START_M[1])
        second = Drive(start_m=corner, direction_rad=np.pi / 2, length_m=2.0, speed_m_s=speed_m_s,
                       boresight_rad=np.pi)
        leg = simulate_pass(room, tags, second, Odometry(drift_m=drift_per_m * second.length_m), config, rng)
        shift = float(run.reports.t_s[-1]) + 0.5
        r2 = replace(leg.reports, t_s=leg.reports.t_s + shift, x_m=leg.reports.x_m + run.drift_end_m[0],
                     y_m=leg.reports.y_m + run.drift_end_m[1])
        run = PhaseRun(reports=concat([run.reports, r2]), tags_m=run.tags_m,
                       true_antenna_m=np.concatenate([run.true_antenna_m, leg.true_antenna_m]),
                       drift_end_m=run.drift_end_m + leg.drift_end_m)
    return IsarRun(run, references, targets, np.asarray(START_M, dtype=float), scene, seed)


@dataclass(frozen=True)
class CarriedLocator:
    """POLO's locator on the robot: the array's physics (for the emulator) and its calibrated pipeline."""

    physics: ArrayPhysics
    locator: Locator


def carried_locator(seed: int, region: str = READER.region) -> CarriedLocator:
    """The default array, calibrated on the emulated outdoor scene on every channel of ``region``'s plan (the
    reader's channels), as a user would calibrate it before mounting it on the robot."""
    array = load_array()
    physics = ArrayPhysics.build(array, seed=UNIT_SEED)
    centres = tuple(float(f) for f in channel_plan(region).centres_hz)
    plan = CalibrationPlan(frequency_hz=centres[len(centres) // 2], channels_hz=centres)
    calibration = run_calibration(array, ChannelLevelTce(physics, make_scene("outdoor", seed=seed)),
                                  np.random.default_rng([seed, 1403]), plan)
    return CarriedLocator(physics, Locator(array, calibration))


def isar_bearings(run: IsarRun, carried: CarriedLocator, every_s: float = 0.5) -> Bearings:
    """The bearings POLO's locator gives of every tag of ``run`` (its snapshots rendered by the emulator)."""
    snapshots = carried_array_snapshots(make_scene(run.scene, seed=run.seed), run.run, CarriedArray(
        carried.physics, every_s=every_s), np.random.default_rng([run.seed, 1402]),
        miss_probability=READER.miss_probability)
    return bearings_from_snapshots(snapshots, carried.locator, run.run.reports)


def bearing_errors_rad(bearings: Bearings, run: IsarRun) -> np.ndarray:
    """Each bearing's error against the direction from the true antenna to the true tag."""
    r = run.run
    antenna = np.stack([np.interp(bearings.t_s, r.reports.t_s, r.true_antenna_m[:, c]) for c in range(2)], axis=-1)
    truth = np.array([r.tags_m[str(e)] for e in bearings.epc]).reshape(-1, 2)
    theta, _ = predicted_theta_rad(antenna, truth, bearings.boresight_rad)
    return np.angle(np.exp(1j * (bearings.theta_rad - theta)))


@dataclass(frozen=True)
class IsarEvaluation:
    """Per-run errors and the report."""

    trajectory_mae_m: np.ndarray
    target_errors_m: np.ndarray
    odometry_target_errors_m: np.ndarray
    joint_target_errors_m: np.ndarray
    pec_target_errors_m: np.ndarray
    report: dict


def trajectory_mae_m(result: IsarSarResult | JointResult, run: IsarRun) -> float:
    """Mean distance between the estimated and the true antenna position over all reads (Table II 'Total')."""
    return float(np.mean(np.linalg.norm(result.antenna_m - run.run.true_antenna_m, axis=1)))


def pec_targets(run: IsarRun, result: IsarSarResult, response: PhaseResponse) -> dict[str, np.ndarray]:
    """PEC (Algorithm 1, with its own aperture error compensation) per target on the raw odometry of the
    path's first straight leg (PEC localizes along a straight path)."""
    leg = run.run.reports.select(result.segments[0].mask(run.run.reports))
    out = {}
    for epc in run.targets_m:
        try:
            aperture = build_aperture(leg, epc)
        except EstimationError:
            continue
        zone = Zone.around(aperture, radial_m=PEC_RADIAL_M, spacing_m=PEC_SPACING_M)
        out[epc] = locate_pec(aperture, zone, response).position_m
    return out


def _target_errors(positions_m: dict[str, np.ndarray], run: IsarRun) -> np.ndarray:
    """Each target's error; a target a method could not place counts as NaN (reported by ``n``)."""
    return np.array([np.linalg.norm(positions_m[e] - run.targets_m[e]) if e in positions_m else np.nan
                     for e in run.targets_m])


def path_coverage(result: JointResult, run: IsarRun) -> dict[str, float]:
    """How often the reported path covariance covers the true antenna error over all reads: the Mahalanobis
    1- and 2-sigma ellipses (a Gaussian's 39.3 % and 86.5 % in 2-D) and per axis (68.3 % and 95.4 %), for the
    reported covariance (local precision plus the reference floor) and for the local precision alone. Reads at
    the known start (zero covariance) are left out."""
    error = result.antenna_m - run.run.true_antenna_m
    out: dict[str, float] = {}
    for name, cov in (("", result.antenna_covariance_m2), ("local_", result.antenna_local_covariance_m2)):
        ok = np.linalg.det(cov) > 1e-16
        d2 = np.einsum("ni,nij,nj->n", error[ok], np.linalg.inv(cov[ok]), error[ok])
        z = np.abs(error[ok]) / np.sqrt(np.diagonal(cov[ok], axis1=1, axis2=2))
        out |= {f"path_{name}within_1_sigma": float(np.mean(d2 <= 1.0)),
                f"path_{name}within_2_sigma": float(np.mean(d2 <= 4.0)),
                f"path_{name}axis_within_1_sigma": float(np.mean(z <= 1.0)),
                f"path_{name}axis_within_2_sigma": float(np.mean(z <= 2.0))}
    return out


def evaluate_isar(path: str, seed: int, seeds: int, *, config: IsarSarConfig | None = None,
                  joint: JointConfig = JointConfig(), pec: bool = True, bearings: bool = False,
                  progress: Callable[[str], None] | None = None) -> IsarEvaluation:
    """ISAR-SAR, the joint estimator, PEC (``pec``) and SAR on the raw odometry path on the same runs of seeds
    seed .. seed + seeds - 1, and with ``bearings`` the joint estimator again with POLO's per-element channels;
    ISAR and the joint estimate use the AoA phase response measured by PEC's procedure (Part 1) unless
    ``config`` says otherwise."""
    if path not in PATHS:
        raise PoloError(f"unknown path {path!r}; choose one of {', '.join(PATHS)}")
    if config is None:
        config = IsarSarConfig(response=measure_aoa_response(seed))
    carried = carried_locator(seed) if bearings else None
    mae, joint_mae, seconds, joint_seconds = [], [], [], []
    errors: dict[str, list[np.ndarray]] = {"isar": [], "odo": [], "joint": [], "pec": [], "bearings": []}
    sigma, flagged, coverage, bearing_mae, bearing_err, bearing_sigma, bearing_count = [], [], [], [], [], [], []
    for s in range(seed, seed + seeds):
        run = isar_run(s, path)
        reports = run.run.reports
        t0 = time.process_time()
        result = isar_sar(reports, run.references_m, run.start_m, config, start_t_s=0.0)
        seconds.append(time.process_time() - t0)
        t0 = time.process_time()
        fused = joint_estimate(reports, run.references_m, run.start_m, result, config, joint, start_t_s=0.0)
        joint_seconds.append(time.process_time() - t0)
        mae.append(trajectory_mae_m(result, run))
        joint_mae.append(trajectory_mae_m(fused, run))
        coverage.append(path_coverage(fused, run))
        errors["isar"].append(_target_errors(result.targets_m, run))
        errors["joint"].append(_target_errors(fused.targets_m, run))
        sigma.append([np.sqrt(np.trace(fused.target_covariance_m2[e])) if e in fused.targets_m else np.nan
                      for e in run.targets_m])
        flagged.append([bool(fused.reasons.get(e)) for e in run.targets_m])
        odo = sar_targets(reports, reports.positions_m, result.segments, set(run.targets_m), config)
        errors["odo"].append(_target_errors(odo, run))
        if pec:
            errors["pec"].append(_target_errors(pec_targets(run, result, config.response), run))
        if carried is not None:
            seen = isar_bearings(run, carried)
            with_bearings = joint_estimate(reports, run.references_m, run.start_m, result, config, joint,
                                           start_t_s=0.0, bearings=seen)
            errors["bearings"].append(_target_errors(with_bearings.targets_m, run))
            bearing_mae.append(trajectory_mae_m(with_bearings, run))
            bearing_err.append(bearing_errors_rad(seen, run))
            bearing_sigma.append(with_bearings.bearing_sigma_rad)
            bearing_count.append(with_bearings.bearings_used)
        if progress is not None:
            progress(f"isar {path}: seed {s} done ({s - seed + 1}/{seeds})")
    err = {k: np.concatenate(v) if v else np.zeros(0) for k, v in errors.items()}
    sd = np.concatenate([np.asarray(x, dtype=float) for x in sigma])
    low = np.concatenate([np.asarray(f, dtype=bool) for f in flagged])
    report = {
        "path": path,
        "trajectory_mae_m": float(np.mean(mae)),
        "joint_trajectory_mae_m": float(np.mean(joint_mae)),
        "target_mean_error_m": float(np.nanmean(err["isar"])),
        "joint_target_mean_error_m": float(np.nanmean(err["joint"])),
        "odometry_sar_target_mean_error_m": float(np.nanmean(err["odo"])),
        "pec_target_mean_error_m": float(np.nanmean(err["pec"])) if pec else None,
        "target_median_error_m": float(np.nanmedian(err["isar"])),
        "joint_target_median_error_m": float(np.nanmedian(err["joint"])),
        "odometry_sar_target_median_error_m": float(np.nanmedian(err["odo"])),
        "pec_target_median_error_m": float(np.nanmedian(err["pec"])) if pec else None,
        "joint_gain_over_isar_sar": float(np.nanmean(err["isar"]) / np.nanmean(err["joint"])),
        "joint_target_sigma_m_mean": float(np.nanmean(sd)),
        "joint_targets_within_2_sigma": float(np.nanmean(err["joint"] <= 2.0 * sd)),
        "joint_low_confidence_targets": int(low.sum()),
        "joint_confident_target_mean_error_m": float(np.nanmean(err["joint"][~low])) if (~low).any() else None,
        "joint_low_confidence_target_mean_error_m": float(np.nanmean(err["joint"][low])) if low.any() else None,
        **{k: float(np.mean([c[k] for c in coverage])) for k in coverage[0]},
        "path_gaussian_within_1_sigma": 0.393, "path_gaussian_within_2_sigma": 0.865,
        "isar_sar_cpu_s_mean": float(np.mean(seconds)),
        "joint_cpu_s_mean": float(np.mean(joint_seconds)),
        "n": int(np.isfinite(err["isar"]).sum()),
        "joint_n": int(np.isfinite(err["joint"]).sum()),
        "targets": int(err["isar"].size),
        "seeds": seeds,
        "paper_trajectory_mae_m": 0.05,
        "paper_target_mean_error_m": 0.15 if path == "line" else 0.06,
    }
    if carried is not None:
        errs_deg = np.rad2deg(np.abs(np.concatenate(bearing_err)))
        report |= {
            "joint_bearings_target_mean_error_m": float(np.nanmean(err["bearings"])),
            "joint_bearings_target_median_error_m": float(np.nanmedian(err["bearings"])),
            "joint_bearings_gain_over_isar_sar": float(np.nanmean(err["isar"]) / np.nanmean(err["bearings"])),
            "joint_bearings_trajectory_mae_m": float(np.mean(bearing_mae)),
            "joint_bearings_n": int(np.isfinite(err["bearings"]).sum()),
            "bearings_per_run": float(np.mean(bearing_count)),
            "bearing_abs_error_deg_median": float(np.median(errs_deg)),
            "bearing_abs_error_deg_p90": float(np.percentile(errs_deg, 90)),
            "bearing_sigma_deg_mean": float(np.rad2deg(np.nanmean(bearing_sigma))),
        }
    return IsarEvaluation(np.array(mae), err["isar"], err["odo"], err["joint"], err["pec"], report)


def bench_isar(repeats: int = 3, seed: int = 0, *, quick: bool = False) -> dict:
    """CPU time (``time.process_time``: one core, the compiled kernels loaded) of the whole ISAR-SAR loop on the
    straight-line set-up (ISAR-SAR Sec. IV), and of the joint estimate after it; medians over ``repeats``.
    ``quick``: the same loop on a cheap set-up (open ground, the robot at ``QUICK_SPEED_M_S``: a fifth of the
    reads) without the warm-up run, to check the command, not to time it."""
    config = IsarSarConfig(response=measure_aoa_response(seed))
    run = isar_run(seed, "line", scene="outdoor", speed_m_s=QUICK_SPEED_M_S) if quick else isar_run(seed, "line")
    reports = run.run.reports
    if not quick:
        result = isar_sar(reports, run.references_m, run.start_m, config, start_t_s=0.0)
        joint_estimate(reports, run.references_m, run.start_m, result, config, start_t_s=0.0)
    loop, joint = [], []
    for _ in range(repeats):
        t0 = time.process_time()
        result = isar_sar(reports, run.references_m, run.start_m, config, start_t_s=0.0)
        loop.append(time.process_time() - t0)
        t0 = time.process_time()
        joint_estimate(reports, run.references_m, run.start_m, result, config, start_t_s=0.0)
        joint.append(time.process_time() - t0)
    return {"isar_run_s": float(np.median(loop)), "joint_run_s": float(np.median(joint)), "reads": len(reports),
            "reference_tags": len(run.references_m), "targets": len(run.targets_m), "repeats": repeats,
            "quick": quick, "clock": "process_time", "paper_run_s": 180.0}

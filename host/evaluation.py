"""Accuracy evaluation against the emulator's ground truth: the only code that sees both truth and fixes.

Objects are placed at random (seeded) in a scene, measured by the emulator, located by the localizers from
the snapshots alone, and compared with where they were put. Calibration is measured first on the ``outdoor``
scene of the same physical array, as a user would.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from polo.array import ArrayDefinition
from polo.calibration.model import Calibration
from polo.calibration.procedure import (
    SnapshotMeter,
    far_position_m,
    near_position_m,
    run_calibration,
    sample_far_points,
    sample_near_points,
)
from polo.errors import PoloError
from polo.localize.arraytrack import ArrayTrack
from polo.localize.crb import direction_crb_rad
from polo.localize.doa import DirectionFix, SsdeConfig, calibrated_noise_power
from polo.localize.nrp import LocationFix, Nrp
from polo.localize.rfly import RFly
from polo.localize.ssde import MODES, Ssde
from polo.sdr.emulator.physics import ArrayPhysics
from polo.sdr.emulator.scene import SCENE_NAMES, Scene, make_scene
from polo.sdr.snapshot import ChannelSnapshot

# The physical array unit (its manufacturing spread) that every evaluation measures and calibrates.
UNIT_SEED = 0
MeterFactory = Callable[[ArrayPhysics, Scene], SnapshotMeter]
Progress = Callable[[str], None]


def channel_meter(physics: ArrayPhysics, scene: Scene) -> SnapshotMeter:
    """Channel-level TCE measurement model of the emulator."""
    from polo.sdr.emulator.measure import ChannelLevelTce

    return ChannelLevelTce(physics, scene)


def signal_meter(physics: ArrayPhysics, scene: Scene) -> SnapshotMeter:
    """The full signal chain: IQ generation, front end, decoding and TCE."""
    from polo.sdr.emulator.signal_chain import SignalChainTce

    return SignalChainTce(physics, scene)


@dataclass(frozen=True)
class EvaluationSetup:
    """One physical array in one scene, calibrated outdoors."""

    array: ArrayDefinition
    physics: ArrayPhysics
    scene: Scene
    meter: SnapshotMeter
    calibration: Calibration
    extras: dict = field(default_factory=dict)


def prepare(
    array: ArrayDefinition,
    scene_name: str,
    seed: int,
    *,
    meter_factory: MeterFactory = channel_meter,
    calibration: Calibration | None = None,
    progress: Progress | None = None,
) -> EvaluationSetup:
    if scene_name not in SCENE_NAMES:
        raise PoloError(f"unknown scene '{scene_name}'; choose one of {', '.join(SCENE_NAMES)}")
    physics = ArrayPhysics.build(array, seed=UNIT_SEED)
    if calibration is None:
        outdoor = meter_factory(physics, make_scene("outdoor", seed=seed))
        calibration = run_calibration(array, outdoor, np.random.default_rng([seed, 1]), progress=progress)
    scene = make_scene(scene_name, seed=seed)
    return EvaluationSetup(array, physics, scene, meter_factory(physics, scene), calibration)


def _inside(scene: Scene, positions: np.ndarray) -> np.ndarray:
    return np.asarray(scene.inside(positions), dtype=bool)


def place_far_objects(scene: Scene, rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Directions (rad) and distances (m), uniform over [-70, 70] deg and 2-6 m, where the scene has room."""
    thetas, dists = np.empty(0), np.empty(0)
    for _ in range(1000):
        t, d = sample_far_points(rng, 2 * count)
        ok = _inside(scene, far_position_m(t, d))
        thetas, dists = np.concatenate([thetas, t[ok]]), np.concatenate([dists, d[ok]])
        if thetas.size >= count:
            return thetas[:count], dists[:count]
    raise PoloError(f"scene '{scene.name}' has no room for far-range objects")


def place_near_objects(scene: Scene, rng: np.random.Generator, count: int) -> np.ndarray:
    """Paper-frame near points (count, 2) 0.4-1 m from the array, inside the scene."""
    pts = np.empty((0, 2))
    for _ in range(1000):
        cand = sample_near_points(rng, 2 * count)
        pts = np.vstack([pts, cand[_inside(scene, near_position_m(cand[:, 0], cand[:, 1]))]])
        if pts.shape[0] >= count:
            return pts[:count]
    raise PoloError(f"scene '{scene.name}' has no room for near-range objects")


def angle_error_deg(estimate_rad: np.ndarray, truth_rad: np.ndarray) -> np.ndarray:
    return np.abs(np.rad2deg(np.asarray(estimate_rad) - np.asarray(truth_rad)))


def summary(errors: np.ndarray, prefix: str, unit: str) -> dict[str, float]:
    return {
        f"{prefix}mean_error_{unit}": float(np.mean(errors)),
        f"{prefix}p90_error_{unit}": float(np.percentile(errors, 90)),
        f"{prefix}max_error_{unit}": float(np.max(errors)),
    }


@dataclass(frozen=True)
class FarResult:
    report: dict
    truth_rad: np.ndarray
    errors_deg: dict[str, np.ndarray]
    example: DirectionFix


def evaluate_far(setup: EvaluationSetup, points: int, seed: int, *, packets: int = 8, mode: str = "equivalent",
                 progress: Progress | None = None) -> FarResult:
    """SSDE (both modes) and ArrayTrack on the same snapshots of far objects."""
    rng = np.random.default_rng([seed, 2])
    theta, dist = place_far_objects(setup.scene, rng, points)
    cal = setup.calibration
    estimators = {m: Ssde(setup.array, cal.ccc, cal.cim_far, SsdeConfig(mode=m)) for m in MODES}
    arraytrack = ArrayTrack(setup.array, cal.ccc)
    if progress:
        progress(f"far: measuring {points} objects in '{setup.scene.name}' with {packets} packets")
    snaps = setup.meter.snapshots(far_position_m(theta, dist), packets, rng)
    fixes: dict[str, list[DirectionFix]] = {m: [] for m in (*MODES, "arraytrack")}
    for snap in snaps:
        for m, est in estimators.items():
            fixes[m].append(est.estimate(snap))
        fixes["arraytrack"].append(arraytrack.estimate(snap))
    errors = {m: angle_error_deg(np.array([f.theta_rad for f in fx]), theta) for m, fx in fixes.items()}
    report: dict = {"n": int(points), "scene": setup.scene.name, "array": setup.array.name, "packets": packets,
                    "seed": seed, "mode": mode}
    report.update(summary(errors[mode], "", "deg"))
    at = summary(errors["arraytrack"], "arraytrack_", "deg")
    report.update({k: v for k, v in at.items() if "p90" not in k})
    report["modes"] = {m: summary(errors[m], "", "deg") for m in MODES}
    worst = int(np.argmax(errors[mode]))
    report["worst_case"] = {"theta_deg": float(np.rad2deg(theta[worst])), "distance_m": float(dist[worst])}
    return FarResult(report, theta, errors, fixes[mode][0])


def angular_noise(setup: EvaluationSetup, seed: int, *, packets: int = 8, repeats: int = 40,
                  directions_deg: tuple[float, ...] = (-50.0, -25.0, 0.0, 25.0, 50.0), distance_m: float = 4.0,
                  mode: str = "equivalent") -> dict[str, float]:
    """SSDE's angular noise (std over repeated snapshots) beside the CRB for the snapshots' own noise.

    Measured outdoors (one path), so the bound is the single-path one; averaged over ``directions_deg``.
    """
    rng = np.random.default_rng([seed, 3])
    physics = setup.physics
    outdoor = channel_meter(physics, make_scene("outdoor", seed=seed)) if setup.scene.name != "outdoor" else setup.meter
    cal = setup.calibration
    ssde = Ssde(setup.array, cal.ccc, cal.cim_far, SsdeConfig(mode=mode))
    manifold = ssde.equivalent
    stds, bounds = [], []
    for theta_deg in directions_deg:
        pos = np.repeat(far_position_m(np.deg2rad([theta_deg]), distance_m), repeats, axis=0)
        snaps = outdoor.snapshots(pos, packets, rng)
        fixes = [ssde.estimate(s) for s in snaps]
        est = np.array([f.theta_rad for f in fixes])
        stds.append(float(np.std(est)))
        noise = float(np.mean([calibrated_noise_power(s, cal.ccc) for s in snaps]))
        amp = complex(np.mean([f.paths_amplitude[0] for f in fixes]))
        bounds.append(direction_crb_rad(lambda t: manifold.steering(t, setup.array.count), float(np.mean(est)),
                                        amp, noise))
    noise_deg = float(np.rad2deg(np.sqrt(np.mean(np.square(stds)))))
    crb_deg = float(np.rad2deg(np.sqrt(np.mean(np.square(bounds)))))
    return {"angular_noise_deg": noise_deg, "angular_crb_deg": crb_deg, "angular_noise_over_crb": noise_deg / crb_deg}


@dataclass(frozen=True)
class NearResult:
    report: dict
    truth_m: np.ndarray
    errors_m: dict[str, np.ndarray]
    example: LocationFix


def evaluate_near(setup: EvaluationSetup, points: int, seed: int, *, packets: int = 8,
                  progress: Progress | None = None) -> NearResult:
    """NRP and RFly on near objects, and the near/far decision over near and far objects mixed."""
    rng = np.random.default_rng([seed, 4])
    cal = setup.calibration
    nrp = Nrp(setup.array, cal.ccc, cal.cim_near)
    rfly = RFly(setup.array, cal.ccc, cal.cim_near)
    pts = place_near_objects(setup.scene, rng, points)
    if progress:
        progress(f"near: measuring {points} objects in '{setup.scene.name}' with {packets} packets")
    snaps = setup.meter.snapshots(near_position_m(pts[:, 0], pts[:, 1]), packets, rng)
    fixes = {"nrp": [nrp.estimate(s) for s in snaps], "rfly": [rfly.estimate(s) for s in snaps]}
    errors = {k: np.array([np.hypot(f.x_m - p[0], f.y_m - p[1]) for f, p in zip(v, pts, strict=True)])
              for k, v in fixes.items()}
    theta, dist = place_far_objects(setup.scene, rng, points)
    far_snaps = setup.meter.snapshots(far_position_m(theta, dist), packets, rng)

    def decide(s: ChannelSnapshot) -> bool:
        return cal.near_far.is_near(nrp.similarity(cal.ccc.apply(s.h)))

    correct = [decide(s) for s in snaps] + [not decide(s) for s in far_snaps]
    report: dict = {"n": int(points), "scene": setup.scene.name, "array": setup.array.name, "packets": packets,
                    "seed": seed}
    report.update(summary(errors["nrp"], "", "m"))
    report.update({k: v for k, v in summary(errors["rfly"], "rfly_", "m").items() if "p90" not in k})
    report["near_far_accuracy"] = float(np.mean(correct))
    report["near_far_n"] = len(correct)
    report["near_far_rule"] = {"gamma_level": cal.near_far.gamma_level, "count_threshold": cal.near_far.count_threshold}
    return NearResult(report, pts, errors, fixes["nrp"][0])

"""Accuracy evaluation against the emulator's ground truth: the only code that sees both truth and fixes.

Objects are placed at random (seeded) in a scene, measured by the emulator, located by the localizers from
the snapshots alone, and compared with where they were put. Calibration is measured first on the ``outdoor``
scene of the same physical array, as a user would.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from multiprocessing import get_context
from typing import Any, TypeVar

import numpy as np

from polo.array import SPEED_OF_LIGHT_M_S, ArrayDefinition, paper_to_world
from polo.calibration.model import CHANNEL_MATCH_HZ, Calibration, CccReference, CimFar, at_channel
from polo.calibration.procedure import (
    SnapshotMeter,
    far_position_m,
    near_position_m,
    run_calibration,
    sample_far_points,
    sample_near_points,
)
from polo.errors import PoloError
from polo.link.constants import MAX_ELEMENTS
from polo.localize.arraytrack import ArrayTrack
from polo.localize.crb import direction_crb_rad
from polo.localize.diversity import DiversityConfig, DiversityFusion, Look, NearFusion
from polo.localize.doa import DirectionFix, calibrated_noise_power
from polo.localize.locator import Locator
from polo.localize.nrp import LocationFix, Nrp, NrpConfig
from polo.localize.rfly import RFly
from polo.localize.ssde import MODES, Ssde, SsdeConfig
from polo.sdr.emulator.measure import ChannelLevelTce, HopSchedule
from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
from polo.sdr.emulator.robot import EmulatedRobot, RobotConfig
from polo.sdr.emulator.scene import SCENE_NAMES, Scene, make_scene
from polo.sdr.gen2.regions import channel_plan
from polo.sdr.snapshot import ChannelSnapshot

MeterFactory = Callable[[ArrayPhysics, Scene], SnapshotMeter]
Progress = Callable[[str], None]
T = TypeVar("T")


def channel_meter(physics: ArrayPhysics, scene: Scene) -> SnapshotMeter:
    """Channel-level TCE measurement model of the emulator."""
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
        # Calibrated at channel level even for signal-chain evaluations: through the IQ chain the ~700
        # placements at 200 packets take about 20 minutes, and both chains deliver snapshots on the same scale
        # (measured: room far error 2.02 deg through the signal chain with this calibration, 1.90 at channel
        # level). The operator procedure through the full chain belongs to the calibration issue.
        outdoor = channel_meter(physics, make_scene("outdoor", seed=seed))
        calibration = run_calibration(array, outdoor, np.random.default_rng([seed, 1]), progress=progress)
    scene = make_scene(scene_name, seed=seed)
    return EvaluationSetup(array, physics, scene, meter_factory(physics, scene), calibration)


def _inside(scene: Scene, positions: np.ndarray) -> np.ndarray:
    return np.asarray(scene.inside(positions), dtype=bool)


def place_far_objects(scene: Scene, rng: np.random.Generator, count: int,
                      range_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Directions (rad) and distances (m), uniform over [-70, 70] deg and 2-6 m (or all at ``range_m``), where the
    scene has room."""
    lo_m, hi_m = (2.0, 6.0) if range_m is None else (range_m, range_m)
    thetas, dists = np.empty(0), np.empty(0)
    for _ in range(1000):
        t, d = sample_far_points(rng, 2 * count, min_m=lo_m, max_m=hi_m)
        ok = _inside(scene, far_position_m(t, d))
        thetas, dists = np.concatenate([thetas, t[ok]]), np.concatenate([dists, d[ok]])
        if thetas.size >= count:
            return thetas[:count], dists[:count]
    raise PoloError(f"scene '{scene.name}' has no room for far-range objects"
                    + ("" if range_m is None else f" at {range_m} m; choose a shorter --range-m"))


def place_near_objects(scene: Scene, rng: np.random.Generator, count: int) -> np.ndarray:
    """Paper-frame near points (count, 2) 0.4-1 m from the array, inside the scene."""
    pts = np.empty((0, 2))
    for _ in range(1000):
        cand = sample_near_points(rng, 2 * count)
        pts = np.vstack([pts, cand[_inside(scene, near_position_m(cand[:, 0], cand[:, 1]))]])
        if pts.shape[0] >= count:
            return pts[:count]
    raise PoloError(f"scene '{scene.name}' has no room for near-range objects")


def measure_answering(setup: EvaluationSetup, place: Callable[[int], Any], to_positions: Callable[[Any], np.ndarray],
                      count: int, packets: int, rng: np.random.Generator) -> tuple[Any, list[ChannelSnapshot], int]:
    """Place and measure objects until ``count`` of them answered the reader.

    A tag the reader cannot power sends nothing (the snapshot is invalid); a user would simply see no reads, so
    such placements are replaced and counted, never scored. Returns the placements that answered (in the form
    ``place`` gives them), their snapshots and how many did not answer.
    """
    kept: list[Any] = []
    snaps: list[ChannelSnapshot] = []
    silent = 0
    for _ in range(100):
        batch = place(count - len(snaps))
        got = setup.meter.snapshots(to_positions(batch).reshape(-1, 3), packets, rng)
        ok = np.array([s.valid for s in got])
        silent += int(np.count_nonzero(~ok))
        kept.append(_take(batch, ok))
        snaps.extend(s for s, good in zip(got, ok, strict=True) if good)
        if len(snaps) >= count:
            return _concat(kept), snaps, silent
    raise PoloError(f"tags in scene '{setup.scene.name}' hardly ever answer; check the reader configuration")


def _take(batch: Any, mask: np.ndarray) -> Any:
    return tuple(b[mask] for b in batch) if isinstance(batch, tuple) else batch[mask]


def _concat(parts: list[Any]) -> Any:
    if isinstance(parts[0], tuple):
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(len(parts[0])))
    return np.concatenate(parts)


def angle_error_deg(estimate_rad: np.ndarray, truth_rad: np.ndarray) -> np.ndarray:
    return np.abs(np.rad2deg(np.asarray(estimate_rad) - np.asarray(truth_rad)))


def far_by_channel(setup: EvaluationSetup, build: Callable[[ArrayDefinition, CccReference, CimFar], T]
                   ) -> Callable[[float | None], T]:
    """A far localizer per calibrated channel, built once on that channel's CCC reference and far model at its
    wavelength (:meth:`~polo.calibration.model.Calibration.far_model`: the nearest channel serves one not
    calibrated), for a snapshot's carrier."""
    cache: dict[float, T] = {}

    def get(channel_hz: float | None) -> T:
        choice = setup.calibration.far_model(channel_hz)
        if choice.channel_hz not in cache:
            cache[choice.channel_hz] = build(at_channel(setup.array, choice.channel_hz), choice.ccc, choice.cim_far)
        return cache[choice.channel_hz]
    return get


def near_by_channel(setup: EvaluationSetup, build: Callable[[ArrayDefinition, Calibration], T]
                    ) -> Callable[[float | None], T]:
    """A near localizer per channel with a near model (:meth:`~polo.calibration.model.Calibration.near_model`),
    built once on that channel's view of the calibration at its wavelength, for a snapshot's carrier."""
    cache: dict[float, T] = {}

    def get(channel_hz: float | None) -> T:
        view, f, _ = setup.calibration.near_model(channel_hz)
        if f not in cache:
            cache[f] = build(at_channel(setup.array, f), view)
        return cache[f]
    return get


def _report_head(setup: EvaluationSetup, n: int, seed: int, **fields: Any) -> dict:
    """The keys every evaluation report starts with."""
    return {"n": int(n), "scene": setup.scene.name, "array": setup.array.name, "seed": seed, **fields}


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


# The paper's SSDE (III-E): equivalent uniform array, smoothing and MUSIC peaks, no maximum-likelihood refinement.
PAPER_SSDE = SsdeConfig(mode="equivalent", refine=False, path_selection="strongest")
# The paper's NRP (III-F): the nearest reference point's coupling phases, no multipath cancellation.
PAPER_NRP = NrpConfig(interpolate_coupling=False, cancel_paths=0, amplitudes=False)
# Poses fused over a motion of --motion-m when no hopping reader sets the number of looks.
MOTION_POSES = 9
# Near looks: the robot stops driving towards its first NRP fix this far from it (broadside distance and range),
# clear of the 5 cm the emulator's point sources need from the wires.
NEAR_STANDOFF_M = 0.25


@dataclass(frozen=True)
class Diversity:
    """Snapshots fused per object: on a hopping reader's channels (``hop``: a plan of ``hw/regions.toml``) and from
    poses up to ``motion_m`` along the way to it. ``looks`` None: one per channel of the plan with ``hop``, else
    ``MOTION_POSES`` with motion, else one (no fusion). Near range on a hopping reader needs a near model per
    channel (:func:`check_near_channels`)."""

    hop: str | None = None
    motion_m: float = 0.0
    looks: int | None = None

    def __post_init__(self) -> None:
        if self.motion_m < 0 or (self.looks is not None and self.looks < 1):
            raise PoloError("--motion-m must be >= 0 and --looks >= 1")
        if self.hop is not None:
            channel_plan(self.hop)  # a one-line error naming the known plans

    def schedule(self, seed: int) -> HopSchedule | None:
        return None if self.hop is None else HopSchedule.from_plan(self.hop, seed)

    @property
    def count(self) -> int:
        if self.looks is not None:
            return self.looks
        if self.hop is not None:
            return channel_plan(self.hop).count
        return MOTION_POSES if self.motion_m > 0 else 1

    @property
    def active(self) -> bool:
        return self.hop is not None or self.motion_m > 0


def evaluate_far(setup: EvaluationSetup, points: int, seed: int, *, packets: int = 8, mode: str = "equivalent",
                 diversity: Diversity = Diversity(), max_paths: int | None = None, range_m: float | None = None,
                 progress: Progress | None = None) -> FarResult:
    """SSDE (both modes), the paper's SSDE and ArrayTrack on the same snapshots of far objects (2-6 m, or all at
    ``range_m``), each snapshot located on its channel's model; with ``diversity``, each object's snapshots over
    channels and poses fused as well (the top-level keys then)."""
    rng = np.random.default_rng([seed, 2])
    cal = setup.calibration
    configs = {**{m: SsdeConfig(mode=m, max_paths=max_paths) for m in MODES}, "ssde_paper": PAPER_SSDE}
    estimators: dict[str, Callable[[float | None], Ssde | ArrayTrack]] = {
        m: far_by_channel(setup, partial(Ssde, config=cfg)) for m, cfg in configs.items()}
    estimators["arraytrack"] = far_by_channel(setup, lambda a, c, f: ArrayTrack(a, c))
    hop = diversity.schedule(seed)
    if hop is not None:
        if not isinstance(setup.meter, ChannelLevelTce):
            raise PoloError("--hop is emulated at channel level only; drop --signal")
        setup = replace_meter(setup, ChannelLevelTce(setup.physics, setup.scene, hop=hop))
    if progress:
        progress(f"far: measuring {points} objects in '{setup.scene.name}' with {packets} packets")
    (theta, dist), snaps, silent = measure_answering(
        setup, lambda n: place_far_objects(setup.scene, rng, n, range_m), lambda p: far_position_m(*p), points,
        packets, rng
    )
    fixes: dict[str, list[DirectionFix]] = {m: [est(s.channel_hz).estimate(s) for s in snaps]
                                            for m, est in estimators.items()}
    top = mode
    if diversity.active:
        fusion = DiversityFusion(setup.array, cal)
        looks = far_looks(setup, far_position_m(theta, dist), snaps, [f.theta_rad for f in fixes[mode]], diversity,
                          hop, packets, np.random.default_rng([seed, 6]))
        fixes["fused"] = [fusion.estimate(obj) for obj in looks]
        spectrum_only = DiversityFusion(setup.array, cal, DiversityConfig(delay=None))
        fixes["fused_spectrum"] = [spectrum_only.estimate(obj) for obj in looks]
        top = "fused"
    errors = {m: angle_error_deg(np.array([f.theta_rad for f in fx]), theta) for m, fx in fixes.items()}
    report = _report_head(setup, points, seed, packets=packets, mode=mode, unanswered=silent,
                          calibrated_channels=int(cal.channels_hz.size))
    if range_m is not None:
        report["range_m"] = range_m
    report.update(far_summary(errors, mode))
    if diversity.active:
        report.update(hop=diversity.hop, motion_m=diversity.motion_m, looks=diversity.count,
                      looks_used_mean=float(np.mean([len(obj) for obj in looks])))
    if max_paths is not None:
        report["max_paths"] = max_paths
    worst = int(np.argmax(errors[top]))
    report["worst_case"] = {"theta_deg": float(np.rad2deg(theta[worst])), "distance_m": float(dist[worst])}
    return FarResult(report, theta, errors, fixes[top][0])


def far_summary(errors: dict[str, np.ndarray], mode: str) -> dict:
    """The far report's error keys: the fused estimate (if any, else SSDE ``mode``) at the top level, the fused
    spectrum's peak without the delay choice (``fused_spectrum_*``) and the single-snapshot SSDE ``mode`` beside
    it, the paper's SSDE, ArrayTrack and each mode."""
    top = "fused" if "fused" in errors else mode
    out: dict[str, Any] = summary(errors[top], "", "deg")
    if "fused_spectrum" in errors:
        out.update(summary(errors["fused_spectrum"], "fused_spectrum_", "deg"))
    out.update(summary(errors["ssde_paper"], "ssde_paper_", "deg"))
    at = summary(errors["arraytrack"], "arraytrack_", "deg")
    out.update({k: v for k, v in at.items() if "p90" not in k})
    out["modes"] = {m: summary(errors[m], "", "deg") for m in MODES}
    if "fused" in errors:
        out["single_mean_error_deg"] = float(np.mean(errors[mode]))
    return out


def replace_meter(setup: EvaluationSetup, meter: SnapshotMeter) -> EvaluationSetup:
    return EvaluationSetup(setup.array, setup.physics, setup.scene, meter, setup.calibration, setup.extras)


def far_looks(setup: EvaluationSetup, objects_m: np.ndarray, first: list[ChannelSnapshot],
              first_theta_rad: list[float], diversity: Diversity, hop: HopSchedule | None, packets: int,
              rng: np.random.Generator) -> list[list[Look]]:
    """Each object's looks: its first snapshot, then one per dwell of the hopping reader (or per pose), the
    robot driving up to ``motion_m`` along its first fix (its own estimate, never the truth) with odometry
    error (:class:`~polo.sdr.emulator.robot.EmulatedRobot`). Looks the tag did not answer are left out."""
    if diversity.motion_m == 0:
        return static_looks(setup, objects_m, first, diversity.count, hop, packets, rng)
    step_m = diversity.motion_m / max(diversity.count - 1, 1)
    return [_looks(setup, obj, snap, theta, step_m, diversity, hop, packets, rng)
            for obj, snap, theta in zip(objects_m, first, first_theta_rad, strict=True)]


def _look_interval_s(setup: EvaluationSetup, step_m: float, hop: HopSchedule | None, packets: int) -> float:
    """Time from one look to the next: a dwell of the hopping reader, else the drive of ``step_m`` or the packets."""
    assert isinstance(setup.meter, ChannelLevelTce)
    return hop.dwell_s if hop is not None else max(step_m / RobotConfig().speed_m_s,
                                                   packets / setup.meter.config.read_rate_hz)


def static_looks(setup: EvaluationSetup, objects_m: np.ndarray, first: list[ChannelSnapshot], count: int,
                 hop: HopSchedule | None, packets: int, rng: np.random.Generator) -> list[list[Look]]:
    """Each object's looks from where it was first measured (no motion): its first snapshot, then ``count`` - 1
    more a dwell (or a look's time) apart, all objects' looks measured in one batch so that each carrier's paths
    are traced once for every object (the scene's path tracing dominates the cost per call). Looks the tag did
    not answer are left out."""
    assert isinstance(setup.meter, ChannelLevelTce)
    dt_s = _look_interval_s(setup, 0.0, hop, packets)
    starts = np.array([s.time_s for s in first])[:, None] + dt_s * np.arange(1, count)[None, :]   # (B, L - 1)
    positions = np.repeat(np.asarray(objects_m, dtype=float), count - 1, axis=0)
    more = setup.meter.snapshots(positions, packets, rng, start_times_s=starts.ravel())
    per_object = [more[i * (count - 1):(i + 1) * (count - 1)] for i in range(len(first))]
    return [[Look(snap)] + [Look(s) for s in rest if s.valid] for snap, rest in zip(first, per_object, strict=True)]


def _looks(setup: EvaluationSetup, obj: np.ndarray, first: ChannelSnapshot, heading_rad: float, step_m: float,
           diversity: Diversity, hop: HopSchedule | None, packets: int, rng: np.random.Generator) -> list[Look]:
    """One object's looks after ``first``: per dwell of the hopping reader (or per pose), the robot driving
    ``step_m`` per look along ``heading_rad`` with odometry error; looks the tag did not answer left out."""
    assert isinstance(setup.meter, ChannelLevelTce)
    times = first.time_s + _look_interval_s(setup, step_m, hop, packets) * np.arange(1, diversity.count)
    looks = [Look(first)]
    robot = EmulatedRobot(setup.scene, rng, obstacles=setup.scene.obstacles_for(obj))
    for t in times:
        robot.drive(heading_rad, step_m)
        meter = ChannelLevelTce(setup.physics, robot.view(), hop=hop)
        s = meter.snapshots((obj - np.r_[robot.true_xy_m, 0.0])[None, :], packets, rng,
                            start_times_s=np.array([t]))[0]
        if s.valid:
            odo = robot.odometry()
            looks.append(Look(s, odo.xy_m, odo.heading_rad))
    return looks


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


# What the array sees of a near object decides what near/far should answer (POLO III-G; Fig. 24, Sec. V-C4): NRP
# assumes the object's own wavefront dominates ("in the near range, the multipath reflections from environment are
# not severe", Sec. V-D); where a reflection or the environment's sum outweighs it, the array sees a multipath
# field whose strongest path the approach follows, as the robot does in the paper's NLOS case. "Dominates" is the
# Rician boundary: the strongest path carries more power than all the others together (K >= 0 dB).
SEEN_NEAR_K_DB = 0.0


def seen_near(scene: Scene, array: ArrayDefinition, positions_m: np.ndarray, reach_m: float = 1.0) -> tuple[
    np.ndarray, np.ndarray
]:
    """Whether the array sees each object (positions (B, 3)) as near, from the scene's ground-truth paths to the
    array centre: its strongest path is no longer than ``reach_m`` (the near range, ~1 m) and holds a Rician K of
    at least ``SEEN_NEAR_K_DB`` over the rest; and that K (dB), (B,) each. Far objects (2-6 m) are never seen near:
    no path of theirs is shorter than their range."""
    fields, lengths = [], []
    for block in scene.paths(np.atleast_2d(positions_m), np.zeros((1, 3)), array.wavenumber_rad_m,
                             array.frequency_hz):
        fields.append(block.field[:, :, 0])
        lengths.append(block.length_m[:, :, 0])
    power = np.abs(np.concatenate(fields, axis=1)) ** 2
    strongest = np.argmax(power, axis=1)
    rows = np.arange(power.shape[0])
    top = power[rows, strongest]
    k_db = 10.0 * np.log10(top / np.maximum(power.sum(axis=1) - top, 1e-300))
    near = (np.concatenate(lengths, axis=1)[rows, strongest] <= reach_m) & (k_db >= SEEN_NEAR_K_DB)
    return near, k_db


def check_near_channels(calibration: Calibration, plan: str) -> None:
    """Refuse near range on a hopping reader unless every channel of ``plan`` has its own near model: the elements'
    coupling changes across the band, so one channel's near model would mislocate the others' snapshots."""
    near_hz = np.array([c.channel_hz for c in calibration.channels if c.cim_near is not None])
    centres = channel_plan(plan).centres_hz
    if near_hz.size == 0 or np.any(np.min(np.abs(centres[:, None] - near_hz[None, :]), axis=1) > CHANNEL_MATCH_HZ):
        raise PoloError(f"near range with --hop {plan} needs a near model on every channel of the plan; make the file "
                        f"with `polo calibrate --channels {plan} --near-channels` and pass it with --calibration")


def evaluate_near(setup: EvaluationSetup, points: int, seed: int, *, packets: int = 8,
                  diversity: Diversity = Diversity(), progress: Progress | None = None) -> NearResult:
    """NRP and RFly on near objects, and the near/far decision over near and far objects mixed, each snapshot on
    its channel's near model; with ``diversity``, each object's NRP fixes (ours and the paper's) over a hopping
    reader's channels and from poses on the way to it fused as well (the top-level keys then). The decision is
    scored twice, ours and the paper's count alike: against where the objects are (``near_far_accuracy``) and
    against what the array sees of them (:func:`seen_near`, ``near_far_seen_accuracy``)."""
    if diversity.active and not isinstance(setup.meter, ChannelLevelTce):
        raise PoloError("--hop and --motion-m are emulated at channel level only; drop --signal")
    hop = diversity.schedule(seed)
    if hop is not None:
        assert diversity.hop is not None
        check_near_channels(setup.calibration, diversity.hop)
        setup = replace_meter(setup, ChannelLevelTce(setup.physics, setup.scene, hop=hop))
    rng = np.random.default_rng([seed, 4])
    cal = setup.calibration
    locator = Locator(setup.array, cal)
    localizers = {"nrp": lambda f: locator.nrp_for(f)[0],
                  "nrp_paper": near_by_channel(setup, lambda a, v: Nrp(a, v.ccc, v.cim_near, PAPER_NRP)),
                  "rfly": near_by_channel(setup, lambda a, v: RFly(a, v.ccc, v.cim_near))}
    if progress:
        progress(f"near: measuring {points} objects in '{setup.scene.name}' with {packets} packets")
    pts, snaps, silent = measure_answering(
        setup, lambda n: place_near_objects(setup.scene, rng, n), lambda p: near_position_m(p[:, 0], p[:, 1]),
        points, packets, rng,
    )
    fixes = {k: [est(s.channel_hz).estimate(s) for s in snaps] for k, est in localizers.items()}
    looks: list[list[Look]] = []
    if diversity.active:
        looks = near_looks(setup, pts, snaps, fixes["nrp"], diversity, hop, packets, np.random.default_rng([seed, 8]))
        fixes["fused"] = [NearFusion(localizers["nrp"]).estimate(obj) for obj in looks]
        fixes["nrp_paper_fused"] = [NearFusion(localizers["nrp_paper"]).estimate(obj) for obj in looks]
    truth_xy = paper_to_world(pts[:, 0], pts[:, 1])
    errors = {k: np.array([np.hypot(*(f.array_xy_m - t)) for f, t in zip(v, truth_xy, strict=True)])
              for k, v in fixes.items()}
    _, far_snaps, far_silent = measure_answering(
        setup, lambda n: place_far_objects(setup.scene, rng, n), lambda p: far_position_m(*p), points, packets, rng
    )
    outcomes = [locator.decide(s) for s in snaps + far_snaps]
    truth_near = np.arange(len(outcomes)) < len(snaps)
    said_near = np.array([o.near for o in outcomes])
    correct = said_near == truth_near
    rule = locator.calibration.near_far

    def paper_near(s: ChannelSnapshot) -> bool:  # POLO III-G's count alone, on the same similarity maps
        nrp = locator.nrp_for(s.channel_hz)[0]
        return rule.is_near(nrp.similarity(nrp.ccc.calibrate(s)))
    paper_said = np.array([paper_near(s) for s in snaps + far_snaps])
    paper = paper_said == truth_near
    seen, k_db = seen_near(setup.scene, setup.array, near_position_m(pts[:, 0], pts[:, 1]))
    truth_seen = np.concatenate([seen, np.zeros(len(far_snaps), bool)])
    report = _report_head(setup, points, seed, packets=packets, unanswered=silent + far_silent, near_unanswered=silent,
                          calibrated_channels=int(cal.channels_hz.size))
    report.update(near_summary(errors))
    report["near_far_accuracy"] = float(np.mean(correct))
    report["near_far_n"] = len(correct)
    report["near_far_unsure"] = float(np.mean([o.answer == "unsure" for o in outcomes]))
    report["near_far_paper_accuracy"] = float(np.mean(paper))
    report["near_far_seen_accuracy"] = float(np.mean(said_near == truth_seen))
    report["near_far_paper_seen_accuracy"] = float(np.mean(paper_said == truth_seen))
    report["near_seen_share"] = float(np.mean(seen))
    report["near_k_db_median"] = float(np.median(k_db))
    score = locator.near_far.fit_gamma
    report["near_far_rule"] = {"gamma_level": rule.gamma_level, "count_threshold": rule.count_threshold,
                               "fit_paths": score.fit_paths, "fit_weight": score.fit_weight,
                               "gamma_weight": score.gamma_weight, "bias": score.bias, "unsure_band": score.band}
    if diversity.active:
        report.update(hop=diversity.hop, motion_m=diversity.motion_m, looks=diversity.count,
                      looks_used_mean=float(np.mean([len(obj) for obj in looks])))
    top = "fused" if diversity.active else "nrp"
    return NearResult(report, pts, errors, fixes[top][0])


def near_summary(errors: dict[str, np.ndarray]) -> dict:
    """The near report's error keys: the fused NRP (if any, else one look's) at the top level, one look's beside
    it, RFly and the paper's NRP (one look, and fused over the same looks)."""
    fused = "fused" in errors
    out: dict[str, Any] = summary(errors["fused" if fused else "nrp"], "", "m")
    out.update({k: v for k, v in summary(errors["rfly"], "rfly_", "m").items() if "p90" not in k})
    out.update(summary(errors["nrp_paper"], "nrp_paper_", "m"))
    if fused:
        out["single_mean_error_m"] = float(np.mean(errors["nrp"]))
        out.update(summary(errors["nrp_paper_fused"], "nrp_paper_fused_", "m"))
    return out


def near_looks(setup: EvaluationSetup, objects_paper_m: np.ndarray, first: list[ChannelSnapshot],
               first_fixes: list[LocationFix], diversity: Diversity, hop: HopSchedule | None, packets: int,
               rng: np.random.Generator) -> list[list[Look]]:
    """Each near object's looks: its first snapshot, then one per dwell of the hopping reader (or per pose) as the
    robot drives up to ``motion_m`` towards its first NRP fix (its own estimate, never the truth), stopping
    ``NEAR_STANDOFF_M`` short of it, with odometry error (:class:`~polo.sdr.emulator.robot.EmulatedRobot`). Looks
    the tag did not answer are left out."""
    if diversity.motion_m == 0:
        objects_m = near_position_m(objects_paper_m[:, 0], objects_paper_m[:, 1])
        return static_looks(setup, objects_m, first, diversity.count, hop, packets, rng)
    out: list[list[Look]] = []
    for p, snap, fix in zip(objects_paper_m, first, first_fixes, strict=True):
        obj = near_position_m(p[0:1], p[1:2]).reshape(3)
        x_m, y_m = fix.array_xy_m
        bearing = float(np.arctan2(x_m, y_m))
        room_m = min(np.hypot(x_m, y_m) - NEAR_STANDOFF_M, (y_m - NEAR_STANDOFF_M) / max(np.cos(bearing), 1e-3))
        step_m = min(diversity.motion_m, max(room_m, 0.0)) / max(diversity.count - 1, 1)
        out.append(_looks(setup, obj, snap, bearing, step_m, diversity, hop, packets, rng))
    return out


def evaluate_los(setup: EvaluationSetup, trials: int, seed: int, *, steps: int = 6, step_m: float = 0.12,
                 packets: int = 8, tolerance_deg: float = 3.0, progress: Progress | None = None) -> dict:
    """LOS recognition (POLO III-E3) on robot runs towards far objects.

    In each trial the robot takes ``steps`` fixes, advancing ``step_m`` along its current strongest direction
    between them, then names the LOS path. A trial succeeds when the named bearing is within ``tolerance_deg``
    of the true one from the last position; the strongest path of the last fix is the baseline.
    """
    from polo.localize.losnlos import recognise_los
    from polo.sdr.emulator.robot import scene_seen_from

    rng = np.random.default_rng([seed, 5])
    cal = setup.calibration
    ssde = Ssde(setup.array, cal.ccc, cal.cim_far)
    theta, dist = place_far_objects(setup.scene, rng, trials)
    objects = far_position_m(theta, dist)
    if progress:
        progress(f"los: {trials} robot runs of {steps} fixes in '{setup.scene.name}'")
    los_ok, strongest_ok = [], []
    silent = 0
    for obj in objects:
        robot = np.zeros(2)
        fixes: list[DirectionFix] = []
        for _ in range(steps):
            if fixes:
                robot = robot + step_m * np.array([np.sin(fixes[-1].theta_rad), np.cos(fixes[-1].theta_rad)])
            meter = channel_meter(setup.physics, scene_seen_from(setup.scene, robot))
            snap = meter.snapshot(obj - np.r_[robot, 0.0], packets, rng)
            if not snap.valid:
                break
            fixes.append(ssde.estimate(snap))
        if len(fixes) < steps:
            silent += 1
            continue
        truth = np.arctan2(obj[0] - robot[0], obj[1] - robot[1])
        decision = recognise_los(fixes)
        los_ok.append(angle_error_deg(decision.los_bearing_rad, truth) < tolerance_deg)
        strongest_ok.append(angle_error_deg(fixes[-1].theta_rad, truth) < tolerance_deg)
    if not los_ok:
        raise PoloError(f"no robot run in scene '{setup.scene.name}' kept the tag answering; try another seed")
    report = _report_head(setup, len(los_ok), seed, packets=packets, unanswered=silent, steps=steps, step_m=step_m,
                          tolerance_deg=tolerance_deg)
    report.update(los_accuracy=float(np.mean(los_ok)), strongest_path_accuracy=float(np.mean(strongest_ok)))
    return report


@dataclass(frozen=True)
class RoomsTask:
    """One room of a many-room evaluation: everything a worker process needs (the calibration is shared)."""

    kind: str  # "far" or "near"
    array: ArrayDefinition
    scene_name: str
    seed: int
    points: int
    packets: int
    calibration: Calibration
    signal: bool = False
    mode: str = "equivalent"
    diversity: Diversity = Diversity()
    max_paths: int | None = None
    range_m: float | None = None


def _run_room(task: RoomsTask) -> FarResult | NearResult:
    meter = signal_meter if task.signal else channel_meter
    setup = prepare(task.array, task.scene_name, task.seed, meter_factory=meter, calibration=task.calibration)
    if task.kind == "far":
        return evaluate_far(setup, task.points, task.seed, packets=task.packets, mode=task.mode,
                            diversity=task.diversity, max_paths=task.max_paths, range_m=task.range_m)
    return evaluate_near(setup, task.points, task.seed, packets=task.packets, diversity=task.diversity)


def evaluate_rooms(tasks: list[RoomsTask], *, workers: int = 1, progress: Progress | None = None) -> tuple[
    list[FarResult | NearResult], dict
]:
    """Evaluate one scene draw per task (in ``workers`` processes; each room's randomness comes from its own
    seed, so the output does not depend on the worker count) and report the mean over all objects with the
    spread of the rooms' means (``room_mean_error_*``: list, median, worst) for ours and the paper's method."""
    if not tasks:
        raise PoloError("--seeds must be >= 1")
    if progress:
        progress(f"{tasks[0].kind}: {len(tasks)} rooms of '{tasks[0].scene_name}', {tasks[0].points} objects each, "
                 f"{workers} worker(s)")
    if workers > 1 and len(tasks) > 1:
        with ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=get_context("spawn")) as pool:
            results = list(pool.map(_run_room, tasks))
    else:
        results = [_run_room(t) for t in tasks]
    return results, merge_rooms(results, [t.seed for t in tasks])


def merge_rooms(results: list[FarResult | NearResult], seeds: list[int]) -> dict:
    """One report over all rooms' objects, with the per-room means of ours and of the paper's method."""
    first = results[0].report
    far = isinstance(results[0], FarResult)
    errors = {k: np.concatenate([r.errors_deg[k] if isinstance(r, FarResult) else r.errors_m[k] for r in results])
              for k in (results[0].errors_deg if isinstance(results[0], FarResult) else results[0].errors_m)}
    report = {k: v for k, v in first.items() if not k.startswith(("mean_", "p90_", "max_", "worst"))}
    report.update(n=int(sum(r.report["n"] for r in results)), seed=seeds[0], seeds=len(seeds), room_seeds=seeds,
                  unanswered=int(sum(r.report["unanswered"] for r in results)))
    if "near_unanswered" in first:
        report["near_unanswered"] = int(sum(r.report["near_unanswered"] for r in results))
    if "looks_used_mean" in first:
        report["looks_used_mean"] = float(np.mean([r.report["looks_used_mean"] for r in results]))
    unit = "deg" if far else "m"
    if far:
        top = "fused" if "fused" in errors else first["mode"]
        report.update(far_summary(errors, first["mode"]))
        paper = "ssde_paper"
    else:
        top, paper = ("fused", "nrp_paper_fused") if "fused" in errors else ("nrp", "nrp_paper")
        report.update(near_summary(errors))
        weights = np.array([r.report["near_far_n"] for r in results])
        acc = np.array([r.report["near_far_accuracy"] for r in results])
        paper_acc = np.array([r.report["near_far_paper_accuracy"] for r in results])
        report.update({k: float(np.sum(np.array([r.report[k] for r in results]) * weights) / np.sum(weights))
                       for k in ("near_far_accuracy", "near_far_unsure", "near_far_paper_accuracy",
                                 "near_far_seen_accuracy", "near_far_paper_seen_accuracy", "near_seen_share")})
        seen_acc = np.array([r.report["near_far_seen_accuracy"] for r in results])
        # the median over the rooms of each room's median K (the rooms hold the same number of near objects)
        report.update(near_far_n=int(weights.sum()),
                      near_k_db_median=float(np.median([r.report["near_k_db_median"] for r in results])),
                      room_near_far_accuracy=[float(a) for a in acc], room_near_far_accuracy_worst=float(acc.min()),
                      room_near_far_paper_accuracy_worst=float(paper_acc.min()),
                      room_near_far_seen_accuracy_worst=float(seen_acc.min()))
    rooms = ((top, ""), (paper, f"{paper}_")) + ((("fused_spectrum", "fused_spectrum_"),)
                                                 if "fused_spectrum" in errors else ())
    for key, name in rooms:
        means = [float(np.mean(r.errors_deg[key] if isinstance(r, FarResult) else r.errors_m[key])) for r in results]
        report[f"{name}room_mean_error_{unit}"] = means
        report[f"{name}room_mean_error_median_{unit}"] = float(np.median(means))
        report[f"{name}room_mean_error_worst_{unit}"] = float(np.max(means))
    worst_room = int(np.argmax([np.max(r.errors_deg[top] if isinstance(r, FarResult) else r.errors_m[top])
                                for r in results]))
    if "worst_case" in results[worst_room].report:
        report["worst_case"] = {**results[worst_room].report["worst_case"], "seed": seeds[worst_room]}
    leading = [k for k in first if k in report]  # a one-room report's order first, the many-room keys after
    return {**{k: report[k] for k in leading}, **report}


def generated_array(rng: np.random.Generator) -> ArrayDefinition:
    """A random array for the generalisation checks: 6 to 11 elements (the board switches at most
    ``MAX_ELEMENTS``), 6-10 cm apart, 860-960 MHz; the default array's dipoles scaled to keep their electrical
    length (0.40 lambda), its loads and receiver."""
    from pathlib import Path

    from polo.array import parse_array

    frequency_hz = float(rng.uniform(860e6, 960e6))
    count = int(rng.integers(6, MAX_ELEMENTS + 1))
    spacing_m = float(min(rng.uniform(0.06, 0.10), 0.49 * SPEED_OF_LIGHT_M_S / frequency_hz))
    name = f"generated-{count}x{100 * spacing_m:.1f}cm-{frequency_hz / 1e6:.0f}MHz"
    text = f"""schema = 1
name = "{name}"
description = "generated for the generalisation evaluation"

[carrier]
frequency_hz = {frequency_hz:.1f}

[elements]
count = {count}
spacing_m = {spacing_m:.5f}
dipole_length_m = {0.13 * 922e6 / frequency_hz:.5f}
wire_radius_m = 0.0005
segments = 11
length_spread_rel = 0.02

[loads]
shorted_ohm = [25.0, 7.0]
open_ohm = [6.5, -98.0]

[receiver]
position_m = [0.0, -0.10, 0.0]
"""
    return parse_array(text, Path(f"{name}.toml"))

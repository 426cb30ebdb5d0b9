"""Is the stored far model geometry-free? (Issue 10 item 4.) Far error at fixed ranges with the model measured at
the plan's 3 m against an oracle measured at each range.

The file stores the far coupling without the 3 m wavefront (:mod:`polo.calibration.procedure`). At each range R
SSDE (POLO III-E) locates the same snapshots with three far models:

- ``design``: the stored model given the wavefront of ``FAR_DESIGN_DISTANCE_M`` (what :class:`Ssde` does; the
  range of an object is unknown);
- ``stored_at_range``: the stored model given R's wavefront (what a range-aware estimator would use);
- ``oracle``: the far arc measured at R itself, with R's wavefront in it, the same CCC reference.

``stored_at_range`` equal to ``oracle`` within the noise means the stored coupling does not depend on the range
it was measured at; ``design`` against ``oracle`` is what not knowing the range costs. Outdoors the ground's
reflection reaches the array from a direction that depends on the range, and the oracle's arc holds the very
reflection of its range: ``multipath=False`` runs the same check in free space, where only the wavefront
depends on the range. The oracle's arc is
measured even where the reader could not power the tag (beyond about +-70 deg at 6 m): it is an oracle, not a
procedure. The objects are emulated outdoors on several seeds; their directions are never shown to SSDE.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from polo.array import ArrayDefinition
from polo.calibration.model import FAR_DESIGN_DISTANCE_M, CimFar
from polo.calibration.plan import CalibrationPlan, far_position_m
from polo.calibration.procedure import run_calibration
from polo.errors import PoloError
from polo.localize.ssde import Ssde, SsdeConfig
from polo.sdr.emulator.measure import ChannelLevelTce, MeasurementConfig
from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
from polo.sdr.emulator.scene import Scene, make_scene

Progress = Callable[[str], None]
MODELS = ("design", "stored_at_range", "oracle")


@dataclass(frozen=True)
class RangeCheck:
    """Ranges (m), seeds (each its own outdoor scene, calibration and objects), objects per range and seed,
    packets per snapshot, directions within +-``theta_max_deg``; ``multipath`` False: calibration and objects in
    free space (the scene without its ground, walls and bodies)."""

    ranges_m: tuple[float, ...] = (2.0, 4.0, 6.0)
    seeds: tuple[int, ...] = (1, 2, 3, 4, 5)
    points: int = 40
    packets: int = 8
    theta_max_deg: float = 70.0
    scene: str = "outdoor"
    plan: CalibrationPlan = CalibrationPlan()
    mode: str = "equivalent"
    multipath: bool = True

    def __post_init__(self) -> None:
        if not self.ranges_m or min(self.ranges_m) <= 0.5 or self.points < 1 or not self.seeds:
            raise PoloError("the range check needs ranges beyond 0.5 m, one seed and one object at least")


def range_check(array: ArrayDefinition, check: RangeCheck = RangeCheck(), progress: Progress | None = None) -> dict:
    """Mean far error (deg) per range and far model, and the paired differences against the oracle with their
    standard error over the seeds."""
    physics = ArrayPhysics.build(array, seed=UNIT_SEED)
    config = SsdeConfig(mode=check.mode)
    per_seed: dict[float, dict[str, list[float]]] = {r: {m: [] for m in MODELS} for r in check.ranges_m}
    answered = {r: 0 for r in check.ranges_m}
    for seed in check.seeds:
        outdoor = _scene("outdoor", seed, check.multipath)
        cal = run_calibration(array, ChannelLevelTce(physics, outdoor), np.random.default_rng([seed, 1]), check.plan)
        # The oracle's meter delivers every direction of the arc, powered or not.
        oracle_meter = ChannelLevelTce(physics, outdoor, MeasurementConfig(drop_unpowered=False))
        scene = _scene(check.scene, seed, check.multipath)
        meter = ChannelLevelTce(physics, scene)
        for r in check.ranges_m:
            at_r = run_calibration(array, oracle_meter, np.random.default_rng([seed, 1]),
                                   replace(check.plan, far_distance_m=float(r)))
            models: dict[str, CimFar] = {
                "design": cal.cim_far.with_wavefront(array, cal.ccc, FAR_DESIGN_DISTANCE_M),
                "stored_at_range": cal.cim_far.with_wavefront(array, cal.ccc, float(r)),
                "oracle": at_r.cim_far.with_wavefront(array, at_r.ccc, float(r)),
            }
            rng = np.random.default_rng([seed, 8, int(round(100 * r))])
            theta = np.deg2rad(rng.uniform(-check.theta_max_deg, check.theta_max_deg, check.points))
            snaps = meter.snapshots(far_position_m(theta, float(r)), check.packets, rng)
            ok = np.array([s.valid for s in snaps])
            answered[r] += int(np.count_nonzero(ok))
            for name, far in models.items():
                ssde = Ssde(array, cal.ccc if name != "oracle" else at_r.ccc, far, config)
                est = np.array([ssde.estimate(s).theta_rad for s, good in zip(snaps, ok, strict=True) if good])
                per_seed[r][name].append(float(np.mean(np.abs(np.rad2deg(est - theta[ok])))))
        if progress:
            progress(f"seed {seed}: " + ", ".join(f"{r:g} m " + "/".join(f"{per_seed[r][m][-1]:.3f}" for m in MODELS)
                                                  for r in check.ranges_m) + " deg (" + "/".join(MODELS) + ")")
    rows = []
    for r in check.ranges_m:
        row: dict = {"range_m": float(r), "answered": answered[r]}
        for m in MODELS:
            row[f"{m}_mean_error_deg"] = float(np.mean(per_seed[r][m]))
        for m in ("design", "stored_at_range"):
            d = np.array(per_seed[r][m]) - np.array(per_seed[r]["oracle"])
            row[f"{m}_minus_oracle_deg"] = float(np.mean(d))
            row[f"{m}_minus_oracle_stderr_deg"] = float(np.std(d, ddof=1) / np.sqrt(d.size)) if d.size > 1 else None
        rows.append(row)
    return {"scene": check.scene, "multipath": check.multipath, "seeds": list(check.seeds),
            "points_per_range_and_seed": check.points, "packets": check.packets, "mode": check.mode,
            "calibration_distance_m": check.plan.far_distance_m, "design_distance_m": FAR_DESIGN_DISTANCE_M,
            "ranges": rows}


def _scene(name: str, seed: int, multipath: bool) -> Scene:
    scene = make_scene(name, seed=seed)
    return scene if multipath else scene.without_multipath()

"""PEC's book-shelf set-up on the emulator, and the localizers' errors against its ground truth.

Set-up (PEC Sec. IV-B): 20 books with tags on a shelf 0.5 m from a 1 m straight path, the robot at 0.5 m/s,
20-30 reads per tag, odometry drift up to 0.1 m, in the emulated room. Errors are lateral (along the path)
and radial (across it), as in the paper. Only this module and the emulator see the truth.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from polo.sar.aoa import PhaseResponse, fit_response
from polo.sar.aperture import Zone, build_aperture
from polo.sar.hologram import locate_hologram
from polo.sar.pec import PecConfig, locate_pass, locate_pec
from polo.sdr.emulator.phase_reader import (
    AOA_CALIBRATION_TAG_M,
    Drive,
    Odometry,
    PhaseReaderConfig,
    PhaseRun,
    aoa_calibration_pass,
    simulate_pass,
)
from polo.sdr.emulator.scene import make_scene

SHELF_DISTANCE_M = 0.5
BOOKS = 20
ZONE_RADIAL_M = (0.1, 1.2)


def measure_aoa_response(seed: int, config: PhaseReaderConfig = PhaseReaderConfig()) -> PhaseResponse:
    """PEC's p(theta) measurement (Sec. III-B) run on the emulator's open-ground scene."""
    run = aoa_calibration_pass(config, np.random.default_rng([seed, 13]), make_scene("outdoor", seed=seed))
    r = run.reports
    return fit_response(r.positions_m, r.phase_rad, float(r.channel_hz[0]), np.array(AOA_CALIBRATION_TAG_M))


def shelf_run(seed: int, *, scene: str = "room", books: int = BOOKS, drift_m: float = 0.1,
              odometry: Odometry | None = None, config: PhaseReaderConfig = PhaseReaderConfig()) -> PhaseRun:
    """One pass along the shelf: books spread over the path's middle 0.8 m, 0.5 m from it."""
    rng = np.random.default_rng([seed, 1301])
    x = np.linspace(-0.4, 0.4, books) + rng.uniform(-0.01, 0.01, books)
    tags = {f"B00C{seed:04X}{i:04X}": np.array([xi, SHELF_DISTANCE_M]) for i, xi in enumerate(x)}
    return simulate_pass(make_scene(scene, seed=seed), tags, Drive(start_m=(-0.5, 0.0)),
                         odometry if odometry is not None else Odometry(drift_m=drift_m),
                         config, rng)


@dataclass(frozen=True)
class PecEvaluation:
    """Per-tag absolute errors (lateral, radial) (n, 2) in m for each method, and the report."""

    errors_m: dict[str, np.ndarray]
    report: dict


def evaluate_pec(seed: int, seeds: int, *, response: PhaseResponse | None = None,
                 progress: Callable[[str], None] | None = None) -> PecEvaluation:
    """PEC, PEC without compensation and the hologram on the same runs of seeds seed .. seed + seeds - 1."""
    response = measure_aoa_response(seed) if response is None else response
    methods: dict[str, Callable] = {
        "pec": lambda aps, zones: locate_pass(aps, zones, response, PecConfig()).fixes,
        "nocomp": lambda aps, zones: locate_pass(aps, zones, response, PecConfig(compensate=False)).fixes,
        "hologram": lambda aps, zones: [locate_hologram(ap, zone) for ap, zone in zip(aps, zones, strict=True)],
    }
    errors: dict[str, list] = {m: [] for m in methods}
    for s in range(seed, seed + seeds):
        run = shelf_run(s)
        apertures = [build_aperture(run.reports, epc) for epc in run.tags_m]
        zones = [Zone.around(ap, radial_m=ZONE_RADIAL_M) for ap in apertures]
        truth = np.array(list(run.tags_m.values()))
        for name, locate in methods.items():
            positions = np.array([fix.position_m for fix in locate(apertures, zones)])
            errors[name].extend(np.abs(positions - truth))
        if progress is not None:
            progress(f"pec: seed {s} done ({s - seed + 1}/{seeds})")
    arrays = {m: np.array(v) for m, v in errors.items()}
    report = {
        "lateral_mean_error_m": float(arrays["pec"][:, 0].mean()),
        "radial_mean_error_m": float(arrays["pec"][:, 1].mean()),
        "hologram_lateral_mean_error_m": float(arrays["hologram"][:, 0].mean()),
        "hologram_radial_mean_error_m": float(arrays["hologram"][:, 1].mean()),
        "nocomp_lateral_mean_error_m": float(arrays["nocomp"][:, 0].mean()),
        "nocomp_radial_mean_error_m": float(arrays["nocomp"][:, 1].mean()),
        "n": int(arrays["pec"].shape[0]),
        "seeds": seeds,
        "paper_lateral_mean_error_m": 0.05,
        "paper_radial_mean_error_m": 0.14,
    }
    return PecEvaluation(arrays, report)


def bench_pec_fix(repeats: int = 5, seed: int = 0) -> dict:
    """CPU time of one PEC fix (PEC Sec. IV-C1): 20 aperture points, a 100 x 100 grid, 5 iterations.
    ``pec_fix_ms``: the whole fix of a tag (`locate_pass`: the per-channel fix, the channel delay, Algorithm 1);
    ``algorithm1_ms``: Algorithm 1 alone."""
    rng = np.random.default_rng(seed)
    run = simulate_pass(make_scene("outdoor", seed=seed).without_multipath(), {"BE0C": np.array([0.1, 0.5])},
                        Drive(start_m=(-0.5, 0.0)), Odometry(), PhaseReaderConfig(reads_per_s=30.0), rng)
    reports = run.reports.select(np.arange(len(run.reports)) < 20)
    aperture = build_aperture(reports, "BE0C")
    zone = Zone.around(aperture, radial_m=ZONE_RADIAL_M, shape=(100, 100))
    response = PhaseResponse((0.0, 0.0, 1.0), 0.25, 2.9)
    config = PecConfig(iterations=5, tolerance=0.0)
    times: dict[str, list[float]] = {"pec_fix_ms": [], "algorithm1_ms": []}
    for repeat in range(repeats + 1):
        t0 = time.process_time()
        locate_pass([aperture], [zone], response, config)
        t1 = time.process_time()
        locate_pec(aperture, zone, response, config)
        t2 = time.process_time()
        if repeat:   # the first run loads the compiled kernels
            times["pec_fix_ms"].append(1e3 * (t1 - t0))
            times["algorithm1_ms"].append(1e3 * (t2 - t1))
    return {**{k: float(np.median(v)) for k, v in times.items()}, "aperture_points": aperture.size,
            "grid_cells": int(np.prod(zone.shape)), "iterations": config.iterations, "paper_fix_ms": 1500.0}

"""``polo bench localize --json``: median time of one SSDE fix and one NRP fix on the default array."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from polo.cli.common import array_from, emit_report, progress
from polo.cli.main import CommandTree, add_array_option
from polo.evaluation import evaluate_far, prepare
from polo.localize.nrp import Nrp
from polo.localize.ssde import MODES, Ssde, SsdeConfig
from polo.sdr.snapshot import ChannelSnapshot


def register(tree: CommandTree) -> None:
    p = tree.bench.add_parser("localize", help="time of one SSDE and one NRP fix")
    p.add_argument("--repeats", type=int, default=200, help="fixes timed per estimator")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_array_option(p)
    p.set_defaults(handler=run)


def _median_ms(fn: Callable[[ChannelSnapshot], object], items: list[ChannelSnapshot]) -> float:
    times = []
    for item in items:
        t0 = time.perf_counter()
        fn(item)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def run(args: argparse.Namespace) -> int:
    array = array_from(args)
    setup = prepare(array, "room", 0, progress=progress)
    cal = setup.calibration
    # Snapshots are made before timing: only the estimators are measured.
    far = evaluate_far(setup, 20, 0)
    rng = np.random.default_rng(7)
    positions = np.column_stack([rng.uniform(-0.4, 0.4, 20), rng.uniform(0.4, 0.9, 20), np.zeros(20)])
    near_snaps = setup.meter.snapshots(positions, 8, rng)
    far_snaps = setup.meter.snapshots(
        np.column_stack([4 * np.sin(far.truth_rad), 4 * np.cos(far.truth_rad), np.zeros(far.truth_rad.size)]), 8, rng
    )
    reps = max(1, args.repeats // len(far_snaps))
    report: dict = {"array": array.name, "repeats": reps * len(far_snaps)}
    for mode in MODES:
        ssde = Ssde(array, cal.ccc, cal.cim_far, SsdeConfig(mode=mode))
        key = "ssde_ms" if mode == "equivalent" else f"ssde_{mode}_ms"
        report[key] = _median_ms(ssde.estimate, far_snaps * reps)
    nrp = Nrp.from_calibration(array, cal)
    report["nrp_ms"] = _median_ms(nrp.estimate, near_snaps * reps)
    emit_report(report, args.json)
    return 0

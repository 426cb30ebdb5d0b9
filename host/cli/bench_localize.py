"""``polo bench localize --json``: median time of one SSDE fix and one NRP fix on the default array."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from polo.calibration.procedure import far_position_m, near_position_m
from polo.cli.common import array_from, emit_report, positive_int
from polo.cli.main import CommandTree, add_array_option
from polo.evaluation import measure_answering, place_far_objects, place_near_objects, prepare
from polo.localize.nrp import Nrp
from polo.localize.ssde import MODES, Ssde, SsdeConfig
from polo.output import progress
from polo.sdr.snapshot import ChannelSnapshot


def register(tree: CommandTree) -> None:
    p = tree.bench.add_parser("localize", help="time of one SSDE and one NRP fix")
    p.add_argument("--repeats", type=positive_int, default=200, help="fixes timed per estimator")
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
    # Snapshots of answering tags are made before timing: only the estimators are measured.
    rng = np.random.default_rng(7)
    _, far_snaps, _ = measure_answering(setup, lambda n: place_far_objects(setup.scene, rng, n),
                                        lambda p: far_position_m(*p), 20, 8, rng)
    _, near_snaps, _ = measure_answering(setup, lambda n: place_near_objects(setup.scene, rng, n),
                                         lambda p: near_position_m(p[:, 0], p[:, 1]), 20, 8, rng)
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

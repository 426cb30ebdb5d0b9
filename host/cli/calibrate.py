"""``polo calibrate``: the one-time outdoor calibration, here measured on the emulator at channel level."""

from __future__ import annotations

import argparse

import numpy as np

from polo.calibration.fileformat import save_calibration
from polo.calibration.procedure import CalibrationPlan, run_calibration
from polo.cli.common import array_from, check_output_path, positive_int, progress
from polo.cli.main import CommandTree, add_array_option
from polo.evaluation import channel_meter
from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
from polo.sdr.emulator.scene import make_scene


def register(tree: CommandTree) -> None:
    p = tree.top.add_parser("calibrate", help="measure CCC and CIM on the emulated outdoor scene, write a file")
    p.add_argument("--out", required=True, metavar="FILE", help="calibration file to write (.npz)")
    p.add_argument("--packets", type=positive_int, default=CalibrationPlan().packets, help="packets per point")
    p.add_argument("--seed", type=int, default=0, help="seed of the measurement noise")
    add_array_option(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    out = check_output_path(args.out)
    array = array_from(args)
    physics = ArrayPhysics.build(array, seed=UNIT_SEED)
    meter = channel_meter(physics, make_scene("outdoor", seed=args.seed))
    plan = CalibrationPlan(packets=args.packets)
    cal = run_calibration(array, meter, np.random.default_rng(args.seed), plan, progress=progress)
    path = save_calibration(cal, out)
    progress(f"wrote {path} (array {array.name}, near/far threshold {cal.near_far.count_threshold:g} points)")
    return 0

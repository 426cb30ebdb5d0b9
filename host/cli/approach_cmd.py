"""``polo eval approach``: the robot's approach to objects on the emulator (success, time, path, fused bearings)."""

from __future__ import annotations

import argparse

from polo.approach import ApproachConfig, evaluate_approach
from polo.cli.common import (
    add_calibration_option,
    array_from,
    calibration_from,
    emit_report,
    non_negative_int,
    positive_int,
)
from polo.cli.main import CommandTree, add_array_option
from polo.output import progress


def register(tree: CommandTree) -> None:
    parser = tree.eval.add_parser("approach", help="robot approach trials: success within 10 cm, time, path ratio")
    parser.add_argument("--scene", choices=("room", "corridor", "nlos"), default="room", help="emulated scene")
    parser.add_argument("--trials", type=positive_int, default=20, help="number of approach trials")
    parser.add_argument("--seed", type=non_negative_int, default=0,
                        help="seed of object placement, scene, noise and odometry")
    parser.add_argument("--packets", type=positive_int, default=8, help="packets averaged by TCE per fix")
    parser.add_argument("--max-steps", type=positive_int, default=100, help="fixes allowed per trial")
    parser.add_argument("--no-detour", action="store_true",
                        help="no lateral detour when the fused position is long along the bearing (for comparison)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_array_option(parser)
    add_calibration_option(parser)
    parser.set_defaults(handler=run_approach)


def run_approach(args: argparse.Namespace) -> int:
    array = array_from(args)
    report = evaluate_approach(args.scene, args.trials, args.seed, array=array,
                               calibration=calibration_from(args, array), packets=args.packets,
                               max_steps=args.max_steps, config=ApproachConfig(detour=not args.no_detour),
                               progress=progress)
    emit_report(report, args.json, ["n", "scene", "success_rate", "median_time_s", "path_ratio",
                                    "single_shot_far_error_deg", "fused_far_error_deg", "detours_per_trial",
                                    "near_looks_mean"])
    return 0

"""``polo eval isar``: ISAR-SAR (trajectory from reference tags, then SAR of the targets) against SAR on the raw
odometry path, on the paper's emulated straight-line and L-shaped set-ups."""

from __future__ import annotations

import argparse

from polo.cli.common import emit_report, non_negative_int, positive_int, progress
from polo.cli.main import CommandTree


def register(tree: CommandTree) -> None:
    ev = tree.eval.add_parser("isar", help="ISAR-SAR vs SAR on the odometry path (reference tags, 3 m line / L)")
    ev.add_argument("--path", choices=("line", "lshape"), default="line")
    ev.add_argument("--seed", type=non_negative_int, default=0)
    ev.add_argument("--seeds", type=positive_int, default=10)
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(handler=run_eval)


def run_eval(args: argparse.Namespace) -> int:
    from polo.sar.isar_eval import evaluate_isar

    emit_report(evaluate_isar(args.path, args.seed, args.seeds, progress=progress).report, args.json)
    return 0

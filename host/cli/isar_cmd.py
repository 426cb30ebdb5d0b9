"""``polo eval isar`` and ``polo bench isar``: ISAR-SAR (trajectory from reference tags, then SAR of the targets)
and the joint estimator against PEC and SAR on the raw odometry path, on the paper's emulated straight-line and
L-shaped set-ups; the loop's CPU time per run."""

from __future__ import annotations

import argparse

from polo.cli.common import emit_report, non_negative_int, positive_int
from polo.cli.main import CommandTree
from polo.output import progress


def register(tree: CommandTree) -> None:
    ev = tree.eval.add_parser("isar", help="ISAR-SAR and the joint estimator vs PEC and SAR on the odometry path "
                                           "(reference tags, 3 m line / L)")
    ev.add_argument("--path", choices=("line", "lshape"), default="line")
    ev.add_argument("--seed", type=non_negative_int, default=0)
    ev.add_argument("--seeds", type=positive_int, default=10)
    ev.add_argument("--no-pec", action="store_true", help="leave PEC out (it takes most of the time)")
    ev.add_argument("--bearings", action="store_true",
                    help="also run the joint estimator with the bearings of POLO's tag array carried on the "
                         "antenna's support (calibrates the array first; about 15 s of CPU per seed)")
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(handler=run_eval)
    bench = tree.bench.add_parser("isar", help="CPU time of one ISAR-SAR run (straight line, whole loop) and of "
                                               "the joint estimate")
    bench.add_argument("--repeats", type=positive_int, default=3)
    bench.add_argument("--quick", action="store_true",
                       help="a cheap set-up (open ground, a fifth of the reads, no warm-up): checks the command, "
                            "does not time it")
    bench.add_argument("--json", action="store_true")
    bench.set_defaults(handler=run_bench)


def run_eval(args: argparse.Namespace) -> int:
    from polo.sar.isar_eval import evaluate_isar

    emit_report(evaluate_isar(args.path, args.seed, args.seeds, pec=not args.no_pec, bearings=args.bearings,
                              progress=progress).report, args.json)
    return 0


def run_bench(args: argparse.Namespace) -> int:
    from polo.sar.isar_eval import bench_isar

    emit_report(bench_isar(args.repeats, quick=args.quick), args.json)
    return 0

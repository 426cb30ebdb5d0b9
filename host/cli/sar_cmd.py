"""``polo sar simulate | locate | calibrate-aoa``, ``polo eval pec`` and ``polo bench pec``: synthetic-aperture
localization from the reader's own phase reports (PEC, hologram)."""

from __future__ import annotations

import argparse
from pathlib import Path

from polo.cli.common import check_output_path, emit_json, emit_report, non_negative_int, positive_int, progress
from polo.cli.main import CommandTree
from polo.errors import EstimationError, PoloError
from polo.sar.aoa import PhaseResponse, load_response, save_response
from polo.sar.aperture import Zone, build_aperture
from polo.sar.hologram import locate_hologram
from polo.sar.logs import read_log, write_log
from polo.sar.pec import PecConfig, locate_pec

METHODS = ("pec", "pec-nocomp", "hologram")


def register(tree: CommandTree) -> None:
    sar = tree.top.add_parser("sar", help="synthetic-aperture localization from the reader's phase (PEC)")
    sub = sar.add_subparsers(dest="what", metavar="WHAT", required=True)
    locate = sub.add_parser("locate", help="tag positions with uncertainty from a phase log (.csv / .jsonl)")
    locate.add_argument("log", metavar="LOG")
    locate.add_argument("--method", choices=METHODS, default="pec")
    locate.add_argument("--aoa", metavar="FILE", default=None, help="AoA phase response (polo sar calibrate-aoa)")
    locate.add_argument("--side", choices=("left", "right"), default=None,
                        help="side of the path the tags are on, when the log has no antenna heading")
    locate.add_argument("--radial-max-m", type=float, default=1.5, help="search zone depth from the path (m)")
    locate.add_argument("--plot", metavar="DIR", default=None, help="write hologram and PEC maps as PNG here")
    locate.add_argument("--json", action="store_true", help="print one JSON object")
    locate.set_defaults(handler=run_locate)
    simulate = sub.add_parser("simulate", help="an emulated pass along a book shelf, to a phase log")
    simulate.add_argument("--out", metavar="LOG", required=True)
    simulate.add_argument("--seed", type=non_negative_int, default=0)
    simulate.add_argument("--books", type=positive_int, default=20)
    simulate.add_argument("--drift-m", type=float, default=0.1, help="largest accumulated odometry drift (m)")
    simulate.set_defaults(handler=run_simulate)
    aoa = sub.add_parser("calibrate-aoa", help="measure the antenna's AoA phase response p(theta) (emulated)")
    aoa.add_argument("--out", metavar="FILE", required=True)
    aoa.add_argument("--seed", type=non_negative_int, default=0)
    aoa.set_defaults(handler=run_calibrate_aoa)
    ev = tree.eval.add_parser("pec", help="PEC vs PEC w.o. compensation vs hologram on the book-shelf set-up")
    ev.add_argument("--seed", type=non_negative_int, default=0)
    ev.add_argument("--seeds", type=positive_int, default=10)
    ev.add_argument("--plot", metavar="DIR", default=None, help="write the error CDFs as PNG here")
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(handler=run_eval)
    bench = tree.bench.add_parser("pec", help="CPU time of one PEC fix (20 points, 100 x 100 grid, 5 iterations)")
    bench.add_argument("--json", action="store_true")
    bench.set_defaults(handler=run_bench)


def run_locate(args: argparse.Namespace) -> int:
    reports = read_log(args.log)
    response = load_response(args.aoa) if args.aoa else PhaseResponse()
    if args.radial_max_m <= 0.1:
        raise PoloError("--radial-max-m must exceed 0.1 m (the zone starts 0.1 m from the path)")
    fixes, unlocated = [], []
    for epc in reports.epcs():
        try:
            aperture = build_aperture(reports, epc, side=args.side)
        except EstimationError as exc:
            unlocated.append({"epc": epc, "reason": str(exc)})
            continue
        zone = Zone.around(aperture, radial_m=(0.1, args.radial_max_m))
        if args.method == "hologram":
            fix = locate_hologram(aperture, zone)
        else:
            fix = locate_pec(aperture, zone, response, PecConfig(compensate=args.method == "pec"))
        fixes.append(fix)
        if args.plot:
            _plot(Path(args.plot), aperture, zone, fix, response)
    if not fixes:
        raise PoloError(f"{args.log}: no tag could be located ({unlocated[0]['reason']})")
    report = {"method": args.method, "aoa_calibrated": not response.is_identity,
              "tags": [f.to_json() for f in fixes], "unlocated": unlocated}
    if args.json:
        emit_json(report)
    else:
        for f in fixes:
            j = f.to_json()
            flag = "  LOW CONFIDENCE: " + "; ".join(j["reasons"]) if j["low_confidence"] else ""
            print(f"{j['epc']}: x {j['x_m']:+.3f} m (+-{j['sigma_x_m']:.3f}), y {j['y_m']:+.3f} m "
                  f"(+-{j['sigma_y_m']:.3f}), {j['reads']} reads{flag}")
        for u in unlocated:
            print(f"{u['epc']}: not located: {u['reason']}")
    return 0


def _plot(out: Path, aperture, zone, fix, response) -> None:
    from polo.plots import _pyplot, _save
    from polo.sar.hologram import hologram

    out.mkdir(parents=True, exist_ok=True)
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    extent = (zone.lateral_m[0], zone.lateral_m[-1], zone.radial_m[0], zone.radial_m[-1])
    for ax, image, title in ((axes[0], hologram(aperture, zone), "hologram"), (axes[1], fix.image, fix.method)):
        ax.imshow(image, origin="lower", extent=extent, aspect="auto")
        ax.plot(*fix.lateral_radial_m, "w+", markersize=10)
        ax.set_xlabel("lateral (m)")
        ax.set_ylabel("radial (m)")
        ax.set_title(f"{title}, {aperture.epc}")
    _save(fig, out / f"sar_{aperture.epc}.png")


def run_simulate(args: argparse.Namespace) -> int:
    from polo.sar.evaluation import shelf_run

    out = check_output_path(args.out)
    run = shelf_run(args.seed, books=args.books, drift_m=args.drift_m)
    write_log(out, run.reports)
    progress(f"{len(run.reports)} reads of {len(run.tags_m)} tags written to {out}")
    return 0


def run_calibrate_aoa(args: argparse.Namespace) -> int:
    from polo.sar.evaluation import measure_aoa_response

    out = check_output_path(args.out)
    save_response(out, measure_aoa_response(args.seed))
    progress(f"AoA phase response written to {out}")
    return 0


def run_eval(args: argparse.Namespace) -> int:
    from polo.sar.evaluation import evaluate_pec

    result = evaluate_pec(args.seed, args.seeds, progress=progress)
    if args.plot:
        from polo import plots

        out = Path(args.plot)
        out.mkdir(parents=True, exist_ok=True)
        for axis, name in ((0, "lateral"), (1, "radial")):
            plots.error_cdf(out / f"pec_{name}_error_cdf.png",
                            {m: e[:, axis] for m, e in result.errors_m.items()}, f"{name} error (m)",
                            "PEC book shelf, 1 m aperture")
    emit_report(result.report, args.json)
    return 0


def run_bench(args: argparse.Namespace) -> int:
    from polo.sar.evaluation import bench_pec_fix

    emit_report(bench_pec_fix(), args.json)
    return 0

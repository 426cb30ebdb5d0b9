"""``polo sar record | simulate | locate | calibrate-aoa``, ``polo eval pec`` and ``polo bench pec``:
synthetic-aperture localization from the reader's own phase reports (PEC, hologram)."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from polo.cli.common import (
    deferred_interrupt,
    emit_json,
    emit_report,
    non_negative_int,
    plot_folder,
    positive_float,
    positive_int,
)
from polo.cli.main import CommandTree
from polo.errors import EstimationError, PoloError
from polo.output import check_output_path, progress
from polo.sar.aoa import PhaseResponse, load_response, save_response
from polo.sar.aperture import Zone, build_aperture
from polo.sar.hologram import locate_hologram
from polo.sar.logs import PoseLog, log_format, read_log, read_pose_log, write_log
from polo.sar.pec import PecConfig, locate_pass

METHODS = ("pec", "pec-nocomp", "hologram")
CHECKPOINT_S = 1.0       # how often the log on disk catches up with the reads while recording
DRIVE_LEAD_S = 0.3       # the emulated robot starts driving this long after the inventory (> a planning segment)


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
    locate.add_argument("--per-channel", action="store_true",
                        help="PEC: keep each channel apart (eq. 12) instead of joining them through the reader's delay")
    locate.add_argument("--plot", metavar="DIR", type=plot_folder, default=None,
                        help="write hologram and PEC maps as PNG here")
    locate.add_argument("--json", action="store_true", help="print one JSON object")
    locate.set_defaults(handler=run_locate)
    record = sub.add_parser("record", help="a phase log from a live LLRP reader (Impinj phase), with the poses")
    record.add_argument("--reader", metavar="HOST[:PORT]", required=True,
                        help="the reader's address, or 'emulated' (an LLRP reader emulator on a robot, on loopback)")
    record.add_argument("--out", metavar="LOG", required=True, help="phase log to write (.csv or .jsonl)")
    record.add_argument("--duration-s", type=positive_float, default=None,
                        help="how long to record (default: until Ctrl-C; emulated: the robot's pass)")
    pose = record.add_mutually_exclusive_group()
    pose.add_argument("--odometry", metavar="FILE", default=None,
                      help="pose log of the reader antenna (.csv / .jsonl: t_s, x_m, y_m, heading_rad, cov_*_m2)")
    pose.add_argument("--static", metavar="X,Y,HEADING", default=None,
                      help="a fixed antenna pose (m, m, rad; --static=-1,0,0 when X is negative)")
    record.add_argument("--region", default=None, help="regional channel plan to check the reader's table against")
    record.add_argument("--channel", type=positive_int, default=None, help="a fixed channel (1-based)")
    record.add_argument("--mode-id", type=non_negative_int, default=None, help="the reader's RF mode")
    record.add_argument("--power-dbm", type=float, default=None, help="transmit power (dBm)")
    record.add_argument("--timeout-s", type=positive_float, default=5.0, help="how long to wait for the reader")
    record.add_argument("--scene", default="room", help="emulated scene (with --reader emulated)")
    record.add_argument("--seed", type=non_negative_int, default=0, help="emulated set-up (with --reader emulated)")
    record.add_argument("--books", type=positive_int, default=10, help="tagged books on the emulated shelf")
    record.set_defaults(handler=run_record)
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
    ev.add_argument("--plot", metavar="DIR", type=plot_folder, default=None, help="write the error CDFs as PNG here")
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
    apertures, unlocated = [], []
    for epc in reports.epcs():
        try:
            apertures.append(build_aperture(reports, epc, side=args.side))
        except EstimationError as exc:
            unlocated.append({"epc": epc, "reason": str(exc)})
    zones = [Zone.around(ap, radial_m=(0.1, args.radial_max_m)) for ap in apertures]
    channels: dict[str, Any] = {"joined": False, "delay_m": None, "note": "per channel (hologram)"}
    if args.method == "hologram":
        fixes = [locate_hologram(ap, zone) for ap, zone in zip(apertures, zones, strict=True)]
    else:
        result = locate_pass(apertures, zones, response,
                             PecConfig(compensate=args.method == "pec", coherent_channels=not args.per_channel))
        fixes = result.fixes
        channels = {"joined": result.delay_m is not None, "delay_m": result.delay_m, "note": result.note}
    if args.plot:
        for ap, zone, fix in zip(apertures, zones, fixes, strict=True):
            _plot(Path(args.plot), ap, zone, fix)
    if not fixes:
        raise PoloError(f"{args.log}: no tag could be located ({unlocated[0]['reason']})")
    report = {"method": args.method, "aoa_calibrated": not response.is_identity, "channels": channels,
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
        print(channels["note"])
    return 0


def _plot(out: Path, aperture, zone, fix) -> None:
    from polo.plots import pyplot, save_figure
    from polo.sar.hologram import hologram

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    extent = (zone.lateral_m[0], zone.lateral_m[-1], zone.radial_m[0], zone.radial_m[-1])
    for ax, image, title in ((axes[0], hologram(aperture, zone), "hologram"), (axes[1], fix.image, fix.method)):
        ax.imshow(image, origin="lower", extent=extent, aspect="auto")
        ax.plot(*fix.lateral_radial_m, "w+", markersize=10)
        ax.set_xlabel("lateral (m)")
        ax.set_ylabel("radial (m)")
        ax.set_title(f"{title}, {aperture.epc}")
    save_figure(fig, out / f"sar_{aperture.epc}.png")


def _static_pose(text: str) -> PoseLog:
    try:
        x, y, heading = (float(v) for v in text.split(","))
    except ValueError:
        raise PoloError(f"--static {text!r}: give X,Y,HEADING in m, m, rad, e.g. 0,0,1.5708") from None
    return PoseLog.static(x, y, heading)


def run_record(args: argparse.Namespace) -> int:
    from polo.reader.llrp import parse_host
    from polo.reader.reports import stream_tag_reports
    from polo.sar.sllurp_reports import PhaseRecorder

    out = check_output_path(args.out)
    log_format(out)
    emulated = args.reader == "emulated"
    if emulated and args.odometry:
        raise PoloError("--reader emulated: the emulated robot makes its own odometry; leave out --odometry")
    poses = _static_pose(args.static) if args.static else read_pose_log(args.odometry) if args.odometry else None
    if not emulated and poses is None:
        raise PoloError("give the antenna's poses: --odometry FILE (a pose log) or --static X,Y,HEADING")
    emulator, shelf = _emulator(args, poses) if emulated else (None, None)
    host, port = ("127.0.0.1", emulator.port) if emulator is not None else parse_host(args.reader)
    try:
        stream = stream_tag_reports(host, port=port, region=args.region, fixed_channel=args.channel,
                                    mode_id=args.mode_id, power_dbm=args.power_dbm, timeout_s=args.timeout_s,
                                    health=progress)
        duration_s = args.duration_s
        if poses is None:
            poses, drive_s = _drive(args, emulator, shelf)
            duration_s = duration_s or drive_s
        recorder = PhaseRecorder(stream.channels_hz, poses)
        try:
            with deferred_interrupt() as interrupted:
                _record(stream, recorder, out, duration_s, interrupted.is_set)
        finally:
            recorder.add([r for batch in stream.close() for r in batch])
            _finish(recorder, out, args.odometry)
    finally:
        if emulator is not None:
            emulator.close()
    return 1 if stream.dropped else 0


def _record(stream: Any, recorder: Any, out: Path, duration_s: float | None, stop: Callable[[], bool]) -> None:
    """Reads into the recorder until ``duration_s`` or ``stop()``; the whole log rewritten atomically at each
    checkpoint, at most a tenth of the time spent writing (a long log takes longer to write)."""
    checkpoint = time.monotonic() + CHECKPOINT_S
    for batch in stream.batches(duration_s, stop):
        recorder.add(batch)
        if time.monotonic() >= checkpoint:
            started = time.monotonic()
            recorder.flush()
            reports = recorder.reports()
            if reports is not None:
                write_log(out, reports)
            checkpoint = time.monotonic() + max(CHECKPOINT_S, 10.0 * (time.monotonic() - started))


def _finish(recorder: Any, out: Path, odometry: str | None) -> None:
    """The last reads into the log; the ones no pose covers are one line (or, if that is all of them, the
    error: the clocks disagree)."""
    if odometry is not None and recorder.uncovered_s.size:
        recorder.poses = read_pose_log(odometry)   # the robot may have logged on while the reader read
    recorder.flush()
    reports = recorder.reports()
    left = recorder.uncovered_s
    lo, hi = recorder.poses.span_s
    if reports is None:
        if left.size:
            raise PoloError(f"none of the {left.size} reads ({left.min():.3f}-{left.max():.3f} s) lies within the "
                            f"odometry's {lo:.3f}-{hi:.3f} s: put the robot's and the reader's clocks on one time "
                            "base (UTC seconds); nothing written")
        raise PoloError("the reader reported no tag reads; check the antenna and the tags; nothing written")
    write_log(out, reports)
    if left.size:
        progress(f"{left.size} reads outside the odometry's {lo:.3f}-{hi:.3f} s left out (no pose for them)")
    progress(f"{len(reports)} reads of {len(reports.epcs())} tags written to {out}")


def _emulator(args: argparse.Namespace, poses: PoseLog | None) -> tuple[Any, Any]:
    """The LLRP reader emulator over ``--scene`` with the shelf of ``--seed`` (and the shelf); its antenna
    parked at the pass's start (or at ``--static``'s pose)."""
    import numpy as np

    from polo.sdr.emulator.llrp_reader import AntennaPath, LlrpReaderEmulator, ShelfPass

    shelf = ShelfPass.build(args.seed, books=args.books)
    antenna = shelf.parked
    if poses is not None:
        (x, y), heading = poses.positions_m[0], float(poses.heading_rad[0])
        antenna = AntennaPath(np.zeros(1), np.array([[x, y, 0.0]]), (np.cos(heading), np.sin(heading), 0.0))
    return LlrpReaderEmulator.standalone(args.scene, shelf.tags, seed=args.seed, antenna=antenna), shelf


def _drive(args: argparse.Namespace, emulator: Any, shelf: Any) -> tuple[PoseLog, float]:
    """Start the emulated robot's pass: its odometry on the reader's UTC time base, and the time to its end."""
    import numpy as np

    now = emulator.clock_s()
    path, odometry = shelf.run(now + DRIVE_LEAD_S, np.random.default_rng([args.seed, 29]))
    emulator.carry(path)
    odometry["t_s"] = emulator.utc_s(odometry["t_s"])
    return PoseLog.from_columns(odometry, where="the emulated robot's odometry"), float(path.times_s[-1]) - now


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

"""``polo calibrate``: the one-time outdoor calibration (POLO III-C, III-D2) as a journaled procedure.

``polo calibrate --out FILE`` runs every step and writes the file; ``polo calibrate STEP`` runs one step
(``plan``, ``ccc``, ``far``, ``near``, ``nearfar``, ``finish``) on the journal ``FILE.journal.jsonl``;
``--resume`` continues an interrupted run. Measurements come from the emulator's outdoor scene through the
signal chain (``--emulated``) or at channel level (``--channel-level``, the default when no other source is
named, fast enough for tests and the demo), or from the live session (``--live``); the tag is moved by the
emulator, a person (``--operator``) or a ``--positioner CMD`` hook.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from polo.array import ArrayDefinition
from polo.calibration.fileformat import load_calibration, save_calibration, write_atomically
from polo.calibration.journal import Identity, Journal, JournalContents, read_journal
from polo.calibration.meter import Meter, SnapshotMeterAdapter
from polo.calibration.model import SwitchConfiguration, protocol_hash_text
from polo.calibration.plan import STEPS, CalibrationPlan, make_plan, plan_csv
from polo.calibration.positioner import AutomaticPositioner, CommandPositioner, OperatorPositioner, Positioner
from polo.calibration.procedure import STEP_NAMES, Session, build_calibration, journal_path_for
from polo.cli.common import (
    array_from,
    check_output_path,
    emit_report,
    non_negative_int,
    positive_float,
    positive_int,
    progress,
)
from polo.cli.main import CommandTree, add_array_option
from polo.cli.usrp_args import add_usrp_arguments
from polo.errors import CalibrationError, DeviceError, PoloError
from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
from polo.sdr.emulator.scene import make_scene

ACTIONS = ("plan", *STEPS, "finish")


def _options(p: argparse.ArgumentParser, suppress: bool) -> None:
    """Options of the guided flow and of every step; a step's parser leaves the flow's values alone."""

    def d(value: object) -> object:
        return argparse.SUPPRESS if suppress else value

    p.add_argument("--out", metavar="FILE", default=d(None), help="calibration file to write (.npz)")
    p.add_argument("--journal", metavar="FILE", default=d(None), help="journal (default: FILE.journal.jsonl)")
    p.add_argument("--resume", action="store_true", default=d(False), help="continue the journal where it stopped")
    p.add_argument("--packets", type=positive_int, default=d(CalibrationPlan().packets), help="packets per point")
    p.add_argument("--training-packets", type=positive_int, default=d(CalibrationPlan().near_far_training_packets),
                   help="packets per near/far training placement")
    p.add_argument("--seed", type=non_negative_int, default=d(0),
                   help="seed of the emulated scene and measurement noise")
    p.add_argument("--channel-mhz", type=positive_float, default=d(None),
                   help="the reader channel the calibration is for (default: the array definition's frequency)")
    p.add_argument("--emulated", action="store_true", default=d(False),
                   help="measure on the emulated outdoor scene through the signal chain (board, IQ, receiver)")
    p.add_argument("--channel-level", action="store_true", default=d(False),
                   help="measure on the emulator's channel-level model (fast; the default without --live)")
    p.add_argument("--live", action="store_true", default=d(False), help="measure with the live board and radio")
    p.add_argument("--operator", action="store_true", default=d(False), help="prompt a person for each placement")
    p.add_argument("--positioner", metavar="CMD", default=d(None),
                   help="command that moves the tag (args: STEP INDEX X_M Y_M Z_M; POLO_* environment)")
    p.add_argument("--positioner-timeout-s", type=positive_float, default=d(120.0), help="time limit of one move")
    p.add_argument("--plan-only", metavar="CSV", default=d(None), help="write the plan as CSV and stop")
    p.add_argument("--port", default=d(None), help="--live: the board's serial port (e.g. /dev/ttyACM0)")
    p.add_argument("--epc", nargs="+", default=d(None), help="--live: the calibration tag's EPC (hex)")
    add_array_option(p) if not suppress else p.add_argument("--array", metavar="FILE", default=argparse.SUPPRESS)


def register(tree: CommandTree) -> None:
    p = tree.top.add_parser("calibrate", help="the one-time CCC + CIM calibration, journaled and resumable")
    _options(p, suppress=False)
    # --live's radio, given before the step (polo calibrate --live --port ... --args addr=... far).
    add_usrp_arguments(p)
    steps = p.add_subparsers(dest="action", metavar="STEP")
    helps = {"plan": "print the plan (with --plan-only CSV: write it)", "finish": "build, check and write the file",
             **{s: f"measure the {STEP_NAMES[s]} into the journal" for s in STEPS}}
    for action in ACTIONS:
        sp = steps.add_parser(action, help=helps[action])
        _options(sp, suppress=True)
    check = steps.add_parser("check", help="re-measure a few positions (emulated) against a calibration file")
    check.add_argument("file", metavar="FILE")
    check.add_argument("--points", type=positive_int, default=5, help="far directions and near points to measure")
    check.add_argument("--seed", type=non_negative_int, default=argparse.SUPPRESS)
    check.add_argument("--signal", action="store_true", help="measure through the signal chain")
    check.add_argument("--json", action="store_true", help="print one JSON object")
    check.add_argument("--array", metavar="FILE", default=argparse.SUPPRESS)
    plot = steps.add_parser("plot", help="draw a calibration file's coupling (Fig. 10) and d_v (Fig. 20)")
    plot.add_argument("file", metavar="FILE")
    plot.add_argument("--out", metavar="DIR", required=True, dest="plot_dir", help="folder for the PNG files")
    plot.add_argument("--array", metavar="FILE", default=argparse.SUPPRESS)
    p.set_defaults(handler=run, action=None)


def _plan(args: argparse.Namespace) -> CalibrationPlan:
    if args.seed < 0:
        raise CalibrationError(f"--seed must be 0 or more, got {args.seed}")
    frequency_hz = None if args.channel_mhz is None else args.channel_mhz * 1e6
    return CalibrationPlan(packets=args.packets, near_far_training_packets=args.training_packets,
                           frequency_hz=frequency_hz)


def _emulated_meter(array: ArrayDefinition, args: argparse.Namespace, signal: bool) -> Meter:
    from polo.evaluation import channel_meter, signal_meter

    physics = ArrayPhysics.build(array, seed=UNIT_SEED)
    factory = signal_meter if signal else channel_meter
    return SnapshotMeterAdapter(factory(physics, make_scene("outdoor", seed=args.seed)))


def _source(array: ArrayDefinition, args: argparse.Namespace) -> tuple[Meter, Positioner, Identity]:
    plan = _plan(args)
    if args.live:
        if args.emulated or args.channel_level:
            raise CalibrationError("choose one of --live, --emulated and --channel-level")
        try:
            from polo.session import calibration_meter
        except ImportError:
            raise DeviceError("the live session (board, USRP, reader) is not available in this installation; "
                              "calibrate with --emulated, or install the `polo run` session") from None
        meter, switch, protocol = calibration_meter(array, args)
        identity = Identity.make(array, plan, seed=args.seed, method="live", scene="live", switch=switch,
                                 protocol_definition_hash=protocol)
        positioner: Positioner = (CommandPositioner(args.positioner, args.positioner_timeout_s) if args.positioner
                                  else OperatorPositioner())
        return meter, positioner, identity
    signal = args.emulated and not args.channel_level
    method = "emulated signal chain" if signal else "channel-level emulator"
    identity = Identity.make(array, plan, seed=args.seed, method=method, scene="outdoor",
                             switch=SwitchConfiguration.default(array.count),
                             protocol_definition_hash=protocol_hash_text())
    if args.positioner:
        positioner = CommandPositioner(args.positioner, args.positioner_timeout_s)
    elif args.operator:
        positioner = OperatorPositioner()
    else:
        positioner = AutomaticPositioner()
    return _emulated_meter(array, args, signal), positioner, identity


def _paths(args: argparse.Namespace) -> tuple[Path | None, Path]:
    out = check_output_path(args.out) if args.out else None
    if args.journal:
        return out, Path(args.journal)
    if out is None:
        raise CalibrationError("give --out FILE (the calibration file; its journal is FILE.journal.jsonl) or "
                               "--journal FILE")
    return out, journal_path_for(out)


def _open_journal(path: Path, identity: Identity, resume: bool, action: str | None) -> tuple[Journal,
                                                                                         JournalContents | None]:
    """The journal to measure into: the guided flow starts one unless told to ``--resume``; a step continues
    the journal there is, and only the CCC step may start one."""
    placements = make_plan(identity.plan)
    if path.exists() and (resume or action is not None):
        journal, contents = Journal.resume(path, identity, placements)
        if contents.torn_line is not None:
            progress(f"journal {path}: line {contents.torn_line} was cut short by the interruption and is ignored")
        progress(f"journal {path}: {len(contents.records)} of {len(placements)} placements already measured")
        return journal, contents
    if resume:
        raise CalibrationError(f"journal {path} not found; start the calibration without --resume")
    if action not in (None, "ccc"):
        raise CalibrationError(f"no journal {path} yet; measure the CCC reference first (`polo calibrate ccc`)")
    return Journal.create(path, identity), None


def run(args: argparse.Namespace) -> int:
    if args.action == "check":
        return _run_check(args)
    if args.action == "plot":
        return _run_plot(args)
    array = array_from(args)
    plan = _plan(args)
    placements = make_plan(plan)
    if args.plan_only or args.action == "plan":
        counts = {s: sum(p.step == s for p in placements) for s in STEPS}
        progress("plan: " + ", ".join(f"{counts[s]} {STEP_NAMES[s]}" for s in STEPS) + f" ({len(placements)} "
                 "placements)")
        if args.plan_only:
            path = write_atomically(check_output_path(args.plan_only), plan_csv(placements).encode())
            progress(f"wrote the plan to {path}")
        return 0
    out, journal_path = _paths(args)
    if args.action == "finish":
        return _finish(array, out, journal_path, None)
    meter, positioner, identity = _source(array, args)
    if not (args.live or args.emulated or args.channel_level):
        progress("measuring on the emulator at channel level (--emulated: through the signal chain; --live: "
                 "the board and radio)")
    steps = STEPS if args.action is None else (args.action,)
    journal, contents = _open_journal(journal_path, identity, args.resume, args.action)
    bar_mode = "lines" if isinstance(positioner, OperatorPositioner) else None
    session = Session(array, identity, meter, positioner, progress=progress, bar_stream=sys.stderr,
                      bar_mode=bar_mode)
    try:
        session.measure(journal, dict(contents.records) if contents else {}, steps)
    except KeyboardInterrupt:
        progress(f"stopped; every accepted placement is in {journal_path}: continue with --resume")
        raise
    except PoloError as exc:
        # The same kind of error, saying where the measurements are (a lost device, a failed placement).
        raise type(exc)(f"{exc} [journal: {journal_path}]") from None
    finally:
        close = getattr(meter, "close", None)
        if callable(close):
            close()  # a live session: the board's sequencer stopped, the radio closed
    if args.action is None:
        return _finish(array, out, journal_path, identity)
    return 0


def _finish(array: ArrayDefinition, out: Path | None, journal_path: Path, identity: Identity | None) -> int:
    if out is None:
        raise CalibrationError("give --out FILE for the calibration file")
    contents = read_journal(journal_path)
    if identity is not None and (why := identity.mismatch(contents.identity)) is not None:
        raise CalibrationError(f"journal {journal_path} was made with {why}")
    if contents.identity.array_sha256 != array.sha256:
        raise CalibrationError(f"journal {journal_path} belongs to array '{contents.identity.array_name}', not "
                               f"'{array.name}'; pass its --array")
    # Validated before it replaces an older file: build_calibration raises on any failed check.
    cal = build_calibration(array, contents.identity, contents.records)
    path = save_calibration(cal, out)
    load_calibration(path, array)
    if not contents.finished:
        Journal(journal_path).finish(path)
    statuses = [r.status for r in contents.records.values()]
    retried = sum(r.attempts > 1 for r in contents.records.values())
    snr = [r.quality["min_snr_db"] for r in contents.records.values()
           if r.step != "nearfar" and r.quality.get("min_snr_db") is not None]
    progress(f"summary: {len(statuses)} placements, {retried} measured again, "
             f"{statuses.count('silent')} training placements unanswered, worst element SNR {min(snr):.1f} dB, "
             f"near/far rule {cal.near_far.count_threshold:g} points above Gamma {cal.near_far.gamma_level:g} "
             f"({cal.near_far.training_accuracy:.0%} of the training placements right)")
    progress(f"wrote {path} (array {array.name}, {cal.metadata.method})")
    return 0


def _run_check(args: argparse.Namespace) -> int:
    from polo.calibration.checks import residuals

    array = array_from(args)
    cal = load_calibration(args.file, array)
    seed = getattr(args, "seed", 0)
    meter = _emulated_meter(array, argparse.Namespace(seed=seed), args.signal)
    report = residuals(array, cal, meter, args.points, np.random.default_rng([seed, 7]))
    emit_report({"file": str(args.file), "signal_chain": bool(args.signal), **report}, args.json)
    return 0


def _run_plot(args: argparse.Namespace) -> int:
    from polo.calibration.plots import coupling_figures

    array = array_from(args)
    cal = load_calibration(args.file, array)
    out = Path(args.plot_dir)
    out.mkdir(parents=True, exist_ok=True)
    for path in coupling_figures(array, cal, out):
        progress(f"wrote {path}")
    return 0

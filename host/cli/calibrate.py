"""``polo calibrate``: the one-time outdoor calibration (POLO III-C, III-D2) as a journaled procedure.

``polo calibrate --out FILE`` runs every step and writes the file; ``polo calibrate STEP`` runs one step
(``plan``, ``ccc``, ``far``, ``near``, ``nearfar``, ``finish``) on the journal ``FILE.journal.jsonl``;
``--resume`` continues an interrupted run; ``--channels fcc`` (a plan of ``hw/regions.toml``) or a list of MHz
measures the CCC reference and the far arc on every channel a hopping reader visits (each source holds the
reader on a channel: the emulators solve their physics at its carrier, the live session waits for the tag's
snapshots on it, up to a hop cycle of the reader). Measurements come from
the emulator's outdoor scene through the signal chain (``--emulated``) or at channel level (``--channel-level``,
the default when no other source is named, fast enough for tests and the demo), or from the live session
(``--live``); the tag is moved by the emulator, a person (``--operator``) or a ``--positioner CMD`` hook.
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
from polo.calibration.plan import STEPS, CalibrationPlan, make_plan, plan_csv, resolve_channels
from polo.calibration.positioner import AutomaticPositioner, CommandPositioner, OperatorPositioner, Positioner
from polo.calibration.procedure import STEP_NAMES, Session, build_calibration, journal_path_for
from polo.cli.common import array_from, emit_report, non_negative_int, positive_float, positive_int
from polo.cli.main import CommandTree, add_array_option
from polo.cli.usrp_args import add_usrp_arguments
from polo.errors import CalibrationError, DeviceError, PoloError
from polo.output import check_output_path, progress
from polo.sdr.emulator.measure import ChannelLevelTce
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
                   help="the reader channel the calibration is for (default: the array definition's frequency); "
                        "with --channels, the one the near grid is measured on")
    p.add_argument("--channels", metavar="PLAN|LIST", default=d(None),
                   help="measure the CCC reference and the far arc on every channel of a hopping reader: a plan of "
                        "hw/regions.toml (fcc, china, etsi) or MHz separated by commas")
    p.add_argument("--near-channels", action="store_true", default=d(False),
                   help="with --channels, measure the near grid on every channel too (else on --channel-mhz only)")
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
    ranges = steps.add_parser("range-check", help="far error at fixed ranges: the 3 m model against an oracle "
                                                  "measured at each range (emulated)")
    ranges.add_argument("--ranges-m", type=_floats, default=(2.0, 4.0, 6.0), help="ranges, m, separated by commas")
    hops = steps.add_parser("hop-check", help="far error on a hopping reader's snapshots: a file per channel "
                                              "against a file of one channel (emulated)")
    hops.add_argument("--hop", metavar="PLAN", default="fcc", help="channel plan of hw/regions.toml")
    hops.add_argument("--scene", default="room", help="emulated scene of the objects")
    for sp in (ranges, hops):
        sp.add_argument("--seed", type=non_negative_int, default=argparse.SUPPRESS, help="first seed (default 0)")
        sp.add_argument("--seeds", type=positive_int, default=5, help="seeds --seed, --seed + 1, ...")
        sp.add_argument("--points", type=positive_int, default=40, help="objects per seed (and range)")
        sp.add_argument("--packets", type=positive_int, default=8, help="packets per snapshot")
        sp.add_argument("--json", action="store_true", help="print one JSON object")
        sp.add_argument("--array", metavar="FILE", default=argparse.SUPPRESS)
    ranges.add_argument("--free-space", action="store_true", help="calibrate and place the objects in free space")
    p.set_defaults(handler=run, action=None)


def _floats(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a list of numbers separated by commas") from None
    if not values or not all(np.isfinite(v) and v > 0.5 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: every range must be a number of metres beyond 0.5")
    return values


def _plan(args: argparse.Namespace, array: ArrayDefinition) -> CalibrationPlan:
    if args.seed < 0:
        raise CalibrationError(f"--seed must be 0 or more, got {args.seed}")
    frequency_hz = None if args.channel_mhz is None else args.channel_mhz * 1e6
    channels: tuple[float, ...] = ()
    if getattr(args, "channels", None):
        channels, frequency_hz = resolve_channels(args.channels, args.channel_mhz, array)
    elif getattr(args, "near_channels", False):
        raise CalibrationError("--near-channels needs --channels (the channels to measure the near grid on)")
    return CalibrationPlan(packets=args.packets, near_far_training_packets=args.training_packets,
                           frequency_hz=frequency_hz, channels_hz=channels,
                           near_on_channels=bool(getattr(args, "near_channels", False)))


def _emulated_meter(array: ArrayDefinition, args: argparse.Namespace, signal: bool,
                    channel_hz: float | None = None) -> Meter:
    """The emulated outdoor scene's meter, with the reader on ``channel_hz`` (None: the array's frequency; the
    channels of a several-channel plan are set per placement)."""
    from polo.sdr.emulator.signal_chain import SignalChainTce

    physics = ArrayPhysics.build(array, seed=UNIT_SEED)
    scene = make_scene("outdoor", seed=args.seed)
    held = None if channel_hz == array.frequency_hz else channel_hz
    if signal:
        return SnapshotMeterAdapter(SignalChainTce(physics, scene, channel_hz=held))
    return SnapshotMeterAdapter(ChannelLevelTce(physics, scene, channel_hz=held))


def _source(array: ArrayDefinition, args: argparse.Namespace) -> tuple[Meter, Positioner, Identity]:
    plan = _plan(args, array)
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
    single = None if plan.channels_hz else plan.frequency_hz
    return _emulated_meter(array, args, signal, single), positioner, identity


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
    if args.action in ("range-check", "hop-check"):
        return _run_comparison(args)
    array = array_from(args)
    plan = _plan(args, array)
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
    channels = f", {len(cal.channels)} channels" if cal.channels else ""
    progress(f"wrote {path} (array {array.name}, {cal.metadata.method}{channels})")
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


def _run_comparison(args: argparse.Namespace) -> int:
    """``range-check`` (is the far model geometry-free?) and ``hop-check`` (what a model per channel buys)."""
    array = array_from(args)
    first = getattr(args, "seed", 0)
    seeds = tuple(range(first, first + args.seeds))
    if args.action == "range-check":
        from polo.calibration.range_check import RangeCheck, range_check

        check = RangeCheck(ranges_m=args.ranges_m, seeds=seeds, points=args.points, packets=args.packets,
                           multipath=not args.free_space)
        report = range_check(array, check, progress=progress)
    else:
        from polo.calibration.hop_check import HopCheck, hop_check
        from polo.sdr.gen2.regions import channel_plan

        channel_plan(args.hop)  # a one-line error naming the known plans
        report = hop_check(array, HopCheck(hop=args.hop, scene=args.scene, seeds=seeds, points=args.points,
                                           packets=args.packets), progress=progress)
    emit_report(report, args.json)
    return 0

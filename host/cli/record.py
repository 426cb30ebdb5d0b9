"""``polo record --out FILE`` (SigMF from the emulator or a USRP) and ``polo replay FILE`` (snapshots, fixes).

A recording is self-describing (`polo.recording`): the array definition's hash and name, the board's switch
configuration and the reply format, so ``polo replay`` rebuilds the same receiver. A recording made by
`polo run --record` also holds the run's own receiver settings, and ``polo replay --calibration`` then writes
the very JSON Lines fixes the live run wrote. A recording whose length, datatype or rate its content contradicts
is refused in one line (`polo.sdr.sources.sigmf_io`); one whose bits are damaged (its SHA-512) is reported in
``problems`` and still processed.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import Any

import numpy as np

from polo.array import ArrayDefinition
from polo.cli.common import (
    array_from,
    duration_s,
    emit_json,
    finite_float,
    non_negative_int,
    positive_float,
    positive_int,
)
from polo.cli.main import CommandTree, add_array_option
from polo.cli.usrp_args import add_usrp_arguments, usrp_config_from
from polo.errors import DeviceError, PoloError
from polo.link.config import SlotConfig
from polo.output import check_output_path, progress
from polo.recording import receiver_config_from, recording_metadata
from polo.ros2.sink import add_ros2_options, ros2_options_from
from polo.sdr.receiver import Receiver
from polo.sdr.snapshot import ChannelSnapshot

# Reads that time out in a row before a recording is abandoned (each waits the source's own timeout).
MAX_CONSECUTIVE_TIMEOUTS = 20
# The emulator renders a recording in memory (about 40 bytes per sample at its peak): longer runs go through
# the streaming live session (`polo run --emulated --record`).
MAX_EMULATED_RECORDING_S = 30.0


def register(tree: CommandTree) -> None:
    rec = tree.top.add_parser("record", help="record IQ to SigMF (emulator or USRP) with the receiver's metadata")
    rec.add_argument("--out", required=True, metavar="FILE", help="recording path (.sigmf-meta/.sigmf-data)")
    rec.add_argument("--source", choices=("emulator", "usrp"), default="emulator")
    rec.add_argument("--duration-s", type=duration_s, default=0.2, help="seconds to record")
    rec.add_argument("--scene", default="room", help="emulator: scene name")
    rec.add_argument("--seed", type=non_negative_int, default=0,
                     help="emulator: seed of scene, tag placement and noise")
    rec.add_argument("--range-m", type=positive_float, default=3.0, help="emulator: object tag distance")
    rec.add_argument("--theta-deg", type=finite_float, default=20.0, help="emulator: object tag direction")
    rec.add_argument("--no-marker", action="store_true", help="the board runs without its frame-marker slot")
    add_usrp_arguments(rec)
    add_array_option(rec)
    rec.set_defaults(handler=run_record)
    rep = tree.top.add_parser("replay", help="snapshots, or with --calibration the fixes, of a recording "
                              "(FILE.mcap: the fixes of a ROS 2 bag)")
    rep.add_argument("recording", metavar="FILE")
    rep.add_argument("--packets", type=positive_int, default=None,
                     help="EPC replies per snapshot (default: the recorded run's, else 8)")
    rep.add_argument("--epc", nargs="+", default=None, help="keep only these tags (hex; default: the run's)")
    rep.add_argument("--calibration", metavar="FILE", default=None,
                     help="calibration file: write the fixes as JSON Lines, as `polo run` does")
    rep.add_argument("--json", action="store_true", help="print one JSON object (snapshots, fixes, status)")
    add_array_option(rep)
    add_ros2_options(rep)
    rep.set_defaults(handler=run_replay)


def run_record(args: argparse.Namespace) -> int:
    from polo.sdr.sources import SigmfWriter

    check_output_path(args.out)
    array = array_from(args)
    if args.duration_s <= 0:
        raise PoloError(f"--duration-s {args.duration_s} must be positive")
    if args.source == "emulator":
        return _record_emulator(args, array, SigmfWriter)
    return _record_usrp(args, array, SigmfWriter)


def _record_emulator(args: argparse.Namespace, array: ArrayDefinition, writer_cls: Any) -> int:
    from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
    from polo.sdr.emulator.reader import TagSpec
    from polo.sdr.emulator.scene import make_scene
    from polo.sdr.emulator.signal_chain import DEFAULT_EPC, SignalChainConfig, SignalChainTce
    from polo.sdr.sources.sigmf_io import require_free_space
    from polo.session import slot_plan

    if args.duration_s > MAX_EMULATED_RECORDING_S:
        raise PoloError(f"--duration-s {args.duration_s:g}: an emulated recording is rendered in memory, at most "
                        f"{MAX_EMULATED_RECORDING_S:g} s; for a longer one use `polo run --emulated SCENE --record "
                        "FILE`, which streams")
    switch = SlotConfig(count=array.count, marker=not args.no_marker)
    cfg = SignalChainConfig(plan=slot_plan(switch))
    require_free_space(check_output_path(args.out).parent, int(args.duration_s * cfg.signal.sample_rate_hz))
    chain = SignalChainTce(ArrayPhysics.build(array, seed=UNIT_SEED), make_scene(args.scene, seed=args.seed), cfg)
    theta = np.deg2rad(args.theta_deg)
    tag = TagSpec(DEFAULT_EPC, (args.range_m * np.sin(theta), args.range_m * np.cos(theta), 0.0), cfg.tag_blf_error)
    meta = recording_metadata(array, switch, source="emulator", gain_db=None, reply=cfg.reader.reply_format)
    meta["polo:emulator"] = {"scene": args.scene, "seed": args.seed}
    # The writer claims the path first: one it cannot have (another recording's, a killed one's) is refused
    # before the rendering, not after.
    with writer_cls(args.out, sample_rate_hz=cfg.signal.sample_rate_hz, center_freq_hz=array.frequency_hz,
                    extra_global=meta, description="POLO emulated capture") as writer:
        progress(f"rendering {args.duration_s:g} s of emulated IQ ({args.scene})")
        samples = chain.capture((tag,), args.duration_s, np.random.default_rng(args.seed))
        for i in range(0, samples.size, 1 << 18):
            writer.write(samples[i : i + (1 << 18)])
    progress(f"wrote {samples.size} samples to {writer.meta_path}")
    return 0


def _record_usrp(args: argparse.Namespace, array: ArrayDefinition, writer_cls: Any) -> int:
    from polo.sdr.sources import UsrpSource

    switch = SlotConfig(count=array.count, marker=not args.no_marker)
    with UsrpSource(usrp_config_from(args, array.frequency_hz)) as src:
        for warning in src.warnings:
            progress(warning)
        meta = recording_metadata(array, switch, source="usrp", gain_db=src.metadata["gain_db"], reply=None)
        meta["core:hw"] = src.metadata["hw"]
        want = int(round(args.duration_s * src.sample_rate_hz))
        got = 0
        with writer_cls(args.out, sample_rate_hz=src.sample_rate_hz, center_freq_hz=src.center_freq_hz,
                        extra_global=meta, description="POLO USRP capture", expected_samples=want) as writer:
            src.start()
            silent = 0
            while got < want:
                chunk = src.read(min(65536, want - got))
                if chunk.samples.size:
                    writer.write(chunk.samples, start_sample=chunk.start_sample, overflow_before=chunk.overflow_before)
                    got += chunk.samples.size
                    silent = 0
                elif chunk.timeout:
                    silent += 1
                    if silent > MAX_CONSECUTIVE_TIMEOUTS:
                        src.stop()
                        raise DeviceError(f"the USRP stopped delivering samples after {got} of {want}; check its "
                                          "connection and clock, then record again")
            src.stop()
        progress(f"wrote {got} samples, counters {src.metadata.get('counters')}")
    return 0


def _snapshot_json(s: ChannelSnapshot) -> dict[str, Any]:
    return {
        "epc": s.epc,
        "time_s": round(s.time_s, 6),
        "packets": s.packets,
        "valid": s.valid,
        "flags": list(s.flags),
        "snr_db": [round(float(v), 2) for v in np.clip(s.snr_db, -99, 99)],
        "h": [[round(float(v.real), 9), round(float(v.imag), 9)] for v in s.h],
    }


def replay(path: str, array: ArrayDefinition, *, packets: int | None = None,
           epcs: tuple[str, ...] | None = None) -> tuple[Any, Receiver, list[str]]:
    """The recording's source, the receiver it was made for (settings overridable) and the file's problems."""
    from polo.sdr.sources import SigmfSource

    src = SigmfSource(path)
    meta = src.metadata
    problems = [str(p) for p in meta.get("problems", [])]
    if meta.get("polo:array_sha256") not in (None, array.sha256):
        problems.append(f"recorded with array '{meta.get('polo:array_name')}', not '{array.name}': "
                        "pass the matching --array")
    cfg = receiver_config_from(meta, src.sample_rate_hz, array)
    if packets is not None:
        cfg = replace(cfg, packets=packets)
    if epcs is not None:
        cfg = replace(cfg, epcs=tuple(e.upper() for e in epcs))
    return src, Receiver(cfg), problems


def run_replay(args: argparse.Namespace) -> int:
    if args.recording.endswith(".mcap"):
        from polo.cli.ros2_cmd import print_bag

        return print_bag(args.recording, args.json)
    ros2 = ros2_options_from(args)
    if ros2 is not None and (args.calibration is None or args.json):
        raise PoloError("--ros2 and --bag publish fixes: give --calibration FILE (and no --json)")
    array = array_from(args)
    src, rx, problems = replay(args.recording, array, packets=args.packets,
                               epcs=None if args.epc is None else tuple(args.epc))
    if args.calibration is not None and not args.json:
        return _replay_fixes(args, array, src, rx, problems, ros2)
    result = rx.run(src)
    fixes: list[dict[str, Any]] = []
    if args.calibration is not None:
        locator, start = _locator_and_start(args, array, src)
        fixes = [_fix(locator, s, src.sample_rate_hz, start) for s in result.snapshots if s.valid]
    report = {
        "snapshots": [_snapshot_json(s) for s in result.snapshots],
        "fixes": fixes,
        "status": result.status.as_dict(),
        "problems": problems + list(result.status.problems),
    }
    if args.json:
        emit_json(report)
        return 0
    st = result.status
    print(f"{len(result.snapshots)} snapshots from {st.samples} samples; EPC replies {st.epc_replies}, "
          f"CRC failures {st.crc_failures}, overflows {st.overflows}")
    for p in report["problems"]:
        print(f"  problem: {p}")
    return 0


def _locator_and_start(args: argparse.Namespace, array: ArrayDefinition, src: Any) -> tuple[Any, Any]:
    from datetime import datetime

    from polo.calibration.fileformat import load_calibration
    from polo.localize.locator import Locator

    locator = Locator(array, load_calibration(args.calibration, array))
    start = src.start_utc
    return locator, None if start is None else datetime.fromisoformat(start.replace("Z", "+00:00"))


def _fix(locator: Any, snapshot: ChannelSnapshot, rate_hz: float, start: Any) -> dict[str, Any]:
    from polo.fixes import fix_record

    return fix_record(locator.locate(snapshot), snapshot, locator, sample_rate_hz=rate_hz, start_utc=start)


def _replay_fixes(args: argparse.Namespace, array: ArrayDefinition, src: Any, rx: Receiver,
                  problems: list[str], ros2: Any = None) -> int:
    """The recording's fixes as JSON Lines on stdout, as they come (what `polo run` wrote live); with
    ``--ros2`` / ``--bag`` also as ROS 2 messages (`polo.ros2.sink`)."""
    from polo.fixes import fix_line

    locator, start = _locator_and_start(args, array, src)
    sink = None
    if ros2 is not None:
        from polo.ros2.sink import Ros2Sink

        sink = Ros2Sink(ros2, lambda text: progress(f"health: {text}"))
    try:
        for problem in problems:
            progress(f"problem: {problem}")
        for snapshot in rx.stream(src):
            if snapshot.valid:
                record = _fix(locator, snapshot, src.sample_rate_hz, start)
                print(fix_line(record), flush=True)
                if sink is not None:
                    sink.fix(record)
        for problem in rx.finish().status.problems:
            progress(f"problem: {problem}")
            if sink is not None:
                sink.health(problem)
    finally:
        if sink is not None:
            sink.close()
    return 0

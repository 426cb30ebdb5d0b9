"""``polo record --out FILE`` (SigMF from the emulator or a USRP) and ``polo replay FILE`` (snapshots, fixes).

A recording is self-describing: besides SigMF's rate and frequency, the global metadata carries the gain,
the array definition's hash and name, the board's switch configuration and the tag reply format, so
``polo replay`` rebuilds the same receiver. A truncated or corrupt recording is reported in ``problems`` and
whatever is readable is still processed.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import Any

import numpy as np

from polo.array import ArrayDefinition
from polo.cli.common import array_from, check_output_path, emit_json, positive_int, progress
from polo.cli.main import CommandTree, add_array_option
from polo.errors import DeviceError, PoloError, RecordingError
from polo.sdr.gen2.tag_encoding import ReplyFormat
from polo.sdr.receiver import Receiver, ReceiverConfig, ReceiverResult
from polo.sdr.slots import SlotPlan
from polo.sdr.snapshot import ChannelSnapshot

RECORDING_VERSION = 1


# Reads that time out in a row before a recording is abandoned (each waits the source's own timeout).
MAX_CONSECUTIVE_TIMEOUTS = 20


def register(tree: CommandTree) -> None:
    rec = tree.top.add_parser("record", help="record IQ to SigMF (emulator or USRP) with the receiver's metadata")
    rec.add_argument("--out", required=True, metavar="FILE", help="recording path (.sigmf-meta/.sigmf-data)")
    rec.add_argument("--source", choices=("emulator", "usrp"), default="emulator")
    rec.add_argument("--duration-s", type=float, default=0.2, help="seconds to record")
    rec.add_argument("--scene", default="room", help="emulator: scene name")
    rec.add_argument("--seed", type=int, default=0, help="emulator: seed of scene, tag placement and noise")
    rec.add_argument("--range-m", type=float, default=3.0, help="emulator: object tag distance")
    rec.add_argument("--theta-deg", type=float, default=20.0, help="emulator: object tag direction")
    rec.add_argument("--usrp-args", default="", help="usrp: UHD device address")
    rec.add_argument("--freq-hz", type=float, default=922.5e6, help="usrp: centre frequency")
    rec.add_argument("--rate-hz", type=float, default=4e6, help="usrp: sample rate")
    rec.add_argument("--gain-db", type=float, default=20.0, help="usrp: receive gain")
    rec.add_argument("--no-marker", action="store_true", help="the board runs without its frame-marker slot")
    add_array_option(rec)
    rec.set_defaults(handler=run_record)
    rep = tree.top.add_parser("replay", help="snapshots (and fixes with --calibration) from a recording")
    rep.add_argument("recording", metavar="FILE")
    rep.add_argument("--packets", type=positive_int, default=8, help="EPC replies per snapshot")
    rep.add_argument("--epc", default=None, help="keep only this tag (hex)")
    rep.add_argument("--calibration", metavar="FILE", default=None, help="calibration file: also give fixes")
    rep.add_argument("--json", action="store_true", help="print one JSON object")
    add_array_option(rep)
    rep.set_defaults(handler=run_replay)


def recording_metadata(array: ArrayDefinition, plan: SlotPlan, fmt: ReplyFormat, gain_db: float,
                       source: str) -> dict[str, Any]:
    """The ``polo:`` global fields of a recording."""
    return {
        "polo:version": RECORDING_VERSION,
        "polo:source": source,
        "polo:gain_db": float(gain_db),
        "polo:array_sha256": array.sha256,
        "polo:array_name": array.name,
        "polo:switch_config": {
            "slot_us": plan.slot_us,
            "count": plan.elements,
            "order": list(plan.order or range(1, plan.elements + 1)),
            "marker": plan.marker,
            "guard_us": 0,
        },
        "polo:reply_format": {"blf_hz": fmt.blf_hz, "m": fmt.m, "trext": fmt.trext},
    }


def receiver_config_from(meta: dict[str, Any], rate_hz: float, array: ArrayDefinition) -> ReceiverConfig:
    """Receiver settings from a recording's metadata (defaults where a field is absent)."""
    from polo.sdr.frontend import FrontEndConfig

    sw = meta.get("polo:switch_config") or {}
    rf = meta.get("polo:reply_format") or {}
    try:
        count = int(sw.get("count", array.count))
        order = tuple(int(v) for v in sw.get("order", ()))
        plan = SlotPlan(elements=count, slot_us=float(sw.get("slot_us", 50.0)),
                        order=() if order == tuple(range(1, count + 1)) else order,
                        marker=None if sw.get("marker", True) is None else bool(sw.get("marker", True)))
        fmt = ReplyFormat(blf_hz=float(rf.get("blf_hz", 250e3)), m=int(rf.get("m", 4)),
                          trext=bool(rf.get("trext", False)))
    except (TypeError, ValueError) as exc:
        raise RecordingError(f"the recording's polo: metadata is malformed ({exc}): re-record it") from None
    return ReceiverConfig(sample_rate_hz=rate_hz, frontend=FrontEndConfig.for_reply(rate_hz, fmt.blf_hz),
                          plan=plan, reply=fmt)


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

    plan = SlotPlan(elements=array.count, marker=not args.no_marker)
    cfg = SignalChainConfig(plan=plan)
    chain = SignalChainTce(ArrayPhysics.build(array, seed=UNIT_SEED), make_scene(args.scene, seed=args.seed), cfg)
    theta = np.deg2rad(args.theta_deg)
    tag = TagSpec(DEFAULT_EPC, (args.range_m * np.sin(theta), args.range_m * np.cos(theta), 0.0), cfg.tag_blf_error)
    progress(f"rendering {args.duration_s:g} s of emulated IQ ({args.scene})")
    samples = chain.capture((tag,), args.duration_s, np.random.default_rng(args.seed))
    fs = cfg.signal.sample_rate_hz
    meta = recording_metadata(array, plan, cfg.reader.reply_format, 0.0, "emulator")
    meta["polo:emulator"] = {"scene": args.scene, "seed": args.seed}
    with writer_cls(args.out, sample_rate_hz=fs, center_freq_hz=array.frequency_hz, extra_global=meta,
                    description="POLO emulated capture") as writer:
        for i in range(0, samples.size, 1 << 18):
            writer.write(samples[i : i + (1 << 18)])
    progress(f"wrote {samples.size} samples to {writer.meta_path}")
    return 0


def _record_usrp(args: argparse.Namespace, array: ArrayDefinition, writer_cls: Any) -> int:
    from polo.sdr.sources import UsrpSource

    plan = SlotPlan(elements=array.count, marker=not args.no_marker)
    fmt = ReceiverConfig().reply
    with UsrpSource(args=args.usrp_args, sample_rate_hz=args.rate_hz, center_freq_hz=args.freq_hz,
                    gain_db=args.gain_db) as src:
        meta = recording_metadata(array, plan, fmt, args.gain_db, "usrp")
        want = int(round(args.duration_s * src.sample_rate_hz))
        got = 0
        with writer_cls(args.out, sample_rate_hz=src.sample_rate_hz, center_freq_hz=src.center_freq_hz,
                        extra_global=meta, description="POLO USRP capture") as writer:
            src.start()
            silent = 0
            while got < want:
                chunk = src.read(min(65536, want - got))
                if chunk.samples.size:
                    writer.write(chunk.samples, overflow_before=chunk.overflow_before)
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


def replay(path: str, array: ArrayDefinition, *, packets: int = 8, epc: str | None = None) -> tuple[
        ReceiverResult, list[str]]:
    """Run the receiver over a recording: (result, problems of the file itself)."""
    from polo.sdr.sources import SigmfSource

    src = SigmfSource(path)
    meta = src.metadata
    problems = [str(p) for p in meta.get("problems", [])]
    if meta.get("polo:array_sha256") not in (None, array.sha256):
        problems.append(f"recorded with array '{meta.get('polo:array_name')}', not '{array.name}': "
                        "pass the matching --array")
    cfg = replace(receiver_config_from(meta, src.sample_rate_hz, array), packets=packets, epc=epc)
    return Receiver(cfg).run(src), problems


def run_replay(args: argparse.Namespace) -> int:
    array = array_from(args)
    result, problems = replay(args.recording, array, packets=args.packets, epc=args.epc)
    fixes: list[dict[str, Any]] = []
    if args.calibration is not None:
        from polo.calibration.fileformat import load_calibration
        from polo.localize.ssde import Ssde

        cal = load_calibration(args.calibration, array)
        ssde = Ssde(array, cal.ccc, cal.cim_far)
        for s in result.snapshots:
            if s.valid:
                fix = ssde.estimate(s)
                fixes.append({"epc": s.epc, "time_s": round(s.time_s, 6),
                              "theta_deg": round(float(np.rad2deg(fix.theta_rad)), 3), "flags": list(fix.flags)})
    report = {
        "snapshots": [_snapshot_json(s) for s in result.snapshots],
        "fixes": fixes,
        "status": result.status.as_dict(),
        "problems": problems + list(result.status.problems),
    }
    if args.json:
        emit_json(report)
    else:
        st = result.status
        print(f"{len(result.snapshots)} snapshots from {st.samples} samples; EPC replies {st.epc_replies}, "
              f"CRC failures {st.crc_failures}, overflows {st.overflows}")
        for f in fixes:
            print(f"  t={f['time_s']:.3f} s  EPC {f['epc']}  theta {f['theta_deg']:+.2f} deg")
        for p in report["problems"]:
            print(f"  problem: {p}")
    return 0

"""``polo eval tce`` (TCE noise through the signal chain) and ``polo bench rx`` (receiver throughput)."""

from __future__ import annotations

import argparse
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from polo.cli.common import (
    array_from,
    duration_s,
    emit_report,
    finite_floats,
    non_negative_int,
    positive_float,
    positive_int,
    progress,
)
from polo.cli.main import CommandTree, add_array_option

if TYPE_CHECKING:
    from polo.sdr.emulator.reader import ReaderConfig


def _divide_ratio(text: str) -> float:
    """An argparse type: Gen2's divide ratio, 8 or 64/3 (also written 21.33)."""
    value = 64.0 / 3.0 if text.strip() in ("64/3", "21.33", "21.333") else None
    if value is None:
        try:
            value = float(text)
        except ValueError:
            value = 0.0
    if abs(value - 8.0) > 1e-9 and abs(value - 64.0 / 3.0) > 1e-3:
        raise argparse.ArgumentTypeError(f"{text} is not a Gen2 divide ratio: use 8 or 64/3")
    return 64.0 / 3.0 if abs(value - 64.0 / 3.0) <= 1e-3 else 8.0


def add_link_options(p: argparse.ArgumentParser, default_rate_hz: float = 4e6) -> None:
    """The reader's link settings and the capture rate (a mode of the table, explicit options override it)."""
    p.add_argument("--mode", type=non_negative_int, default=None,
                   help="a reader RF mode of hw/reader_modes.toml (its M, BLF, Tari, PIE and DR); the options "
                        "below override it")
    p.add_argument("--blf-hz", type=positive_float, default=None, help="backscatter link frequency (40e3-640e3)")
    p.add_argument("--miller", type=int, choices=(1, 2, 4, 8), default=None, help="tag encoding: 1 = FM0, 2/4/8")
    p.add_argument("--tari-us", type=positive_float, default=None, help="reader data-0 length (6.25-25 us)")
    p.add_argument("--trext", type=int, choices=(0, 1), default=None, help="pilot tone before the preamble")
    p.add_argument("--dr", type=_divide_ratio, default=None, help="divide ratio of the Query: 8 or 64/3")
    p.add_argument("--sample-rate-hz", type=positive_float, default=default_rate_hz,
                   help="capture rate (POLO's 4 MS/s; the N210 gives 100e6 / even decimation, 3.125e6-25e6 over "
                        "gigabit Ethernet)")


def reader_from(args: argparse.Namespace) -> ReaderConfig:
    """The emulated reader's settings from the link options; a combination outside Gen2's ranges or a BLF the
    capture rate cannot carry is a one-line PoloError."""
    from dataclasses import replace

    from polo.errors import PoloError
    from polo.sdr.emulator.reader import ReaderConfig
    from polo.sdr.frontend import check_rate_carries
    from polo.sdr.gen2.rf_modes import reader_mode

    if not 1e6 <= args.sample_rate_hz <= 50e6:
        raise PoloError(f"--sample-rate-hz {args.sample_rate_hz:g} must be within 1e6-50e6 (a USRP's host rates)")
    reader = ReaderConfig()
    if args.mode is not None:
        mode = reader_mode(args.mode)
        reader = replace(reader, m=mode.m, blf_hz=mode.blf_hz, tari_s=mode.tari_s, rtcal_tari=1.0 + mode.pie,
                         dr=mode.dr)
    if args.miller is not None:
        reader = replace(reader, m=args.miller)
    if args.blf_hz is not None:
        reader = replace(reader, blf_hz=args.blf_hz)
    if args.tari_us is not None:
        reader = replace(reader, tari_s=args.tari_us * 1e-6)
    if args.trext is not None:
        reader = replace(reader, trext=bool(args.trext))
    if args.dr is not None:
        reader = replace(reader, dr=args.dr)
    if not 6.25e-6 - 1e-12 <= reader.tari_s <= 25e-6 + 1e-12:
        raise PoloError(f"--tari-us {reader.tari_s * 1e6:g} is outside Gen2's 6.25-25 us")
    if not 40e3 - 1e-6 <= reader.blf_hz <= 640e3 + 1e-6:
        raise PoloError(f"--blf-hz {reader.blf_hz:g} is outside Gen2's 40e3-640e3")
    rtcal_s = reader.rtcal_tari * reader.tari_s
    trcal_s = reader.dr / reader.blf_hz
    if not 1.1 * rtcal_s - 1e-9 <= trcal_s <= 3.0 * rtcal_s + 1e-9:
        lo, hi = reader.dr / (3.0 * rtcal_s), reader.dr / (1.1 * rtcal_s)
        raise PoloError(
            f"BLF {reader.blf_hz / 1e3:g} kHz with DR {reader.dr:.4g} needs TRcal {trcal_s * 1e6:.1f} us, outside "
            f"Gen2's 1.1-3 RTcal ({1.1 * rtcal_s * 1e6:.1f}-{3 * rtcal_s * 1e6:.1f} us at Tari "
            f"{reader.tari_s * 1e6:g} us, which give BLF {lo / 1e3:.0f}-{hi / 1e3:.0f} kHz): change --dr, --tari-us "
            "or --blf-hz")
    check_rate_carries(args.sample_rate_hz, reader.blf_hz)
    return reader


def link_report(reader: ReaderConfig, sample_rate_hz: float) -> dict[str, Any]:
    """The link settings an evaluation ran at, for its JSON report."""
    return {"miller": reader.m, "blf_hz": reader.blf_hz, "tari_us": round(reader.tari_s * 1e6, 6),
            "trext": reader.trext, "dr": reader.dr, "sample_rate_hz": sample_rate_hz}


def register(tree: CommandTree) -> None:
    ev = tree.eval.add_parser("tce", help="TCE phase and angular noise, decode success, via the signal chain")
    ev.add_argument("--packets", type=positive_int, default=8, help="EPC replies averaged per estimate")
    ev.add_argument("--scene", default="outdoor", help="emulated scene")
    ev.add_argument("--seed", type=non_negative_int, default=0, help="seed of scene and noise")
    ev.add_argument("--repeats", type=positive_int, default=10, help="estimates per direction")
    ev.add_argument("--distance-m", type=positive_float, default=1.0,
                    help="object tag distance (default: the link budget's reference point, where the per-sample "
                         "SNR is the emulator's default)")
    ev.add_argument("--directions-deg", type=finite_floats, default="-50,-25,0,25,50",
                    help="comma-separated directions")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    add_link_options(ev)
    add_array_option(ev)
    ev.set_defaults(handler=run_eval_tce)
    b = tree.bench.add_parser("rx", help="receiver throughput (front end, decoding, TCE) on one core")
    b.add_argument("--seconds", type=duration_s, default=1.0, help="length of the emulated capture")
    b.add_argument("--seed", type=non_negative_int, default=0)
    b.add_argument("--repeats", type=positive_int, default=3,
                   help="timed runs of the receiver over the same capture; the fastest is reported")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    add_link_options(b)
    add_array_option(b)
    b.set_defaults(handler=run_bench_rx)


def _directions(text: str) -> list[float]:
    from polo.errors import PoloError

    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise PoloError(f"--directions-deg '{text}' must be comma-separated numbers in degrees") from None


def phase_noise_rad(h: np.ndarray) -> float:
    """RMS over elements of the std of each element's phase over repeated estimates (R, N)."""
    mean = h.mean(axis=0)
    return float(np.sqrt(np.mean(np.angle(h * np.conj(mean)) ** 2)))


def run_eval_tce(args: argparse.Namespace) -> int:
    from polo.calibration.procedure import far_position_m
    from polo.evaluation import prepare
    from polo.localize.ssde import Ssde
    from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
    from polo.sdr.emulator.scene import make_scene
    from polo.sdr.emulator.signal import SignalConfig
    from polo.sdr.emulator.signal_chain import SignalChainConfig, SignalChainTce

    reader = reader_from(args)
    array = array_from(args)
    directions = _directions(args.directions_deg)
    physics = ArrayPhysics.build(array, seed=UNIT_SEED)
    config = SignalChainConfig(reader=reader, signal=SignalConfig(sample_rate_hz=args.sample_rate_hz))
    chain = SignalChainTce(physics, make_scene(args.scene, seed=args.seed), config)
    rng = np.random.default_rng([args.seed, 7])
    progress("calibrating (channel-level, outdoor) for the SSDE of the angular noise")
    setup = prepare(array, "outdoor", args.seed, progress=progress)
    ssde = Ssde(array, setup.calibration.ccc, setup.calibration.cim_far)
    phase, angle, stds, snr = [], [], [], []
    sent = decoded = invalid = 0
    for theta_deg in directions:
        progress(f"{args.repeats} estimates at {theta_deg:+g} deg, {args.distance_m:g} m")
        pos = far_position_m(np.deg2rad([theta_deg]), args.distance_m)[0]
        if chain.levels.sigma_w > 0:
            snr.append(20 * np.log10(chain.levels.tag_amplitude(pos) / chain.levels.sigma_w))
        snaps = []
        for _ in range(args.repeats):
            snaps.append(chain.snapshot(pos, args.packets, rng))
            st = chain.last_result.status if chain.last_result else None
            sent += chain.last_sent
            decoded += (st.epc_replies - st.crc_failures) if st else 0
        good = [s for s in snaps if s.valid]
        invalid += len(snaps) - len(good)
        if len(good) >= 2:
            h = np.stack([s.h for s in good])
            phase.append(phase_noise_rad(h))
            est = np.array([ssde.estimate(s).theta_rad for s in good])
            angle.append(np.std(est))
            stds.append(float(np.mean([np.mean(s.noise_std / np.abs(s.h)) for s in good])))
    report: dict[str, Any] = {
        "phase_noise_rad": float(np.sqrt(np.mean(np.square(phase)))) if phase else None,
        "angular_noise_deg": float(np.rad2deg(np.sqrt(np.mean(np.square(angle))))) if angle else None,
        "decode_success": decoded / sent if sent else 0.0,
        "n": len(directions) * args.repeats,
        "invalid": invalid,
        "packets": args.packets,
        "scene": args.scene,
        "distance_m": args.distance_m,
        "directions_deg": directions,
        "predicted_phase_noise_rad": float(np.mean(stds) / np.sqrt(2)) if stds else None,
        # The link budget's per-sample SNR at the object (mean over the directions, in dB).
        "snr_db": float(np.mean(snr)) if snr else None,
        "link": link_report(reader, args.sample_rate_hz),
    }
    emit_report(report, args.json)
    return 0


def run_bench_rx(args: argparse.Namespace) -> int:
    from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
    from polo.sdr.emulator.reader import TagSpec
    from polo.sdr.emulator.scene import make_scene
    from polo.sdr.emulator.signal import SignalConfig
    from polo.sdr.emulator.signal_chain import DEFAULT_EPC, SignalChainConfig, SignalChainTce
    from polo.sdr.receiver import Receiver, ReceiverResult

    reader = reader_from(args)
    array = array_from(args)
    config = SignalChainConfig(reader=reader, signal=SignalConfig(sample_rate_hz=args.sample_rate_hz))
    chain = SignalChainTce(ArrayPhysics.build(array, seed=UNIT_SEED), make_scene("room", seed=args.seed), config)
    tag = TagSpec(DEFAULT_EPC, (1.0, 2.8, 0.0), chain.config.tag_blf_error)
    progress(f"rendering {args.seconds:g} s of emulated IQ (not timed)")
    samples = chain.capture((tag,), args.seconds, np.random.default_rng(args.seed))
    progress(f"timing the receiver ({args.repeats} runs, the fastest kept)")
    best: tuple[float, float, Receiver, ReceiverResult] | None = None
    for _ in range(args.repeats):
        rx = Receiver(chain.receiver_config)
        t0 = time.process_time()
        w0 = time.perf_counter()
        result = rx.process(samples)
        run = (time.perf_counter() - w0, time.process_time() - t0, rx, result)
        if best is None or run[0] < best[0]:
            best = run
    assert best is not None
    wall_s, cpu_s, rx, result = best
    msps = samples.size / wall_s / 1e6
    seconds = samples.size / args.sample_rate_hz
    report = {
        "msps": msps,
        # As the issue defines it, against POLO's 4 MS/s; and against the capture's own rate.
        "realtime_factor": msps / 4.0,
        "capture_realtime_factor": msps / (args.sample_rate_hz / 1e6),
        "sample_rate_hz": args.sample_rate_hz,
        "samples": int(samples.size),
        "wall_s": wall_s,
        "cpu_s": cpu_s,
        "repeats": args.repeats,
        # Where the time goes: milliseconds per second of capture, stage by stage (the fastest run).
        "stage_ms_per_s": {k: 1e3 * v / seconds for k, v in sorted(rx.stage_s.items(), key=lambda kv: -kv[1])},
        "snapshots": len(result.snapshots),
        "used_replies": result.status.used_replies,
        "decode_success": result.status.decode_success,
        "link": link_report(reader, args.sample_rate_hz),
    }
    emit_report(report, args.json)
    return 0

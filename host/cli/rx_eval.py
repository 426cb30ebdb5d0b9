"""``polo eval tce`` (TCE noise through the signal chain) and ``polo bench rx`` (receiver throughput)."""

from __future__ import annotations

import argparse
import time
from typing import Any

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
    add_array_option(ev)
    ev.set_defaults(handler=run_eval_tce)
    b = tree.bench.add_parser("rx", help="receiver throughput (front end, decoding, TCE) on one core")
    b.add_argument("--seconds", type=duration_s, default=1.0, help="length of the emulated capture")
    b.add_argument("--sample-rate-hz", type=positive_float, default=4e6,
                   help="capture rate (POLO's 4 MS/s; 25e6 is the N210's top rate over gigabit Ethernet)")
    b.add_argument("--seed", type=non_negative_int, default=0)
    b.add_argument("--repeats", type=positive_int, default=3,
                   help="timed runs of the receiver over the same capture; the fastest is reported")
    b.add_argument("--json", action="store_true", help="print one JSON object")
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
    from polo.sdr.emulator.signal_chain import SignalChainTce

    array = array_from(args)
    directions = _directions(args.directions_deg)
    physics = ArrayPhysics.build(array, seed=UNIT_SEED)
    chain = SignalChainTce(physics, make_scene(args.scene, seed=args.seed))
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
    }
    emit_report(report, args.json)
    return 0


def run_bench_rx(args: argparse.Namespace) -> int:
    from polo.errors import PoloError
    from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
    from polo.sdr.emulator.reader import TagSpec
    from polo.sdr.emulator.scene import make_scene
    from polo.sdr.emulator.signal import SignalConfig
    from polo.sdr.emulator.signal_chain import DEFAULT_EPC, SignalChainConfig, SignalChainTce
    from polo.sdr.receiver import Receiver, ReceiverResult

    if not 1e6 <= args.sample_rate_hz <= 50e6:
        raise PoloError(f"--sample-rate-hz {args.sample_rate_hz:g} must be within 1e6-50e6 (a USRP's host rates)")
    array = array_from(args)
    config = SignalChainConfig(signal=SignalConfig(sample_rate_hz=args.sample_rate_hz))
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
    }
    emit_report(report, args.json)
    return 0

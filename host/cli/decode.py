"""``polo decode RECORDING``: what a SigMF recording holds (reader commands and tag replies), per channel.

A wideband recording of a hopping reader is cut where the reader's carrier is off (its hops,
`polo.sdr.hops.carrier_segments`) and each carrier-on run decoded with its own carrier; every reply carries the
channel it was on (the recording's centre plus the carrier's offset, on the plan's grid with ``--plan``).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from fractions import Fraction
from typing import Any

import numpy as np

from polo.cli.common import duration_s, finite_float, non_negative_int, positive_float, positive_int
from polo.errors import PoloError
from polo.peaks import parabolic_offset
from polo.sdr.gen2.chips import fast_len
from polo.sdr.gen2.commands import Query
from polo.sdr.gen2.pie import ReaderFrame, decode_commands
from polo.sdr.gen2.regions import ChannelPlan, channel_plan, channel_plans
from polo.sdr.gen2.tag_encoding import ReplyFormat
from polo.sdr.hops import CarrierSegment, carrier_segments, channel_centre
from polo.sdr.packets import DetectorConfig, Reply, find_replies, max_reply_samples
from polo.sdr.receiver import Receiver
from polo.sdr.sources import SigmfSource


class DecodeError(PoloError):
    """The recording cannot be decoded as asked."""


def _resample(x: np.ndarray, rate_hz: float, target_hz: float) -> np.ndarray:
    from scipy.signal import resample_poly  # noqa: PLC0415 - only when resampling

    ratio = Fraction(target_hz / rate_hz).limit_denominator(1000)
    if abs(float(ratio) * rate_hz - target_hz) > 1e-6 * target_hz:
        raise DecodeError(f"cannot resample {rate_hz:g} to {target_hz:g} S/s by a small rational factor")
    return resample_poly(x, ratio.numerator, ratio.denominator).astype(np.complex64)


def carrier_offset_hz(x: np.ndarray, sample_rate_hz: float, max_offset_hz: float = 100e3) -> float:
    """Frequency of the reader's carrier in a recording: the strongest line within +/- ``max_offset_hz``.

    The carrier is tens of dB above everything else, so an FFT peak with parabolic interpolation is
    enough (to a few hertz over the first second, far below what would rotate a reply).
    """
    seg = x[: min(x.size, int(sample_rate_hz))]
    n_fft = fast_len(4 * seg.size)
    mag = np.abs(np.fft.fft(seg, n_fft))
    freqs = np.fft.fftfreq(n_fft, 1.0 / sample_rate_hz)
    band = np.flatnonzero(np.abs(freqs) <= max_offset_hz)
    k = int(band[np.argmax(mag[band])])
    delta = float(parabolic_offset(*np.log(mag[[k - 1, k, (k + 1) % n_fft]] + 1e-30)))
    return float(freqs[k] + delta * sample_rate_hz / n_fft)


def _command_json(f: ReaderFrame, fs: float) -> dict[str, Any]:
    out: dict[str, Any] = {
        "type": f.name,
        "start": int(round(f.start_sample)),
        "end": int(round(f.end_sample)),
        "bits": "".join(map(str, f.bits.tolist())),
        "tari_us": round(f.tari_s * 1e6, 3),
        "rtcal_us": round(f.rtcal_s * 1e6, 3),
    }
    cmd = f.command
    if isinstance(cmd, Query):
        out.update(
            dr="64/3" if cmd.dr_bit else 8, m=cmd.m, trext=cmd.trext, sel=cmd.sel, session=cmd.session,
            target="B" if cmd.target else "A", q=cmd.q, crc_ok=f.crc_ok,
            trcal_us=round((f.trcal_s or 0.0) * 1e6, 3), blf_hz=round(f.blf_hz or 0.0, 1),
        )
    elif cmd is not None:
        out.update({k: v for k, v in vars(cmd).items()})
    return out


def _reply_json(r: Reply, frames: list[ReaderFrame], fs: float, channel_hz: float | None) -> dict[str, Any]:
    before = [f for f in frames if f.end_sample <= r.start_exact]
    out: dict[str, Any] = {
        "kind": r.kind,
        "start": r.start_sample,
        "hex": r.hex,
        "crc_ok": r.crc_ok,
        "blf_hz": round(r.blf_hz, 1),
        "quality": round(r.quality, 4),
        "demodulators_agree": r.agree,
        "t1_us": round((r.start_exact - before[-1].end_sample) / fs * 1e6, 2) if before else None,
        "channel_hz": None if channel_hz is None else round(channel_hz, 1),
    }
    if r.epc_hex is not None:
        out["epc"] = r.epc_hex
    return out


CHUNK_SAMPLES = 1 << 22


def _polo_receiver(meta: dict[str, Any], fs: float, fmt: ReplyFormat) -> Receiver | None:
    """The receiver for a recording that holds the board's switch configuration (None for others)."""
    if "polo:switch_config" not in meta:
        return None
    from polo.array import load_array  # noqa: PLC0415
    from polo.recording import receiver_config_from  # noqa: PLC0415
    from polo.sdr.frontend import FrontEndConfig  # noqa: PLC0415

    config = receiver_config_from(meta, fs, load_array())
    return Receiver(replace(config, reply=fmt, frontend=FrontEndConfig.for_reply(fs, fmt.blf_hz)))


def _minimal_decode(x: np.ndarray, a: int, fs: float, cfo_hz: float, fmt: ReplyFormat, local: list[ReaderFrame],
                    frames: list[ReaderFrame]) -> list[Reply]:
    """Replies in the chunk ``x`` (from sample ``a``) after the minimal front end, reader commands blanked."""
    rotated = x * np.exp(-2j * np.pi * cfo_hz / fs * (a + np.arange(x.size)))
    baseband = rotated - complex(np.median(rotated.real), np.median(rotated.imag))
    blank = np.zeros(x.size, dtype=bool)
    # This chunk's commands, and those kept from the previous one that reach into it (a chunk can start
    # inside a command, whose fragment alone does not decode).
    shifted = [(f.start_sample, f.end_sample, f.tari_s) for f in local]
    shifted += [(f.start_sample - a, f.end_sample - a, f.tari_s) for f in frames if f.end_sample > a]
    for lo, hi, tari_s in shifted:
        guard = int(2 * tari_s * fs)
        blank[max(int(lo) - guard, 0) : max(int(hi) + guard, 0)] = True
    return find_replies(baseband, sample_rate_hz=fs, fmt=fmt, blank=blank, config=DetectorConfig(demodulator="both"))


def _reply_format(frames: list[ReaderFrame], source: SigmfSource, blf_hz: float | None, m: int | None,
                  trext: bool | None) -> ReplyFormat:
    """The tags' reply format: from the first good Query, else the options, else the recording's metadata."""
    query = next((f for f in frames if isinstance(f.command, Query) and f.crc_ok), None)
    if query is not None and isinstance(query.command, Query):
        return ReplyFormat(
            blf_hz=blf_hz or float(query.blf_hz or 0.0),
            m=m or query.command.m,
            trext=query.command.trext if trext is None else trext,
        )
    if blf_hz is not None:
        return ReplyFormat(blf_hz=blf_hz, m=m or 1, trext=bool(trext))
    recorded = source.metadata.get("polo:reply_format")
    if isinstance(recorded, dict) and "blf_hz" in recorded:
        return ReplyFormat(
            blf_hz=float(recorded["blf_hz"]), m=int(recorded.get("m", 1)), trext=bool(recorded.get("trext", False))
        )
    raise DecodeError("no Query with a good CRC-5 in the recording: pass --blf-hz and --m for the tag replies")


def decode_recording(
    path: str, *, resample_hz: float | None = None, blf_hz: float | None = None, m: int | None = None,
    trext: bool | None = None, chunk_samples: int = CHUNK_SAMPLES, plan: str | None = None,
) -> dict[str, Any]:
    """Decode a recording: the JSON-ready summary of ``polo decode``.

    Long recordings go in chunks of ``chunk_samples`` that overlap by the longest reply, so memory stays
    bounded; a command or reply found in two chunks is reported once. Resampling reads the whole file. A
    chunk the reader hopped in is decoded run by run (``plan``: the reader's channel plan, to name channels).
    """
    source = SigmfSource(path)
    fs = source.sample_rate_hz
    if source.sample_count == 0:
        raise DecodeError(f"{path} holds no samples: record again")
    grid = None if plan is None else channel_plan(plan)
    whole = None
    if resample_hz is not None and resample_hz != fs:
        whole = _resample(source.read_all(), fs, resample_hz)
        fs = resample_hz
    total = source.sample_count if whole is None else whole.size

    def samples(a: int, b: int) -> np.ndarray:
        return source.samples(a, b) if whole is None else whole[a:b]

    head = samples(0, min(chunk_samples, total))
    fmt = _reply_format(decode_commands(np.abs(head), sample_rate_hz=fs), source, blf_hz, m, trext)
    # A POLO recording (its switch configuration in the metadata) goes through the receiver's own front end
    # and slot alignment, whose carrier model takes out the array's switching steps (tens of dB over a
    # far tag). Any other recording gets a minimal front end: the carrier's frequency offset undone (the
    # reader and the radio need not share a clock), its level removed (median), the reader's commands
    # blanked.
    receiver = _polo_receiver(source.metadata, fs, fmt)
    cfo_hz = carrier_offset_hz(head, fs)
    centre = float(source.center_freq_hz) if source.center_freq_hz else None
    overlap = max_reply_samples(fmt, fs) + int(5e-3 * fs)
    frames: list[ReaderFrame] = []
    replies: list[tuple[Reply, float | None]] = []
    front_ends: set[str] = set()
    level = 0.0
    for a in range(0, total, chunk_samples):
        x = samples(a, min(a + chunk_samples + overlap, total))
        local = decode_commands(np.abs(x), sample_rate_hz=fs)
        segments, level = carrier_segments(x, fs, level)
        hopping = len(segments) > 1 or any(seg.cut_before or seg.cut_after for seg in segments)
        runs = segments if hopping else [CarrierSegment(0, x.size, False, False)]
        found: list[tuple[Reply, float | None]] = []
        for seg in runs:
            found += _decode_run(x, a, seg, fs, fmt, receiver, None if hopping else cfo_hz, local, frames,
                                 front_ends, centre, grid)
        # Keep what starts in this chunk's own part and after everything already kept (an overlap's
        # fragment of a command or reply seen whole before is dropped).
        last = a + chunk_samples if a + chunk_samples < total else total + 1
        for f in local:
            frame = replace(f, start_sample=f.start_sample + a, end_sample=f.end_sample + a)
            if frame.start_sample < last and (not frames or frame.start_sample > frames[-1].end_sample):
                frames.append(frame)
        for r, channel in sorted(found, key=lambda rc: rc[0].start_sample):
            reply = replace(r, start_sample=r.start_sample + a, start_exact=r.start_exact + a)
            kept_end = replies[-1][0].start_sample + replies[-1][0].n_samples if replies else -1
            if reply.start_sample < last and reply.start_sample >= kept_end:
                replies.append((reply, channel))
    return {
        "recording": str(source.meta_path),
        "sample_rate_hz": fs,
        "center_freq_hz": centre,
        "samples": int(total),
        "carrier_offset_hz": round(cfo_hz, 1),
        "front_end": "+".join(sorted(front_ends)),
        "problems": source.problems,
        "reply_format": {"blf_hz": round(fmt.blf_hz, 1), "m": fmt.m, "trext": fmt.trext, "name": fmt.name},
        "commands": [_command_json(f, fs) for f in frames],
        "replies": [_reply_json(r, frames, fs, channel) for r, channel in replies],
        "channels": _per_channel(replies),
    }


def _decode_run(x: np.ndarray, a: int, seg: CarrierSegment, fs: float, fmt: ReplyFormat, receiver: Receiver | None,
                cfo_hz: float | None, local: list[ReaderFrame], frames: list[ReaderFrame], front_ends: set[str],
                centre: float | None, grid: ChannelPlan | None) -> list[tuple[Reply, float | None]]:
    """The replies of one carrier-on run ``x[seg.start:seg.end]`` of the chunk that starts at sample ``a``
    (sample indices relative to the chunk), each with its channel; ``cfo_hz`` None: the run's own carrier."""
    part = x[seg.start : seg.end]
    if seg.cut_before and receiver is not None:
        receiver.hopped()
    prepared = None if receiver is None else receiver.prepare(part, a + seg.start)
    if receiver is not None and prepared is not None:
        d = receiver.frontend.config.decimation
        decoded = find_replies(prepared.x, sample_rate_hz=receiver.frontend.config.output_rate_hz, fmt=fmt,
                               blank=prepared.blank, config=DetectorConfig(demodulator="both"))
        # Back to the recording's samples from the front end's decimated ones.
        found = [replace(r, start_sample=r.start_sample * d, start_exact=r.start_exact * d,
                         n_samples=r.n_samples * d) for r in decoded]
        offset = receiver.status.carrier_hz
        front_ends.add("receiver")
    else:
        offset = carrier_offset_hz(part[: 1 << 18], fs, fs / 2) if cfo_hz is None else cfo_hz
        own = [replace(f, start_sample=f.start_sample - seg.start, end_sample=f.end_sample - seg.start)
               for f in local]
        found = _minimal_decode(part, a + seg.start, fs, offset, fmt, own, frames)
        front_ends.add("minimal")
    channel = None if centre is None or offset is None else channel_centre(grid, centre + offset)
    return [(replace(r, start_sample=r.start_sample + seg.start, start_exact=r.start_exact + seg.start), channel)
            for r in found]


def _per_channel(replies: list[tuple[Reply, float | None]]) -> dict[str, dict[str, int]]:
    """Replies and good CRCs per channel (MHz, 3 decimals; "unknown" without the recording's centre)."""
    out: dict[str, dict[str, int]] = {}
    for r, channel in replies:
        key = "unknown" if channel is None else f"{channel / 1e6:.3f}"
        c = out.setdefault(key, {"replies": 0, "epc": 0, "crc_ok": 0})
        c["replies"] += 1
        c["epc"] += r.kind == "EPC"
        c["crc_ok"] += bool(r.crc_ok)
    return out


def _run(args: argparse.Namespace) -> int:
    result = decode_recording(
        args.recording, resample_hz=args.resample_hz, blf_hz=args.blf_hz, m=args.m,
        trext=True if args.trext else None, plan=args.plan,
    )
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{result['recording']}: {result['samples']} samples at {result['sample_rate_hz']:g} S/s")
    for problem in result["problems"]:
        print(f"  warning: {problem}")
    events = [(c["start"], "cmd", c) for c in result["commands"]] + [(r["start"], "rep", r) for r in result["replies"]]
    for start, what, item in sorted(events, key=lambda e: e[0]):
        if what == "cmd":
            fields = {k: item[k] for k in ("dr", "m", "trext", "q", "crc_ok") if k in item}
            print(f"  {start:>10}  {item['type']:<12} {fields}")
        else:
            print(f"  {start:>10}  {item['kind']:<12} {item['hex']} crc_ok={item['crc_ok']} t1_us={item['t1_us']}")
    for channel, c in result["channels"].items():
        print(f"  channel {channel} MHz: {c['replies']} replies, {c['epc']} EPC, {c['crc_ok']} with a good CRC")
    return 0


def _bench_stream(fs: float, fmt: ReplyFormat, reads_per_s: float, seconds: float, snr_db: float,
                  rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """A reader's inventory as the decoder sees it: RN16 then EPC reply per read, noise at ``snr_db``
    per sample (tag modulation power over noise power), a 5 % amplitude step every 50 us slot."""
    from polo.sdr.gen2.crc import crc16, hex_to_bits, int_to_bits  # noqa: PLC0415
    from polo.sdr.gen2.tag_encoding import reply_waveform  # noqa: PLC0415

    n = int(seconds * fs)
    s = np.zeros(n)
    period = int(fs / reads_per_s)
    reads = 0
    for k, at in enumerate(range(int(200e-6 * fs), n - period, period)):
        epc = hex_to_bits(f"E2801160600002084F2B{k % 65536:04X}")
        body = np.concatenate([int_to_bits(6 << 11, 16), epc])
        epc_bits = np.concatenate([body, int_to_bits(crc16(body), 16)])
        blf = fmt.blf_hz * (1 + rng.uniform(-0.04, 0.04))
        rn16 = reply_waveform(rng.integers(0, 2, 16), blf_hz=blf, m=fmt.m, trext=fmt.trext, sample_rate_hz=fs)
        reply = reply_waveform(epc_bits, blf_hz=blf, m=fmt.m, trext=fmt.trext, sample_rate_hz=fs)
        s[at : at + rn16.size] = rn16
        at2 = at + rn16.size + int(300e-6 * fs)
        s[at2 : at2 + reply.size] = reply
        reads += 1
    slot = max(int(50e-6 * fs), 1)
    steps = np.repeat(1 + 0.05 * rng.standard_normal(n // slot + 1), slot)[:n]
    sigma = 10 ** (-snr_db / 20) * np.sqrt(0.5)
    x = s * steps * (0.6 - 0.8j) + sigma * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    return x.astype(np.complex64), reads


def _bench(args: argparse.Namespace) -> int:
    import time  # noqa: PLC0415

    fmt = ReplyFormat(blf_hz=args.blf_hz, m=args.m, trext=False)
    fs = args.sample_rate_hz
    x, reads = _bench_stream(fs, fmt, args.reads_per_s, args.seconds, args.snr_db, np.random.default_rng(args.seed))
    best = float("inf")
    replies: list[Reply] = []
    for _ in range(args.repeat):
        t0 = time.process_time()
        replies = find_replies(x, sample_rate_hz=fs, fmt=fmt, kinds=("EPC",) if args.epc_only else ("RN16", "EPC"))
        best = min(best, time.process_time() - t0)
    good = sum(1 for r in replies if r.kind == "EPC" and r.crc_ok)
    out = {
        "msps": round(x.size / best / 1e6, 3),
        "seconds_per_signal_second": round(best / args.seconds, 4),
        "sample_rate_hz": fs,
        "reads": reads,
        "epc_decoded": good,
        "decode_success": round(good / max(reads, 1), 4),
        "replies": len(replies),
    }
    print(json.dumps(out) if args.json else "\n".join(f"{k}: {v}" for k, v in out.items()))
    return 0


def register(tree: Any) -> None:
    bench = tree.bench.add_parser("decode", help="tag-reply decoder throughput on a dense synthetic inventory")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--sample-rate-hz", type=positive_float, default=2e6,
                       help="decoder input rate (after decimation)")
    bench.add_argument("--blf-hz", type=positive_float, default=250e3)
    bench.add_argument("--m", type=int, choices=(1, 2, 4, 8), default=4)
    bench.add_argument("--reads-per-s", type=positive_float, default=150.0, help="RN16 + EPC reply pairs per second")
    bench.add_argument("--seconds", type=duration_s, default=1.0)
    bench.add_argument("--snr-db", type=finite_float, default=3.0, help="per-sample modulation SNR")
    bench.add_argument("--epc-only", action="store_true", help="decode EPC replies only (as the receiver does)")
    bench.add_argument("--repeat", type=positive_int, default=3, help="best of this many runs")
    bench.add_argument("--seed", type=non_negative_int, default=0)
    bench.set_defaults(handler=_bench)

    parser = tree.top.add_parser("decode", help="list the reader commands and tag replies in a SigMF recording")
    parser.add_argument("recording", help="SigMF recording (.sigmf-meta or .sigmf-data or base name)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--resample-hz", type=positive_float, default=None, help="decode after resampling to this rate")
    parser.add_argument("--blf-hz", type=positive_float, default=None, help="tag BLF when the recording has no Query")
    parser.add_argument("--m", type=int, choices=(1, 2, 4, 8), default=None, help="tag encoding (1 = FM0)")
    parser.add_argument("--trext", action="store_true", help="tag replies carry the pilot tone")
    parser.add_argument("--plan", choices=sorted(channel_plans()), default=None,
                        help="the reader's regional channel plan (hw/regions.toml): replies tagged with its channels")
    parser.set_defaults(handler=_run)

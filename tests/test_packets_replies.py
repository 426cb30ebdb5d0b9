"""find_replies on synthetic baseband: every Gen2 encoding, BLF error, slot steps, noise, CRC and EPC filter."""

from __future__ import annotations

import numpy as np
import pytest

from polo.sdr.gen2.chips import highpass, project_real
from polo.sdr.gen2.crc import crc16, crc16_ok, hex_to_bits, int_to_bits
from polo.sdr.gen2.demod import demodulate_zc
from polo.sdr.gen2.tag_encoding import ReplyFormat, reply_waveform
from polo.sdr.packets import DetectorConfig, find_replies, max_reply_samples, select_epc

FS = 4e6
GAIN = 0.2 - 0.25j


def epc_reply_bits(epc_hex: str) -> np.ndarray:
    epc = hex_to_bits(epc_hex)
    body = np.concatenate([int_to_bits((epc.size // 16) << 11, 16), epc])
    return np.concatenate([body, int_to_bits(crc16(body), 16)])


def stream(
    fmt: ReplyFormat, replies: list[np.ndarray], rng: np.random.Generator, *, noise: float, blf_error: float,
    gap_s: float = 0.6e-3, step_rel: float = 0.05,
) -> tuple[np.ndarray, list[int]]:
    """Replies separated by quiet gaps, times a per-50-us-slot amplitude step, plus a DC and noise."""
    pieces = [np.zeros(int(gap_s * FS))]
    starts = []
    for bits in replies:
        starts.append(sum(p.size for p in pieces))
        blf = fmt.blf_hz * (1 + rng.uniform(-blf_error, blf_error))
        offset_s = rng.uniform(0, 1 / FS)
        w = reply_waveform(bits, blf_hz=blf, m=fmt.m, trext=fmt.trext, sample_rate_hz=FS, time_offset_s=offset_s)
        pieces.append(w)
        pieces.append(np.zeros(int(gap_s * FS * rng.uniform(1.0, 1.5))))
    s = np.concatenate(pieces)
    slot = int(50e-6 * FS)
    steps = np.repeat(1 + step_rel * rng.standard_normal(s.size // slot + 1), slot)[: s.size]
    n = noise * np.sqrt(0.5) * (rng.standard_normal(s.size) + 1j * rng.standard_normal(s.size))
    return (s * steps * GAIN + 0.05 + n).astype(np.complex64), starts


FORMATS = [
    ReplyFormat(640e3, 1, False),
    ReplyFormat(320e3, 1, True),
    ReplyFormat(250e3, 2, True),
    ReplyFormat(250e3, 4, False),
    ReplyFormat(160e3, 8, False),
    ReplyFormat(40e3, 4, True),
]


@pytest.mark.parametrize("fmt", FORMATS, ids=lambda f: f"{f.name}-{f.blf_hz / 1e3:g}k")
def test_rn16_and_epc_decoded(fmt: ReplyFormat) -> None:
    rng = np.random.default_rng(int(fmt.blf_hz) + fmt.m)
    rn16 = rng.integers(0, 2, 16).astype(np.uint8)
    epc = "E2801160600002084F2B7C1D"
    x, starts = stream(fmt, [rn16, epc_reply_bits(epc)], rng, noise=0.08, blf_error=0.05)
    found = find_replies(x, sample_rate_hz=FS, fmt=fmt, config=DetectorConfig(amplitude=True))
    assert [r.kind for r in found] == ["RN16", "EPC"]
    assert np.array_equal(found[0].bits, rn16) and found[0].crc_ok is None
    assert found[1].crc_ok is True and found[1].epc_hex == epc
    for r, s in zip(found, starts, strict=True):
        assert abs(r.start_exact - s) < max(1.0, 0.05 * fmt.chip_s * FS)  # 5 % of a chip
        # a short reply sees one slot's 5 % step; at 3 samples per chip (FM0 640 kHz) timing costs 5 % more
        assert r.amplitude is not None and abs(r.amplitude - GAIN) < 0.2 * abs(GAIN)
        # the model waveform explains the reply: residual much smaller than the signal
        seg = x[r.start_sample : r.start_sample + r.n_samples] - 0.05
        resid = seg - r.amplitude * r.waveform(FS)
        assert np.mean(np.abs(resid) ** 2) < 0.5 * np.mean(np.abs(seg) ** 2)


def test_expect_and_epc_filter() -> None:
    fmt = ReplyFormat(250e3, 4, False)
    rng = np.random.default_rng(7)
    a, b = "300833B2DDD9014000000001", "300833B2DDD9014000000002"
    bad = epc_reply_bits(b)
    bad[40] ^= 1
    x, _ = stream(fmt, [epc_reply_bits(a), bad, epc_reply_bits(b)], rng, noise=0.05, blf_error=0.03)
    found = find_replies(x, sample_rate_hz=FS, fmt=fmt, expect="EPC")
    assert [r.crc_ok for r in found] == [True, False, True]
    kept = find_replies(x, sample_rate_hz=FS, fmt=fmt, epc=b.lower())
    assert len(kept) == 1 and kept[0].epc_hex == b and kept[0].start_sample == found[2].start_sample
    assert select_epc(found, a)[0] is found[0]


def test_noise_only_and_blanked_bursts_give_nothing() -> None:
    rng = np.random.default_rng(3)
    fmt = ReplyFormat(250e3, 4, False)
    noise = (0.1 * (rng.standard_normal(200_000) + 1j * rng.standard_normal(200_000))).astype(np.complex64)
    assert find_replies(noise, sample_rate_hz=FS, fmt=fmt) == []
    x, _ = stream(fmt, [rng.integers(0, 2, 16).astype(np.uint8)], rng, noise=0.05, blf_error=0.0)
    assert len(find_replies(x, sample_rate_hz=FS, fmt=fmt)) == 1
    assert find_replies(x, sample_rate_hz=FS, fmt=fmt, blank=np.ones(x.size, dtype=bool)) == []


def test_incomplete_reply_not_reported() -> None:
    rng = np.random.default_rng(4)
    fmt = ReplyFormat(250e3, 2, False)
    x, starts = stream(fmt, [epc_reply_bits("AAAA5555AAAA5555AAAA5555")], rng, noise=0.05, blf_error=0.0)
    assert len(find_replies(x, sample_rate_hz=FS, fmt=fmt)) == 1
    assert find_replies(x[: starts[0] + 4000], sample_rate_hz=FS, fmt=fmt) == []
    assert max_reply_samples(fmt, FS) > fmt.reply_s(528) * FS


def test_two_demodulators_agree_at_good_snr() -> None:
    fmt = ReplyFormat(160e3, 4, True)
    rng = np.random.default_rng(11)
    x, _ = stream(fmt, [epc_reply_bits("0123456789ABCDEF01234567")], rng, noise=0.05, blf_error=0.08)
    both = find_replies(x, sample_rate_hz=FS, fmt=fmt, config=DetectorConfig(demodulator="both"))
    assert len(both) == 1 and both[0].agree is True and both[0].crc_ok
    # Alone, on the projected window, the zero-crossing demodulator reads the same PC + EPC + CRC.
    window = x[both[0].start_sample - 400 : both[0].start_sample + both[0].n_samples + 400].astype(np.complex128)
    r, _ = project_real(highpass(window, int(fmt.symbol_s * FS)), lag=8)
    zc = demodulate_zc(r, fmt=fmt, sample_rate_hz=FS, n_bits=both[0].bits.size)
    assert zc is not None and np.array_equal(zc.bits, both[0].bits) and crc16_ok(zc.bits)
    assert zc.start + both[0].start_sample - 400 == pytest.approx(both[0].start_exact, abs=1.0)


def test_decode_success_at_moderate_snr() -> None:
    """Chip SNR about 8 dB (Miller-4, 250 kHz, 8 samples per chip at 0 dB per sample): all CRCs good."""
    fmt = ReplyFormat(250e3, 4, False)
    rng = np.random.default_rng(12)
    epcs = [f"E200001122334455667788{k:02X}" for k in range(8)]
    x, _ = stream(fmt, [epc_reply_bits(e) for e in epcs], rng, noise=abs(GAIN), blf_error=0.05)
    found = find_replies(x, sample_rate_hz=FS, fmt=fmt, expect="EPC")
    assert [r.epc_hex for r in found if r.crc_ok] == epcs


@pytest.mark.parametrize("fmt", [FORMATS[0], FORMATS[3], FORMATS[5]], ids=lambda f: f.name)
def test_timing_blf_and_amplitude_are_exact(fmt: ReplyFormat) -> None:
    """Without noise or steps: sub-sample start, BLF to 0.5 %, amplitude to 3 % (6 % at 3 samples/chip)."""
    rng = np.random.default_rng(21)
    for _ in range(4):
        offset = rng.uniform(0, 1)
        blf = fmt.blf_hz * (1 + rng.uniform(-0.05, 0.05))
        bits = rng.integers(0, 2, 16).astype(np.uint8)
        w = reply_waveform(bits, blf_hz=blf, m=fmt.m, trext=fmt.trext, sample_rate_hz=FS, time_offset_s=offset / FS)
        x = (np.concatenate([np.zeros(3000), w, np.zeros(3000)]) * GAIN).astype(np.complex64)
        (r,) = find_replies(x, sample_rate_hz=FS, fmt=fmt, config=DetectorConfig(amplitude=True))
        assert r.amplitude is not None
        assert r.start_exact == pytest.approx(3000 - offset, abs=0.3)
        assert r.blf_hz == pytest.approx(blf, rel=5e-3)
        assert abs(r.amplitude - GAIN) < (0.06 if fmt.chip_s * FS < 4 else 0.03) * abs(GAIN)


def test_replies_past_until_are_left_for_the_next_chunk() -> None:
    """A streaming caller keeps only replies that start before ``until``: a reply beyond it (by more than the
    three symbols a detected burst may trail its reply) is not decoded, the earlier ones are as without it."""
    fmt = ReplyFormat(250e3, 4, False)
    rng = np.random.default_rng(21)
    epcs = ["E2801160600002084F2B7C1D", "300833B2DDD9014000000000", "E20000172211010218905604"]
    x, starts = stream(fmt, [epc_reply_bits(e) for e in epcs], rng, noise=0.05, blf_error=0.03)
    every = find_replies(x, sample_rate_hz=FS, fmt=fmt, kinds=("EPC",))
    assert [r.epc_hex for r in every] == epcs
    early = find_replies(x, sample_rate_hz=FS, fmt=fmt, kinds=("EPC",), until=(starts[1] + starts[2]) // 2)
    assert [r.epc_hex for r in early] == epcs[:2]
    assert [r.start_exact for r in early] == [r.start_exact for r in every[:2]]

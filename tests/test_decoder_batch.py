"""The batched decoder's shortcuts: CRC-16 of many rows at once, windows decoded together, hard decisions first."""

from __future__ import annotations

import numpy as np

from polo.sdr.gen2.batch import decode_windows
from polo.sdr.gen2.crc import crc16, crc16_ok, crc16_ok_rows, hex_to_bits, int_to_bits
from polo.sdr.gen2.tag_encoding import ReplyFormat, reply_waveform

FS = 2e6
FMT = ReplyFormat(blf_hz=250e3, m=4, trext=False)


def _epc_reply(epc: str) -> np.ndarray:
    bits = hex_to_bits(epc)
    body = np.concatenate([int_to_bits((bits.size // 16) << 11, 16), bits])
    return np.concatenate([body, int_to_bits(crc16(body), 16)])


def test_crc16_rows_matches_crc16_ok() -> None:
    rng = np.random.default_rng(0)
    good = np.array([_epc_reply(f"{rng.integers(0, 2**48):012X}{rng.integers(0, 2**48):012X}") for _ in range(20)])
    flipped = good.copy()
    flipped[np.arange(10), rng.integers(0, good.shape[1], 10)] ^= 1
    noise = rng.integers(0, 2, good.shape).astype(np.uint8)
    for rows in (good, flipped, noise):
        assert crc16_ok_rows(rows).tolist() == [crc16_ok(b) for b in rows]
    assert crc16_ok_rows(good).all()
    assert not crc16_ok_rows(flipped[:10]).any()


def _windows(n: int, seed: int) -> tuple[list[np.ndarray], list[str]]:
    rng = np.random.default_rng(seed)
    windows, epcs = [], []
    for _ in range(n):
        epc = f"{rng.integers(0, 2**48):012X}{rng.integers(0, 2**48):012X}"
        wave = reply_waveform(
            _epc_reply(epc), blf_hz=FMT.blf_hz * rng.uniform(0.97, 1.03), m=FMT.m, trext=False, sample_rate_hz=FS,
            time_offset_s=-rng.uniform(0, 1) / FS,
        )
        lead, tail = int(rng.integers(60, 120)), int(rng.integers(150, 250))
        x = np.zeros(lead + wave.size + tail, dtype=np.complex64)
        x[lead : lead + wave.size] = 0.05 * np.exp(1j * rng.uniform(0, 2 * np.pi)) * wave
        x += 0.3 + 0.01 * (rng.standard_normal(x.size) + 1j * rng.standard_normal(x.size))
        windows.append(x.astype(np.complex64))
        epcs.append(epc)
    return windows, epcs


def test_a_window_decodes_alone_as_beside_others() -> None:
    windows, epcs = _windows(9, seed=1)
    kw = dict(fmt=FMT, sample_rate_hz=FS, with_amplitude=False)
    together = decode_windows(windows, **kw)
    for w, a, epc in zip(windows, together, epcs, strict=True):
        b = decode_windows([w], **kw)[0]
        assert a is not None and b is not None
        assert a.kind == b.kind == "EPC" and a.crc_ok and b.crc_ok
        assert np.array_equal(a.bits, b.bits) and np.array_equal(a.bits, _epc_reply(epc))
        # Alone, the window's FFT is shorter: the clock's line falls between other bins, nothing more.
        assert abs(a.start - b.start) < 0.05 and abs(a.chip_samples - b.chip_samples) < 1e-3

"""Shortcuts of the decoder's hot path that must give what the plain numpy operations give."""

from __future__ import annotations

import numpy as np
import pytest

from polo.sdr.gen2.batch import decode_windows
from polo.sdr.gen2.chips import block_any, moving_sum, order_statistics
from polo.sdr.gen2.crc import bits_to_hex, crc16, hex_to_bits, int_to_bits
from polo.sdr.gen2.tag_encoding import ReplyFormat, reply_waveform

FS = 2e6
FMT = ReplyFormat(blf_hz=250e3, m=4, trext=False)


@pytest.mark.parametrize("n", [1, 2, 3, 100, 2048, 5001, 70000])
def test_order_statistics_match_partition(n: int) -> None:
    rng = np.random.default_rng(n)
    for a in (rng.exponential(size=n).astype(np.float32), rng.integers(0, 3, n).astype(np.float64)):
        low = int(0.05 * (n - 1))
        for ranks in ([0], [n - 1], [(n - 1) // 2, n // 2], [low, min(low + 1, n - 1)]):
            assert np.array_equal(order_statistics(a, ranks), np.partition(a, ranks)[ranks])


def test_order_statistics_fall_back_when_the_sample_misses() -> None:
    # A period equal to the sample's stride: the sample sees one value only, and its bracket misses.
    a = np.tile(np.arange(10.0), 2048)
    for ranks in ([a.size // 2 - 1, a.size // 2], [5], [a.size - 1]):
        assert np.array_equal(order_statistics(a, ranks), np.partition(a, ranks)[ranks])


@pytest.mark.parametrize("d", [1, 2, 3, 4, 8, 16])
def test_block_any_matches_reshape(d: int) -> None:
    rng = np.random.default_rng(d)
    mask = rng.random(1003) < 0.05
    for m in (mask, mask[1:], mask[::2]):
        n = m.size // d * d
        expected = m[:n].reshape(-1, d).any(axis=1) if d > 1 else m
        assert np.array_equal(block_any(m, d), expected)


def test_bits_to_hex_rejects_non_bits() -> None:
    assert bits_to_hex(hex_to_bits("E2003412BEEF")) == "E2003412BEEF"
    with pytest.raises(ValueError):
        bits_to_hex(np.array([0, 1, 2, 0], dtype=np.uint8))


def test_reply_late_in_its_window_is_found() -> None:
    # The preamble is looked for in a window's first lags first; a reply that starts later still decodes.
    rng = np.random.default_rng(3)
    bits = hex_to_bits("3000E2003412BEEF00001234")
    body = np.concatenate([int_to_bits((bits.size // 16) << 11, 16), bits])
    reply = np.concatenate([body, int_to_bits(crc16(body), 16)])
    wave = reply_waveform(reply, blf_hz=FMT.blf_hz, m=FMT.m, trext=False, sample_rate_hz=FS)
    windows = []
    for lead in (80, 2000):
        x = np.zeros(lead + wave.size + 200, dtype=np.complex64)
        x[lead : lead + wave.size] = 0.05 * wave
        x += 0.3 + 0.002 * (rng.standard_normal(x.size) + 1j * rng.standard_normal(x.size))
        windows.append(x)
    for lead, found in zip((80, 2000), decode_windows(windows, fmt=FMT, sample_rate_hz=FS), strict=True):
        assert found is not None and found.crc_ok and np.array_equal(found.bits, reply)
        assert abs(found.start - lead) < 0.5


@pytest.mark.parametrize("width", [1, 2, 3, 16, 17, 100, 5000])
def test_moving_sum_matches_running_sum(width: int) -> None:
    rng = np.random.default_rng(width)
    for x in (rng.standard_normal(1001), rng.standard_normal((300, 3)), rng.standard_normal(7) + 1j):
        c = np.concatenate([np.zeros((1,) + x.shape[1:], dtype=x.dtype), np.cumsum(x, axis=0)])
        expected = c[1:] - c[np.maximum(np.arange(1, x.shape[0] + 1) - width, 0)]
        assert np.allclose(moving_sum(x, width), expected, rtol=0, atol=1e-12)
        assert np.allclose(moving_sum(x.copy(), width, overwrite=True), expected, rtol=0, atol=1e-12)


def test_moving_sum_keeps_small_values_in_single_precision() -> None:
    # Quiet stretches after loud ones: a running sum in float32 would lose them against its total.
    x = np.concatenate([np.full(100000, 1e3), np.full(1000, 1e-3)]).astype(np.float32)
    assert np.allclose(moving_sum(x, 16)[-500:], 16e-3, rtol=1e-5)

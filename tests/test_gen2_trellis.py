"""The batched Viterbi is the maximum-likelihood sequence; the symbol rule agrees on clean data."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from polo.sdr.gen2.chips import half_symbol_sums
from polo.sdr.gen2.tag_encoding import preamble_chips, reply_chips
from polo.sdr.gen2.trellis import hard_bits, initial_state, viterbi_rows


def halves(bits: np.ndarray, m: int, trext: bool) -> tuple[np.ndarray, int]:
    chips = reply_chips(bits, m=m, trext=trext).astype(np.float64)
    n_pre = preamble_chips(m=m, trext=trext).size
    u = half_symbol_sums(chips, m)
    return u[n_pre // (2 * m) :], initial_state(float(u[n_pre // (2 * m) - 1, 1]))


@pytest.mark.parametrize("m", [1, 2, 4, 8])
def test_viterbi_is_brute_force_ml(m: int) -> None:
    rng = np.random.default_rng(m)
    n = 7
    u = rng.normal(0, 2.0, (6, n, 2))
    _, state0 = halves(np.zeros(0, np.uint8), m, False)
    got = viterbi_rows(u, m, state0)
    for row, bits in zip(u, got, strict=True):
        # score every bit sequence by correlating its half levels with the row
        best = max(
            itertools.product((0, 1), repeat=n),
            key=lambda seq: float(np.sum(halves(np.array(seq, np.uint8), m, False)[0][:n] * row)),
        )
        assert tuple(bits.tolist()) == best


@pytest.mark.parametrize("m,trext", [(1, False), (2, True), (4, False), (8, True)])
def test_clean_halves_decode_exactly(m: int, trext: bool) -> None:
    bits = np.random.default_rng(3).integers(0, 2, 64).astype(np.uint8)
    u, state0 = halves(bits, m, trext)
    assert np.array_equal(viterbi_rows(u[None], m, state0)[0][:64], bits)
    assert np.array_equal(hard_bits(u, m)[:64], bits)


def test_viterbi_beats_symbol_rule_in_noise() -> None:
    rng = np.random.default_rng(9)
    bits = rng.integers(0, 2, (40, 64)).astype(np.uint8)
    rows = [halves(b, 4, False) for b in bits]
    u = np.stack([r[0] for r in rows]) + rng.normal(0, 4.0, (40, 65, 2))
    ml = (viterbi_rows(u, 4, rows[0][1])[:, :64] != bits).sum()
    rule = sum(int((hard_bits(x, 4)[:64] != b).sum()) for x, b in zip(u, bits, strict=True))
    assert ml < rule

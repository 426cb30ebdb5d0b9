"""Symbol decisions for FM0 and Miller-M from half-symbol values.

The input is one value per half symbol, ``u`` of shape (n_symbols, 2): the chip integrals (FM0) or their
correlation with the subcarrier (Miller), so u ~ A x (baseband level) + noise. Two deciders:
:func:`viterbi_rows` (maximum-likelihood sequence over the encoder's state machine, soft values, many
replies at once) and :func:`hard_bits` (symbol-by-symbol sign rule, the code's differential property).
"""

from __future__ import annotations

import numpy as np

# State index = 2 * (last half level > 0) + last bit. For each state and bit: (first half, second half)
# levels relative to the state's level, and the next state.


def _tables(m: int) -> tuple[np.ndarray, np.ndarray]:
    out = np.zeros((4, 2, 2))
    nxt = np.zeros((4, 2), dtype=np.int64)
    for state in range(4):
        level = 1.0 if state >= 2 else -1.0
        last_bit = state % 2
        for bit in (0, 1):
            if m == 1:
                halves = (-level, -level) if bit else (-level, level)
            elif bit:
                halves = (level, -level)
            else:
                s = -1.0 if last_bit == 0 else 1.0
                halves = (s * level, s * level)
            out[state, bit] = halves
            nxt[state, bit] = 2 * int(halves[1] > 0) + bit
    return out, nxt


_TABLES = {m: _tables(m) for m in (1, 2, 4, 8)}


def initial_state(last_level: float) -> int:
    """State after the preamble: its last half level, last bit 1 (both preambles end with a 1)."""
    return 2 * int(last_level > 0) + 1


def hard_bits(u: np.ndarray, m: int) -> np.ndarray:
    """Symbol-by-symbol decision: Miller data-1 inverts mid symbol; FM0 data-1 does not."""
    same = np.sign(u[:, 0]) == np.sign(u[:, 1])
    return (same if m == 1 else ~same).astype(np.uint8)


def _incoming(m: int) -> np.ndarray:
    """For each next state, the two (state, bit) pairs (as 2 * state + bit) that lead to it: (4, 2)."""
    nxt = _TABLES[m][1].ravel()
    return np.array([np.flatnonzero(nxt == t) for t in range(4)])


_INCOMING = {m: _incoming(m) for m in (1, 2, 4, 8)}


def transition_tables(m: int) -> tuple[np.ndarray, np.ndarray]:
    """The trellis as (half levels (8, 2), source state (8,)) of its transitions: transitions j and 4 + j are the
    first and the second into state j (every state has exactly two predecessors)."""
    pairs = _INCOMING[m].T.ravel()
    return _TABLES[m][0].reshape(8, 2)[pairs], pairs >> 1


def viterbi_rows(u: np.ndarray, m: int, start_state: int) -> np.ndarray:
    """ML bit sequences for rows of half-symbol values u (G, n, 2) from a known start state: (G, n).

    The add-compare-select runs once per symbol over all rows (every state has exactly two
    predecessors), so the Python loop is over symbols, not over replies. A state's low bit is the bit
    that led to it, so the trace back only follows predecessors.
    """
    g, n, _ = u.shape
    # States run along the first axis, rows along the last, so every step works on contiguous blocks.
    levels, source = transition_tables(m)
    branch = levels @ np.ascontiguousarray(u.transpose(1, 2, 0))
    metric = np.full((4, g), -np.inf)
    metric[start_state] = 0.0
    take = np.empty((n, 4, g), dtype=bool)
    for k in range(n):
        cand = metric.take(source, axis=0)
        cand += branch[k]
        np.greater(cand[4:], cand[:4], out=take[k])
        np.maximum(cand[:4], cand[4:], out=metric)
    # Predecessors as flat indices into (4, G), so each step back is one gather.
    rows = np.arange(g)
    back = np.where(take, source[4:, None], source[:4, None]) * g + rows
    state = np.argmax(metric, axis=0) * g + rows
    path = np.empty((n, g), dtype=np.int64)
    for k in range(n - 1, -1, -1):
        path[k] = state
        state = back[k].take(state)
    return ((path.T // g) & 1).astype(np.uint8)

"""Tag-to-reader encoding: FM0 and Miller-M backscatter (Gen2 section 6.3.1.3).

Both codes are built on *chips* of half a BLF period, 1 / (2 BLF): an FM0 symbol is 2 chips, a Miller-M
symbol is 2M chips (M subcarrier cycles). Chip values are the tag's two reflection states, +1 / -1; the
overall sign is arbitrary (the receiver sees it times an unknown complex channel).

- FM0: the level inverts at every symbol boundary; data-0 adds an inversion mid-symbol. Preamble
  1 0 1 0 v 1 (v: the violation, no inversion), after 12 data-0 of pilot when TRext = 1.
- Miller-M: baseband Miller (data-1: inversion mid-symbol; inversion at the boundary between two data-0)
  times a square subcarrier of M cycles per symbol. Preamble: pilot of 4 (TRext = 0) or 16 (TRext = 1)
  symbols of plain subcarrier, then 0 1 0 1 1 1, the first 0 continuing the pilot.
- Both end with a dummy data-1.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from polo.errors import PoloError

FM0_PREAMBLE_CHIPS = np.array([1, 1, -1, 1, -1, -1, 1, -1, -1, -1, 1, 1], dtype=np.int8)
MILLER_PREAMBLE_BITS = np.array([0, 1, 0, 1, 1, 1], dtype=np.uint8)


class TagEncodingError(PoloError):
    """Tag reply parameters outside the Gen2 ranges."""


# The shortest EPC reply a tag sends: PC, one EPC word, CRC-16.
SHORTEST_EPC_BITS = 48

@dataclass(frozen=True)
class ReplyFormat:
    """How a tag answers: BLF (40-640 kHz), m (1 = FM0, 2/4/8 = Miller-M) and the pilot (TRext)."""

    blf_hz: float
    m: int = 1
    trext: bool = False

    def __post_init__(self) -> None:
        if self.m not in (1, 2, 4, 8):
            raise TagEncodingError(f"m={self.m} is not a Gen2 tag encoding: use 1 (FM0), 2, 4 or 8")
        if not 30e3 <= self.blf_hz <= 700e3:
            raise TagEncodingError(f"blf_hz={self.blf_hz:g} is outside Gen2's 40-640 kHz")

    @property
    def chips_per_symbol(self) -> int:
        return 2 * self.m

    @property
    def chip_s(self) -> float:
        return 0.5 / self.blf_hz

    @property
    def symbol_s(self) -> float:
        return self.m / self.blf_hz

    @property
    def preamble_symbols(self) -> int:
        """Symbols before the data: pilot plus the 6-symbol preamble."""
        if self.m == 1:
            return 6 + (12 if self.trext else 0)
        return 6 + (16 if self.trext else 4)

    def reply_s(self, n_bits: int) -> float:
        """Duration of a reply of ``n_bits`` data bits: preamble, data, dummy 1."""
        return (self.preamble_symbols + n_bits + 1) * self.symbol_s

    @property
    def name(self) -> str:
        return "FM0" if self.m == 1 else f"Miller-{self.m}"


def _half_levels(data: np.ndarray, m: int, last_level: int) -> np.ndarray:
    """Level (+1/-1, int8) of each half symbol of rows of bits (B, n) after a half at ``last_level``.

    FM0 inverts at every symbol boundary and, for data-0, mid symbol. Miller inverts mid symbol for data-1
    and at the boundary between two data-0; the bit before the rows counts as a 1 (both preambles end
    with one, and the pilot is plain subcarrier).
    """
    b, n = data.shape
    flips = np.empty((b, n, 2), dtype=bool)
    if m == 1:
        flips[:, :, 0] = True
        flips[:, :, 1] = ~data
    else:
        flips[:, 0, 0] = False
        flips[:, 1:, 0] = ~data[:, 1:] & ~data[:, :-1]
        flips[:, :, 1] = data
    parity = np.logical_xor.accumulate(flips.reshape(b, 2 * n), axis=1)
    return np.where(parity, -last_level, last_level).astype(np.int8)


_HALF_CHIPS = {m: np.tile(np.array([1, -1], dtype=np.int8), m // 2) for m in (2, 4, 8)}


def _subcarrier(halves: np.ndarray, m: int) -> np.ndarray:
    """Chips from half-symbol levels: FM0 chips are the halves; Miller-M multiplies M subcarrier chips."""
    if m == 1:
        return halves
    return (halves[:, :, None] * _HALF_CHIPS[m]).reshape(halves.shape[0], -1)


@lru_cache(maxsize=16)
def _lead(m: int, trext: bool) -> tuple[np.ndarray, int]:
    """(chips of pilot + preamble, level of their last half symbol), per format."""
    if m == 1:
        pilot = np.tile(np.array([1, -1], dtype=np.int8), 12 if trext else 0)
        return np.concatenate([pilot, FM0_PREAMBLE_CHIPS]), int(FM0_PREAMBLE_CHIPS[-1])
    if m not in (2, 4, 8):
        raise TagEncodingError(f"m={m} is not a Gen2 tag encoding: use 1 (FM0), 2, 4 or 8")
    pilot = np.ones((1, 2 * (16 if trext else 4)), dtype=np.int8)
    preamble = _half_levels(MILLER_PREAMBLE_BITS[None, :].astype(bool), m, 1)
    halves = np.concatenate([pilot, preamble], axis=1)
    return _subcarrier(halves, m)[0], int(halves[0, -1])


def reply_chips_rows(bits: np.ndarray, *, m: int, trext: bool) -> np.ndarray:
    """:func:`reply_chips` of every row of ``bits`` (B, n): shape (B, chips), int8."""
    rows = np.atleast_2d(np.asarray(bits))
    lead, last = _lead(m, trext)
    data = np.ones((rows.shape[0], rows.shape[1] + 1), dtype=bool)
    data[:, :-1] = rows != 0
    tail = _subcarrier(_half_levels(data, m, last), m)
    out = np.empty((rows.shape[0], lead.size + tail.shape[1]), dtype=np.int8)
    out[:, : lead.size] = lead
    out[:, lead.size :] = tail
    return out


def reply_chips(bits: np.ndarray, *, m: int, trext: bool) -> np.ndarray:
    """Chip sequence (int8, +1/-1, one per 1/(2 BLF)) of a whole reply: pilot, preamble, bits, dummy 1."""
    return reply_chips_rows(np.asarray(bits).reshape(1, -1), m=m, trext=trext)[0]


@lru_cache(maxsize=16)
def preamble_chips(*, m: int, trext: bool) -> np.ndarray:
    """Chips of the pilot and preamble only (the synchronisation template; read-only, cached)."""
    chips = _lead(m, trext)[0].copy()
    chips.flags.writeable = False
    return chips


def reply_waveform(
    bits: np.ndarray,
    *,
    blf_hz: float,
    m: int,
    trext: bool,
    sample_rate_hz: float,
    time_offset_s: float = 0.0,
) -> np.ndarray:
    """The tag's reflection state (+1/-1, float64) sampled at ``sample_rate_hz``.

    Sample k is at time k / fs + ``time_offset_s`` after the reply's first edge; the array covers the whole
    reply, pilot/preamble through the dummy 1. A tag's BLF error is modelled by passing the actual BLF.
    """
    return reply_waveforms([bits], blf_hz=[blf_hz], m=m, trext=trext, sample_rate_hz=sample_rate_hz,
                           time_offset_s=[time_offset_s])[0]


def reply_waveforms(
    bits: list[np.ndarray],
    *,
    blf_hz: list[float],
    m: int,
    trext: bool,
    sample_rate_hz: float,
    time_offset_s: list[float],
) -> list[np.ndarray]:
    """:func:`reply_waveform` of many replies (replies of one length are encoded together; each group's
    waveforms are views of one array, held in one repeat).

    Parameters
    ----------
    bits : list of ndarray, uint8, shape (n_bits_i,)
        Each reply's data bits (without the dummy 1).
    blf_hz : list of float
        Each reply's actual BLF, in Hz (a tag's BLF error included).
    m : int
        1 (FM0) or 2, 4, 8 (Miller-M).
    trext : bool
        The long pilot.
    sample_rate_hz : float
        The rate to sample at, in Hz.
    time_offset_s : list of float
        Each reply's time of its sample 0 after its first edge, in seconds.

    Returns
    -------
    list of ndarray, float64, shape (n_samples_i,)
        Each reply's reflection state (+1/-1), pilot through the dummy 1.
    """
    out: list[np.ndarray] = [np.zeros(0)] * len(bits)
    for same, chips, edges, n in _encoded_groups(bits, blf_hz, m, trext, sample_rate_hz, time_offset_s):
        flat = np.repeat(chips.ravel(), np.diff(edges, axis=1).ravel())
        for i, w in zip(same, np.split(flat, np.cumsum(n)[:-1]), strict=True):
            out[i] = w
    return out


def reply_steps(
    bits: list[np.ndarray],
    *,
    blf_hz: list[float],
    m: int,
    trext: bool,
    sample_rate_hz: float,
    time_offset_s: list[float],
) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """:func:`reply_waveforms` as steps, never sampled: per reply (first sample of each chip, the chip's level,
    the waveform's length in samples); chip j holds from its first sample to the next chip's."""
    out: list[tuple[np.ndarray, np.ndarray, int]] = [(np.zeros(0, dtype=np.int64), np.zeros(0), 0)] * len(bits)
    for same, chips, edges, n in _encoded_groups(bits, blf_hz, m, trext, sample_rate_hz, time_offset_s):
        for r, i in enumerate(same):
            out[i] = (edges[r, :-1], chips[r], int(n[r]))
    return out


def _encoded_groups(bits: list[np.ndarray], blf_hz: list[float], m: int, trext: bool, sample_rate_hz: float,
                    time_offset_s: list[float]) -> Iterator[tuple[list[int], np.ndarray, np.ndarray, np.ndarray]]:
    """The replies grouped by length: (their indices, chips (R, C) as float64, :func:`_chip_edges`)."""
    for blf in blf_hz:
        if not 30e3 <= blf <= 700e3:
            raise TagEncodingError(f"blf_hz={blf:g} is outside Gen2's 40-640 kHz")
    rows = [np.asarray(b).reshape(-1) for b in bits]
    for size in {r.size for r in rows}:
        same = [i for i, r in enumerate(rows) if r.size == size]
        chips = reply_chips_rows(np.stack([rows[i] for i in same]), m=m, trext=trext).astype(np.float64)
        edges, n = _chip_edges(chips, np.array([blf_hz[i] for i in same], dtype=np.float64),
                               np.array([time_offset_s[i] for i in same], dtype=np.float64), sample_rate_hz)
        yield same, chips, edges, n


def _chip_edges(chips: np.ndarray, blf_hz: np.ndarray, offset_s: np.ndarray,
                sample_rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """(R, C + 1) first sample of each chip of the rows of chips (R, C) and each row's end, and the rows'
    lengths: sample k (at k / fs + offset) is in chip floor(2 BLF t), clipped to the reply (samples before
    its first edge, for a negative offset, take chip 0)."""
    duration_s = chips.shape[1] * 0.5 / blf_hz - offset_s
    n = np.maximum(np.ceil(duration_s * sample_rate_hz - 1e-9).astype(np.int64), 0)
    step = 2.0 * blf_hz / sample_rate_hz
    # The first sample of chip j is the first k with k step + 2 BLF offset >= j.
    first = np.ceil((np.arange(1, chips.shape[1])[None, :] - (2.0 * blf_hz * offset_s)[:, None])
                    / step[:, None]).astype(np.int64)
    edges = np.concatenate([np.zeros((chips.shape[0], 1), dtype=np.int64), first, n[:, None]], axis=1)
    return np.clip(edges, 0, n[:, None]), n


"""EPC Gen2 CRC-5 and CRC-16 (EPC UHF Gen2 air interface, section 6.3.1.5 and Annex F).

CRC-5: polynomial x^5 + x^3 + 1, preset 01001, no final inversion; it protects the Query command.
Check value (reveng catalogue "CRC-5/EPC-C1G2") over the ASCII bits of "123456789": 0x00.
CRC-16: CRC-CCITT polynomial x^16 + x^12 + x^5 + 1, preset 0xFFFF, ones' complement of the remainder
(reveng "CRC-16/GENIBUS", alias "CRC-16/EPC"); check value over "123456789": 0xD64E. Running it over the
data followed by its transmitted CRC-16 leaves the residue 0x1D0F (Gen2 Annex F).

Bits are numpy uint8 arrays of 0/1, most significant (first transmitted) bit first.
"""

from __future__ import annotations

from functools import cache

import numpy as np

CRC5_PRESET = 0b01001
CRC5_POLY = 0b01001  # x^3 + 1 without the x^5 term
CRC16_PRESET = 0xFFFF
CRC16_POLY = 0x1021
CRC16_RESIDUE = 0x1D0F


def _as_bits(bits: np.ndarray) -> np.ndarray:
    arr = np.asarray(bits, dtype=np.uint8).ravel()
    # A byte left after deleting the 0s and 1s is a bad bit: cheaper than a reduction on a short array.
    if arr.tobytes().translate(None, b"\x00\x01"):
        raise ValueError("bits must be 0 or 1")
    return arr


def _crc_register(bits: np.ndarray, width: int, poly: int, preset: int) -> int:
    # Bitwise register: commands and replies are at most a few hundred bits, so a table buys nothing.
    top = 1 << (width - 1)
    mask = (1 << width) - 1
    reg = preset
    for bit in _as_bits(bits).tolist():
        feedback = bool(reg & top) ^ bool(bit)
        reg = (reg << 1) & mask
        if feedback:
            reg ^= poly
    return reg


def crc5(bits: np.ndarray) -> int:
    """Gen2 CRC-5 of ``bits`` (the 17 leading bits of a Query), as a 5-bit integer."""
    return _crc_register(bits, 5, CRC5_POLY, CRC5_PRESET)


def _crc16_table() -> list[int]:
    table = []
    for byte in range(256):
        reg = byte << 8
        for _ in range(8):
            reg = ((reg << 1) ^ CRC16_POLY) & 0xFFFF if reg & 0x8000 else (reg << 1) & 0xFFFF
        table.append(reg)
    return table


_CRC16_TABLE = _crc16_table()


def _crc16_register(bits: np.ndarray) -> int:
    """The CRC-16 register after ``bits``: a byte at a time by table, leftover bits one by one."""
    arr = _as_bits(bits)
    whole = arr.size - arr.size % 8
    reg = CRC16_PRESET
    for byte in np.packbits(arr[:whole]).tolist():
        reg = ((reg << 8) & 0xFFFF) ^ _CRC16_TABLE[(reg >> 8) ^ byte]
    for bit in arr[whole:].tolist():
        feedback = bool(reg & 0x8000) ^ bool(bit)
        reg = (reg << 1) & 0xFFFF
        if feedback:
            reg ^= CRC16_POLY
    return reg


def crc16(bits: np.ndarray) -> int:
    """Gen2 CRC-16 of ``bits`` as transmitted: ones' complement of the CCITT register, preset 0xFFFF."""
    return _crc16_register(bits) ^ 0xFFFF


def crc5_ok(bits_with_crc: np.ndarray) -> bool:
    """True if the last 5 bits are the CRC-5 of the bits before them (the register ends at zero)."""
    return _crc_register(bits_with_crc, 5, CRC5_POLY, CRC5_PRESET) == 0


def crc16_ok(bits_with_crc: np.ndarray) -> bool:
    """True if the last 16 bits are the CRC-16 of the bits before them (Gen2 residue 0x1D0F)."""
    return _crc16_register(bits_with_crc) == CRC16_RESIDUE


@cache
def _crc16_affine(n_bits: int) -> tuple[np.ndarray, np.ndarray]:
    """The CRC-16 as an affine map over GF(2) of ``n_bits`` bits (Gen2 Annex F): (n_bits, 16) rows, one
    per input bit, and the 16 bits an intact reply (data + its CRC-16) gives."""
    unit = np.eye(n_bits, dtype=np.uint8)
    zero = crc16(np.zeros(n_bits, dtype=np.uint8))
    bit = 1 << np.arange(15, -1, -1)
    rows = np.array([crc16(e) ^ zero for e in unit])[:, None] & bit
    target = ((CRC16_RESIDUE ^ 0xFFFF ^ zero) & bit) != 0
    return (rows != 0).astype(np.float64), target


def crc16_ok_rows(bits: np.ndarray) -> np.ndarray:
    """:func:`crc16_ok` of every row of ``bits`` (G, n), by one matrix product."""
    rows, target = _crc16_affine(bits.shape[1])
    return np.all((bits @ rows) % 2 == target, axis=1)


def int_to_bits(value: int, width: int) -> np.ndarray:
    """``width`` bits of ``value``, most significant first, as uint8."""
    if value < 0 or value >= 1 << width:
        raise ValueError(f"{value} does not fit in {width} bits")
    return ((value >> np.arange(width - 1, -1, -1)) & 1).astype(np.uint8)


def bits_to_int(bits: np.ndarray) -> int:
    """Integer of ``bits``, most significant first."""
    out = 0
    for bit in _as_bits(bits).tolist():
        out = (out << 1) | bit
    return out


def bytes_to_bits(data: bytes) -> np.ndarray:
    """Bits of ``data``, each byte most significant bit first."""
    return np.unpackbits(np.frombuffer(data, dtype=np.uint8))


def bits_to_hex(bits: np.ndarray) -> str:
    """Upper-case hex of ``bits`` (length a multiple of 4), most significant first."""
    arr = _as_bits(bits)
    if arr.size % 4:
        raise ValueError("bit count must be a multiple of 4 for hex")
    # Whole bytes through packbits; a last odd nibble on its own.
    whole = arr.size - arr.size % 8
    text = np.packbits(arr[:whole]).tobytes().hex().upper()
    return text + (f"{int(arr[whole:] @ np.array([8, 4, 2, 1])):X}" if whole < arr.size else "")


def hex_to_bits(text: str) -> np.ndarray:
    """Bits of a hex string, 4 per digit."""
    return np.concatenate([int_to_bits(int(c, 16), 4) for c in text]) if text else np.zeros(0, np.uint8)

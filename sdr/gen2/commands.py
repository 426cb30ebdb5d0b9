"""EPC Gen2 reader commands as bits (Gen2 section 6.3.2.12: Select, Query, QueryAdjust, QueryRep, ACK, NAK).

Each command is a frozen dataclass with ``to_bits()`` (the bits the reader sends, CRC included) and
``from_bits(bits) -> (command, crc_ok)``. ``parse_command`` recognises any of them from its prefix and
length (a Select's length follows from its own Length field). Field values follow the standard's meaning:
``dr`` is the divide ratio (8 or 64/3), ``m`` the number of subcarrier cycles per symbol (1 = FM0, 2, 4,
8 = Miller).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from polo.errors import PoloError
from polo.sdr.gen2.crc import bits_to_hex, bits_to_int, crc5, crc5_ok, crc16, crc16_ok, hex_to_bits, int_to_bits

DR_VALUES = (8.0, 64.0 / 3.0)
M_VALUES = (1, 2, 4, 8)


class CommandError(PoloError):
    """Bits that are not a valid reader command, or field values out of the standard's range."""


def _check_range(name: str, value: int, low: int, high: int) -> None:
    if not low <= value <= high:
        raise CommandError(f"{name}={value} is out of range: use {low}..{high}")


def _bits(bits: np.ndarray) -> np.ndarray:
    return np.asarray(bits, dtype=np.uint8).ravel()


@dataclass(frozen=True)
class Query:
    """Query: starts an inventory round (22 bits: 1000, DR, M, TRext, Sel, Session, Target, Q, CRC-5)."""

    dr: float = 8.0
    m: int = 1
    trext: bool = False
    sel: int = 0
    session: int = 0
    target: int = 0
    q: int = 0

    PREFIX: ClassVar[tuple[int, ...]] = (1, 0, 0, 0)
    N_BITS: ClassVar[int] = 22

    def __post_init__(self) -> None:
        if not any(abs(self.dr - v) < 1e-6 for v in DR_VALUES):
            raise CommandError(f"dr={self.dr} is not a Gen2 divide ratio: use 8 or 64/3")
        if self.m not in M_VALUES:
            raise CommandError(f"m={self.m} is not a Gen2 tag encoding: use 1 (FM0), 2, 4 or 8 (Miller)")
        _check_range("sel", self.sel, 0, 3)
        _check_range("session", self.session, 0, 3)
        _check_range("target", self.target, 0, 1)
        _check_range("q", self.q, 0, 15)

    @property
    def dr_bit(self) -> int:
        return 0 if abs(self.dr - 8.0) < 1e-6 else 1

    def payload_bits(self) -> np.ndarray:
        """The 17 bits the CRC-5 covers."""
        return np.concatenate(
            [
                np.array(self.PREFIX, dtype=np.uint8),
                int_to_bits(self.dr_bit, 1),
                int_to_bits(M_VALUES.index(self.m), 2),
                int_to_bits(int(self.trext), 1),
                int_to_bits(self.sel, 2),
                int_to_bits(self.session, 2),
                int_to_bits(self.target, 1),
                int_to_bits(self.q, 4),
            ]
        )

    def to_bits(self) -> np.ndarray:
        payload = self.payload_bits()
        return np.concatenate([payload, int_to_bits(crc5(payload), 5)])

    @classmethod
    def from_bits(cls, bits: np.ndarray) -> tuple[Query, bool]:
        b = _bits(bits)
        if b.size != cls.N_BITS or tuple(b[:4].tolist()) != cls.PREFIX:
            raise CommandError(f"not a Query: expected {cls.N_BITS} bits starting 1000, got {b.size}")
        cmd = cls(
            dr=DR_VALUES[int(b[4])],
            m=M_VALUES[bits_to_int(b[5:7])],
            trext=bool(b[7]),
            sel=bits_to_int(b[8:10]),
            session=bits_to_int(b[10:12]),
            target=int(b[12]),
            q=bits_to_int(b[13:17]),
        )
        return cmd, crc5_ok(b)


@dataclass(frozen=True)
class QueryRep:
    """QueryRep: next slot of the round (4 bits: 00, Session)."""

    session: int = 0

    PREFIX: ClassVar[tuple[int, ...]] = (0, 0)
    N_BITS: ClassVar[int] = 4

    def __post_init__(self) -> None:
        _check_range("session", self.session, 0, 3)

    def to_bits(self) -> np.ndarray:
        return np.concatenate([np.array(self.PREFIX, dtype=np.uint8), int_to_bits(self.session, 2)])

    @classmethod
    def from_bits(cls, bits: np.ndarray) -> tuple[QueryRep, bool]:
        b = _bits(bits)
        if b.size != cls.N_BITS or tuple(b[:2].tolist()) != cls.PREFIX:
            raise CommandError("not a QueryRep: expected 4 bits starting 00")
        return cls(session=bits_to_int(b[2:4])), True


@dataclass(frozen=True)
class QueryAdjust:
    """QueryAdjust: change Q (9 bits: 1001, Session, UpDn; UpDn 110 = Q+1, 000 = same, 011 = Q-1)."""

    session: int = 0
    updn: int = 0b000

    PREFIX: ClassVar[tuple[int, ...]] = (1, 0, 0, 1)
    N_BITS: ClassVar[int] = 9

    def __post_init__(self) -> None:
        _check_range("session", self.session, 0, 3)
        if self.updn not in (0b110, 0b000, 0b011):
            raise CommandError(f"updn={self.updn:03b} is not a Gen2 UpDn value: use 110, 000 or 011")

    def to_bits(self) -> np.ndarray:
        return np.concatenate(
            [np.array(self.PREFIX, dtype=np.uint8), int_to_bits(self.session, 2), int_to_bits(self.updn, 3)]
        )

    @classmethod
    def from_bits(cls, bits: np.ndarray) -> tuple[QueryAdjust, bool]:
        b = _bits(bits)
        if b.size != cls.N_BITS or tuple(b[:4].tolist()) != cls.PREFIX:
            raise CommandError("not a QueryAdjust: expected 9 bits starting 1001")
        updn = bits_to_int(b[6:9])
        if updn not in (0b110, 0b000, 0b011):
            return cls(session=bits_to_int(b[4:6])), False
        return cls(session=bits_to_int(b[4:6]), updn=updn), True


@dataclass(frozen=True)
class Ack:
    """ACK: acknowledges a tag's RN16 (18 bits: 01, RN16); the tag answers PC + EPC + CRC-16."""

    rn16: int = 0

    PREFIX: ClassVar[tuple[int, ...]] = (0, 1)
    N_BITS: ClassVar[int] = 18

    def __post_init__(self) -> None:
        _check_range("rn16", self.rn16, 0, 0xFFFF)

    def to_bits(self) -> np.ndarray:
        return np.concatenate([np.array(self.PREFIX, dtype=np.uint8), int_to_bits(self.rn16, 16)])

    @classmethod
    def from_bits(cls, bits: np.ndarray) -> tuple[Ack, bool]:
        b = _bits(bits)
        if b.size != cls.N_BITS or tuple(b[:2].tolist()) != cls.PREFIX:
            raise CommandError("not an ACK: expected 18 bits starting 01")
        return cls(rn16=bits_to_int(b[2:18])), True


@dataclass(frozen=True)
class Nak:
    """NAK: returns tags to arbitrate (8 bits: 11000000)."""

    PREFIX: ClassVar[tuple[int, ...]] = (1, 1, 0, 0, 0, 0, 0, 0)
    N_BITS: ClassVar[int] = 8

    def to_bits(self) -> np.ndarray:
        return np.array(self.PREFIX, dtype=np.uint8)

    @classmethod
    def from_bits(cls, bits: np.ndarray) -> tuple[Nak, bool]:
        b = _bits(bits)
        if b.size != cls.N_BITS or tuple(b.tolist()) != cls.PREFIX:
            raise CommandError("not a NAK: expected the 8 bits 11000000")
        return cls(), True


# Gen2 Table 6.29: Select's Target field (the four sessions' inventoried flags, or the SL flag).
# Gen2 memory banks; the EPC bank holds StoredCRC (bits 0x00-0x0F), PC (0x10-0x1F), then the EPC from 0x20.
MEMBANK_EPC = 1
EPC_POINTER_BITS = 0x20


def ebv_bits(value: int) -> np.ndarray:
    """An extensible bit vector (Gen2 Annex A): 7 value bits per 8-bit block, the block's first bit set
    when another block follows."""
    if value < 0:
        raise CommandError(f"an EBV holds non-negative values, not {value}")
    groups = []
    while True:
        groups.append(value & 0x7F)
        value >>= 7
        if not value:
            break
    groups.reverse()
    return np.concatenate([int_to_bits(((k < len(groups) - 1) << 7) | g, 8) for k, g in enumerate(groups)])


def read_ebv(bits: np.ndarray, start: int) -> tuple[int, int]:
    """(value, bits used) of the EBV beginning at ``start``."""
    value, at = 0, start
    while True:
        if at + 8 > bits.size:
            raise CommandError("an EBV runs past the end of the command")
        block = bits_to_int(bits[at : at + 8])
        value, at = (value << 7) | (block & 0x7F), at + 8
        if not block & 0x80:
            return value, at - start


@dataclass(frozen=True)
class Select:
    """Select (Gen2 6.3.2.12.1.1): 1010, Target (3), Action (3), MemBank (2), Pointer (EBV), Length (8),
    Mask, Truncate (1), CRC-16. It sets or clears the SL flag or a session's inventoried flag of the tags whose
    memory at ``pointer`` (a bit address in ``membank``) matches ``mask_hex`` / ``mask_bits`` (Table 6.30)."""

    target: int = 4
    action: int = 0
    membank: int = MEMBANK_EPC
    pointer: int = EPC_POINTER_BITS
    mask: tuple[int, ...] = ()
    truncate: bool = False

    PREFIX: ClassVar[tuple[int, ...]] = (1, 0, 1, 0)
    MIN_BITS: ClassVar[int] = 45

    def __post_init__(self) -> None:
        _check_range("target", self.target, 0, 4)
        _check_range("action", self.action, 0, 7)
        _check_range("membank", self.membank, 0, 3)
        _check_range("mask length", len(self.mask), 0, 255)
        if self.pointer < 0:
            raise CommandError(f"pointer={self.pointer} must be a non-negative bit address")
        if any(b not in (0, 1) for b in self.mask):
            raise CommandError("a Select mask is made of bits 0 and 1")

    @classmethod
    def epc(cls, epc_hex: str, *, target: int = 4, action: int = 0) -> Select:
        """A Select on a whole EPC (the EPC bank from bit 0x20), default: assert SL on it, deassert on others."""
        try:
            bits = hex_to_bits(epc_hex.strip())
        except ValueError:
            raise CommandError(f"EPC {epc_hex!r} is not hex: give it as hex digits, "
                               "e.g. E2801160600002084F2B0A01") from None
        return cls(target=target, action=action, mask=tuple(int(b) for b in bits))

    @property
    def mask_hex(self) -> str:
        return bits_to_hex(np.array(self.mask, dtype=np.uint8)) if len(self.mask) % 4 == 0 else ""

    def matches(self, memory_bits: np.ndarray) -> bool:
        """Whether a tag whose ``membank`` holds ``memory_bits`` matches (a mask past the memory's end does not)."""
        end = self.pointer + len(self.mask)
        return end <= memory_bits.size and bool(np.array_equal(memory_bits[self.pointer : end], self.mask))

    def payload_bits(self) -> np.ndarray:
        return np.concatenate([
            np.array(self.PREFIX, dtype=np.uint8), int_to_bits(self.target, 3), int_to_bits(self.action, 3),
            int_to_bits(self.membank, 2), ebv_bits(self.pointer), int_to_bits(len(self.mask), 8),
            np.array(self.mask, dtype=np.uint8), int_to_bits(int(self.truncate), 1),
        ])

    def to_bits(self) -> np.ndarray:
        payload = self.payload_bits()
        return np.concatenate([payload, int_to_bits(crc16(payload), 16)])

    @classmethod
    def length_of(cls, bits: np.ndarray) -> int | None:
        """The length the Select starting ``bits`` has by its own Pointer and Length fields (None: not one)."""
        b = _bits(bits)
        if b.size < cls.MIN_BITS or tuple(b[:4].tolist()) != cls.PREFIX:
            return None
        try:
            _, used = read_ebv(b, 12)
        except CommandError:
            return None
        at = 12 + used
        if at + 8 > b.size:
            return None
        return at + 8 + bits_to_int(b[at : at + 8]) + 1 + 16

    @classmethod
    def from_bits(cls, bits: np.ndarray) -> tuple[Select, bool]:
        b = _bits(bits)
        if cls.length_of(b) != b.size:
            raise CommandError(f"not a Select: expected 1010, the fields and a CRC-16, got {b.size} bits")
        pointer, used = read_ebv(b, 12)
        at = 12 + used
        length = bits_to_int(b[at : at + 8])
        mask = tuple(int(v) for v in b[at + 8 : at + 8 + length])
        cmd = cls(target=bits_to_int(b[4:7]), action=bits_to_int(b[7:10]), membank=bits_to_int(b[10:12]),
                  pointer=pointer, mask=mask, truncate=bool(b[at + 8 + length]))
        return cmd, crc16_ok(b)


Command = Select | Query | QueryRep | QueryAdjust | Ack | Nak
COMMAND_TYPES: tuple[type, ...] = (Query, QueryRep, QueryAdjust, Ack, Nak)


def command_name(cmd: Command) -> str:
    """The standard's name: "Select", "Query", "QueryRep", "QueryAdjust", "ACK", "NAK"."""
    return {Ack: "ACK", Nak: "NAK"}.get(type(cmd), type(cmd).__name__)


def parse_command(bits: np.ndarray) -> tuple[Command, bool] | None:
    """The command whose prefix and length match ``bits``, with its CRC verdict; None if none does."""
    b = _bits(bits)
    if Select.length_of(b) == b.size:
        return Select.from_bits(b)
    for kind in COMMAND_TYPES:
        prefix = kind.PREFIX  # type: ignore[attr-defined]
        if b.size == kind.N_BITS and tuple(b[: len(prefix)].tolist()) == prefix:  # type: ignore[attr-defined]
            try:
                return kind.from_bits(b)  # type: ignore[attr-defined]
            except CommandError:
                return None
    return None

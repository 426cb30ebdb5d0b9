"""Host side of the frame format in ``hw/protocol.toml``: CRC-16/CCITT-FALSE, COBS, request/reply."""

from __future__ import annotations

from dataclasses import dataclass

from polo.errors import DeviceError
from polo.link import constants as c


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection); ``crc16(b"123456789") == 0x29B1``."""
    crc = c.CRC_INIT
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ c.CRC_POLY) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def cobs_encode(raw: bytes) -> bytes:
    """COBS: no zero bytes in the output; the 0x00 delimiter is added by the caller."""
    out = bytearray()
    block = bytearray()
    for byte in raw:
        if byte == 0:
            out += bytes([len(block) + 1]) + block
            block.clear()
            continue
        block.append(byte)
        if len(block) == 254:
            out += b"\xff" + block
            block.clear()
    out += bytes([len(block) + 1]) + block
    return bytes(out)


def cobs_decode(encoded: bytes) -> bytes:
    """Inverse of :func:`cobs_encode`; raises ValueError on a malformed block."""
    out = bytearray()
    i = 0
    while i < len(encoded):
        code = encoded[i]
        if code == 0 or i + code > len(encoded):
            raise ValueError("malformed COBS block")
        block = encoded[i + 1 : i + code]
        if 0 in block:
            raise ValueError("zero inside a COBS block")
        out += block
        i += code
        if code != 0xFF and i < len(encoded):
            out.append(0)
    return bytes(out)


def encode_request(seq: int, command: int, payload: bytes = b"", version: int = c.PROTOCOL_VERSION) -> bytes:
    """A request frame ready for the wire, delimiter included."""
    raw = bytes([version, seq & 0xFF, command]) + payload
    raw += crc16(raw).to_bytes(2, "big")
    return cobs_encode(raw) + b"\x00"


@dataclass(frozen=True)
class Reply:
    version: int
    seq: int
    command: int
    status: int
    payload: bytes


def decode_reply(encoded: bytes) -> Reply:
    """Parse one reply frame (without its delimiter); raises DeviceError on garbage."""
    try:
        raw = cobs_decode(encoded)
    except ValueError:
        raise DeviceError("the board sent a malformed frame (COBS): is this our firmware at 9600 baud?") from None
    if len(raw) < 5 or crc16(raw) != 0:
        raise DeviceError("the board sent a frame with a bad CRC: check the cable and the baud rate (9600)")
    if not raw[2] & c.REPLY_FLAG or len(raw) < 6:
        raise DeviceError("the board sent a request, not a reply: is this our firmware?")
    return Reply(version=raw[0], seq=raw[1], command=raw[2] & ~c.REPLY_FLAG & 0xFF, status=raw[3], payload=raw[4:-2])

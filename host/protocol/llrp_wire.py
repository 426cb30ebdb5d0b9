"""LLRP's binary framing (EPCglobal LLRP 1.0.1, sections 4 and 15): the emulated reader's side, and the header and
parameter checks of the host's client.

sllurp's codec (`sllurp.llrp_proto`) is written for the client: it encodes the messages a client sends and
decodes the ones a reader sends, not the reverse (no decoder for ADD_ROSPEC's ROSpec, no encoder for
GET_READER_CAPABILITIES_RESPONSE or RO_ACCESS_REPORT), so the reader's side is framed here, by hand and
small: a message is a 10-byte header (3 reserved bits, version 3 bits, type 10 bits; length 32 bits; message
ID 32 bits) and a body; parameters are TLV (6 reserved bits, type 10 bits, length 16 bits, value), TV (one
set bit, type 7 bits, a value of a length fixed by the type) or custom (TLV type 1023, vendor PEN, subtype).
A parameter's value is its fixed fields followed by its sub-parameters.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass

from polo.errors import PoloError

VERSION = 1
HEADER = struct.Struct("!HII")
IMPINJ_PEN = 25882
CUSTOM = 1023

# Message types (LLRP 1.0.1 section 16).
MESSAGE_TYPES = {
    "GET_READER_CAPABILITIES": 1, "GET_READER_CONFIG": 2, "SET_READER_CONFIG": 3, "CLOSE_CONNECTION_RESPONSE": 4,
    "GET_READER_CAPABILITIES_RESPONSE": 11, "GET_READER_CONFIG_RESPONSE": 12, "SET_READER_CONFIG_RESPONSE": 13,
    "CLOSE_CONNECTION": 14, "ADD_ROSPEC": 20, "DELETE_ROSPEC": 21, "START_ROSPEC": 22, "STOP_ROSPEC": 23,
    "ENABLE_ROSPEC": 24, "DISABLE_ROSPEC": 25, "GET_ROSPECS": 26, "ADD_ROSPEC_RESPONSE": 30,
    "DELETE_ROSPEC_RESPONSE": 31, "START_ROSPEC_RESPONSE": 32, "STOP_ROSPEC_RESPONSE": 33,
    "ENABLE_ROSPEC_RESPONSE": 34, "DISABLE_ROSPEC_RESPONSE": 35, "GET_ROSPECS_RESPONSE": 36,
    "ADD_ACCESSSPEC": 40, "DELETE_ACCESSSPEC": 41, "ENABLE_ACCESSSPEC": 42, "DISABLE_ACCESSSPEC": 43,
    "ADD_ACCESSSPEC_RESPONSE": 50, "DELETE_ACCESSSPEC_RESPONSE": 51, "ENABLE_ACCESSSPEC_RESPONSE": 52,
    "DISABLE_ACCESSSPEC_RESPONSE": 53, "GET_REPORT": 60, "RO_ACCESS_REPORT": 61, "KEEPALIVE": 62,
    "READER_EVENT_NOTIFICATION": 63, "ENABLE_EVENTS_AND_REPORTS": 64, "KEEPALIVE_ACK": 72, "ERROR_MESSAGE": 100,
    "CUSTOM_MESSAGE": CUSTOM,
}
MESSAGE_NAMES = {v: k for k, v in MESSAGE_TYPES.items()}
# Impinj's custom messages (Octane LLRP): subtype of CUSTOM_MESSAGE.
IMPINJ_ENABLE_EXTENSIONS, IMPINJ_ENABLE_EXTENSIONS_RESPONSE = 21, 22

# Value lengths of the TV parameters (LLRP 1.0.1 section 16.2.7.3).
TV_LENGTHS = {1: 2, 2: 8, 3: 8, 4: 8, 5: 8, 6: 1, 7: 2, 8: 2, 9: 4, 10: 2, 11: 2, 12: 2, 13: 12, 14: 2, 15: 2,
              16: 4, 17: 2, 18: 4, 19: 2, 20: 2}

# Parameter types this reader reads or writes.
P = {
    "UTCTimestamp": 128, "GeneralDeviceCapabilities": 137, "ReceiveSensitivityTableEntry": 139,
    "PerAntennaAirProtocol": 140, "GPIOCapabilities": 141, "LLRPCapabilities": 142,
    "RegulatoryCapabilities": 143, "UHFBandCapabilities": 144, "TransmitPowerLevelTableEntry": 145,
    "FrequencyInformation": 146, "FrequencyHopTable": 147, "FixedFrequencyTable": 148, "ROSpec": 177,
    "ROBoundarySpec": 178, "ROSpecStartTrigger": 179, "ROSpecStopTrigger": 182, "AISpec": 183,
    "AISpecStopTrigger": 184, "InventoryParameterSpec": 186, "AntennaConfiguration": 222, "RFReceiver": 223,
    "RFTransmitter": 224, "ROReportSpec": 237, "TagReportContentSelector": 238, "TagReportData": 240,
    "EPCData": 241, "ReaderEventNotificationData": 246, "ConnectionAttemptEvent": 256, "LLRPStatus": 287,
    "C1G2LLRPCapabilities": 327, "UHFC1G2RFModeTable": 328, "UHFC1G2RFModeTableEntry": 329,
    "C1G2InventoryCommand": 330, "C1G2Filter": 331, "C1G2TagInventoryMask": 332,
    "C1G2TagInventoryStateAwareFilterAction": 333, "C1G2TagInventoryStateUnawareFilterAction": 334,
    "C1G2RFControl": 335, "C1G2SingulationControl": 336, "C1G2TagInventoryStateAwareSingulationAction": 337,
    "C1G2EPCMemorySelector": 348,
}
# Impinj custom parameter subtypes.
IMPINJ = {"ImpinjInventorySearchMode": 23, "ImpinjFixedFrequencyList": 26, "ImpinjTagReportContentSelector": 50,
          "ImpinjEnableRFPhaseAngle": 52, "ImpinjEnablePeakRSSI": 53, "ImpinjRFPhaseAngle": 56,
          "ImpinjPeakRSSI": 57}
# TV parameters of a tag report.
TV = {"AntennaID": 1, "FirstSeenTimestampUTC": 2, "LastSeenTimestampUTC": 4, "PeakRSSI": 6, "ChannelIndex": 7,
      "TagSeenCount": 8, "ROSpecID": 9, "EPC-96": 13}

# LLRPStatus codes (section 16.2.8.1).
M_SUCCESS, M_PARAMETER_ERROR, M_FIELD_ERROR, M_UNSUPPORTED_MESSAGE = 0, 100, 101, 109
M_UNSUPPORTED_PARAMETER, M_OUT_OF_RANGE, M_DEVICE_ERROR = 111, 301, 401


class WireError(PoloError):
    """Bytes that are not a well-formed LLRP message or parameter."""


@dataclass(frozen=True)
class Param:
    """One parameter: ``ptype`` (TLV or TV type; 1023 for custom, then ``vendor``/``subtype``), ``value``: its
    bytes after the header (for custom: after vendor and subtype)."""

    ptype: int
    value: bytes
    tv: bool = False
    vendor: int = 0
    subtype: int = 0

    def children(self, fixed: int) -> list[Param]:
        """The sub-parameters after ``fixed`` bytes of fields."""
        return list(parse_params(self.value[fixed:]))

    def is_(self, name: str) -> bool:
        if name in IMPINJ:
            return self.ptype == CUSTOM and self.vendor == IMPINJ_PEN and self.subtype == IMPINJ[name]
        return self.ptype == P.get(name, -1) and not self.tv


def parse_params(data: bytes) -> Iterator[Param]:
    """The TLV / TV / custom parameters in ``data``, in order; a truncated or unknown TV one is an error."""
    at = 0
    while at < len(data):
        first = data[at]
        if first & 0x80:
            ptype = first & 0x7F
            n = TV_LENGTHS.get(ptype)
            if n is None or at + 1 + n > len(data):
                raise WireError(f"TV parameter {ptype} at byte {at} is unknown or truncated")
            yield Param(ptype, data[at + 1 : at + 1 + n], tv=True)
            at += 1 + n
            continue
        if at + 4 > len(data):
            raise WireError(f"parameter header at byte {at} is truncated")
        ptype, length = struct.unpack_from("!HH", data, at)
        ptype &= 0x3FF
        if length < 4 or at + length > len(data):
            raise WireError(f"parameter {ptype} at byte {at} claims {length} bytes, {len(data) - at} left")
        value = data[at + 4 : at + length]
        if ptype == CUSTOM:
            if len(value) < 8:
                raise WireError(f"custom parameter at byte {at} is shorter than its vendor and subtype")
            vendor, subtype = struct.unpack_from("!II", value)
            yield Param(ptype, value[8:], vendor=vendor, subtype=subtype)
        else:
            yield Param(ptype, value)
        at += length


def find(params: list[Param], name: str) -> list[Param]:
    return [p for p in params if p.is_(name)]


def tlv(name: str, fields: bytes = b"", *children: bytes) -> bytes:
    body = fields + b"".join(children)
    return struct.pack("!HH", P[name], 4 + len(body)) + body


def impinj(name: str, fields: bytes = b"", *children: bytes) -> bytes:
    body = struct.pack("!II", IMPINJ_PEN, IMPINJ[name]) + fields + b"".join(children)
    return struct.pack("!HH", CUSTOM, 4 + len(body)) + body


def tv(name: str, fmt: str, value: int | bytes) -> bytes:
    return bytes([0x80 | TV[name]]) + struct.pack("!" + fmt, value)


def status(code: int = M_SUCCESS, text: str = "") -> bytes:
    raw = text.encode()
    return tlv("LLRPStatus", struct.pack("!HH", code, len(raw)) + raw)


def message(name: str, message_id: int, body: bytes = b"", *, subtype: int | None = None) -> bytes:
    """A whole message; a custom one (``subtype``) carries Impinj's PEN and the subtype before its body."""
    mtype = MESSAGE_TYPES[name]
    if subtype is not None:
        body = struct.pack("!IB", IMPINJ_PEN, subtype) + body
    return HEADER.pack((VERSION << 10) | mtype, HEADER.size + len(body), message_id) + body


@dataclass(frozen=True)
class Message:
    """A received message: its type name ("UNKNOWN_<n>" when not one of LLRP's), ID and body."""

    name: str
    message_id: int
    body: bytes
    subtype: int | None = None


def split_header(header: bytes) -> tuple[int, int, int]:
    """(type, total length, message ID) of a 10-byte header; a length below the header's is an error."""
    word, length, message_id = HEADER.unpack(header)
    if length < HEADER.size:
        raise WireError(f"message length {length} is shorter than LLRP's 10-byte header")
    return word & 0x3FF, length, message_id


def decode_message(mtype: int, message_id: int, body: bytes) -> Message:
    name = MESSAGE_NAMES.get(mtype, f"UNKNOWN_{mtype}")
    if mtype == CUSTOM:
        if len(body) < 5:
            raise WireError("custom message shorter than its vendor and subtype")
        vendor, subtype = struct.unpack_from("!IB", body)
        return Message(name, message_id, body[5:], subtype if vendor == IMPINJ_PEN else -1)
    return Message(name, message_id, body)

"""Host frame codec (polo.link.frame) against the definition's test vectors and the C core."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from polo.errors import DeviceError
from polo.link import constants as c
from polo.link.frame import cobs_decode, cobs_encode, crc16, decode_reply, encode_request


def test_crc_check_value():
    assert crc16(b"123456789") == c.CRC_CHECK


@pytest.mark.parametrize(
    ("raw", "encoded"),
    [
        (b"\x00", b"\x01\x01"),
        (b"\x00\x00", b"\x01\x01\x01"),
        (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
        (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
        (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255)) + b"\x01"),
    ],
)
def test_cobs_vectors(raw, encoded):
    assert cobs_encode(raw) == encoded
    assert cobs_decode(encoded) == raw


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600))
def test_cobs_round_trip_has_no_zeros(raw):
    encoded = cobs_encode(raw)
    assert 0 not in encoded
    assert cobs_decode(encoded) == raw


def test_request_layout():
    wire = encode_request(0x42, c.Command.HOLD, b"\x03")
    raw = cobs_decode(wire[:-1])
    assert wire[-1] == 0 and raw[:4] == bytes([c.PROTOCOL_VERSION, 0x42, c.Command.HOLD, 3])
    assert crc16(raw) == 0


def test_decode_reply_rejects_garbage():
    with pytest.raises(DeviceError, match="CRC"):
        decode_reply(cobs_encode(b"\x01\x02\x82\x00\x00\x00"))
    with pytest.raises(DeviceError, match="COBS"):
        decode_reply(b"\x09\x01")
    request = encode_request(1, c.Command.STATUS)
    with pytest.raises(DeviceError, match="request"):
        decode_reply(request[:-1])  # an echo of our own request

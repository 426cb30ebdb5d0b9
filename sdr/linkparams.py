"""The reader's link parameters read off the air: the tags' reply format its Queries set.

A Query carries DR, M and TRext (EPC Gen2 6.3.2.12.2.1) and its preamble's TRcal sets the tags' backscatter
link frequency, BLF = DR / TRcal (6.3.1.2.8). A live receiver cannot assume them: a reader's RF mode sets them
and it may change them between inventory rounds, so the receiver reads them from every Query it sees.
"""

from __future__ import annotations

import numpy as np

from polo.sdr.gen2.commands import Query
from polo.sdr.gen2.pie import ReaderFrame, decode_commands
from polo.sdr.gen2.tag_encoding import ReplyFormat, TagEncodingError

# TRcal is measured from interpolated edges; readers set BLF in steps far larger than this, and tags may
# deviate from it by up to 22 % (Gen2 Table 6.9), which the decoder tolerates anyway.
SAME_BLF_TOLERANCE = 0.05
# The measured BLF is rounded to this step (0.1-0.3 % of the BLFs readers use: 40-640 kHz), so the front end
# built for it does not change with the measurement's jitter from one Query to the next.
BLF_STEP_HZ = 1e3


def query_reply_format(frames: list[ReaderFrame]) -> ReplyFormat | None:
    """The reply format of the first Query with a good CRC-5 among decoded reader commands (None: none)."""
    for frame in frames:
        if isinstance(frame.command, Query) and frame.crc_ok and frame.blf_hz:
            try:
                blf = BLF_STEP_HZ * round(float(frame.blf_hz) / BLF_STEP_HZ)
                return ReplyFormat(blf_hz=blf, m=frame.command.m, trext=frame.command.trext)
            except TagEncodingError:
                continue  # a TRcal outside Gen2's range: a misread preamble, not a reader's setting
    return None


def reply_format_in(samples: np.ndarray, sample_rate_hz: float) -> ReplyFormat | None:
    """The reply format the reader's Queries set in a stretch of raw IQ (its envelope carries the PIE)."""
    return query_reply_format(decode_commands(np.abs(samples), sample_rate_hz=sample_rate_hz))


def same_link(a: ReplyFormat, b: ReplyFormat) -> bool:
    """Whether two Queries set the same reply format (BLF within the TRcal measurement's tolerance)."""
    return a.m == b.m and a.trext == b.trext and abs(a.blf_hz / b.blf_hz - 1.0) < SAME_BLF_TOLERANCE

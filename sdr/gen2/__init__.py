"""EPC Gen2 air protocol and its decoders.

crc (CRC-5, CRC-16), commands (Query, QueryRep, QueryAdjust, ACK, NAK as bits), timing (T1, T2, BLF),
pie (reader envelope: encoder and command decoder), tag_encoding (FM0 / Miller-M reply waveforms),
batch (the matched-filter reply demodulator, many windows at once: the receiver's hot path), demod (the
independent zero-crossing demodulator), trellis (Viterbi and symbol rule), chips (shared helpers).
"""

__all__ = [
    "batch", "chips", "commands", "crc", "demod", "pie", "regions", "rf_modes", "tag_encoding", "timing",
    "trellis"
]

"""The radio side of POLO: sample sources, front end, tag-reply decoding, TCE and the loopback emulator."""

__all__ = [
    "baseband", "carrier_transient", "decimation", "emulator", "frontend", "gen2", "hops", "kernels", "linkparams",
    "numeric", "packets", "reader_mask", "receiver", "slots", "snapshot", "sources", "tce"
]

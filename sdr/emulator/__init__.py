"""The software loopback emulator: product code that stands in for the reader, tags, array, board and USRP.

It is used by ``polo demo``, the calibration procedures and the tests. Nothing outside the emulator and
``polo eval`` may read its ground truth (object positions, scene geometry).
"""

__all__ = [
    "board", "channel_stats", "live", "llrp_reader", "measure", "nec", "nport", "phase_reader", "physics", "radio",
    "reader", "robot", "scene", "signal", "signal_chain", "timeline", "wideband"
]

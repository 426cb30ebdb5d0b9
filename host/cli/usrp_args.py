"""USRP options under the names UHD's own examples use (--args, --freq, --rate, --gain, --ant, --subdev, ...).

A helper for the commands that receive from a radio; the defaults are :class:`UsrpConfig`'s.
"""

from __future__ import annotations

import argparse

from polo.cli.common import finite_float, positive_float
from polo.sdr.sources.usrp import WIRE_FORMATS, UsrpConfig, eng

_DEFAULT = UsrpConfig()


def add_usrp_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the USRP options to ``parser`` (in their own group, so --help shows them together)."""
    group = parser.add_argument_group("USRP")
    group.add_argument("--args", default=_DEFAULT.args, metavar="ARGS",
                       help='UHD device address, e.g. "addr=192.168.10.2" for an N210 (default: the first found)')
    group.add_argument("--freq", type=positive_float, default=None, metavar="HZ",
                       help="centre frequency in Hz: the reader's channel (default: the array's carrier frequency, "
                            "carrier.frequency_hz of the array definition, which the calibration was made at)")
    group.add_argument("--rate", type=positive_float, default=_DEFAULT.sample_rate_hz, metavar="SPS",
                       help=f"sample rate in S/s (default {eng(_DEFAULT.sample_rate_hz)}: 100 MHz / 20 on an N210, an "
                            "even decimation, so the DDC's halfband filters run; 3.125e6 and 25e6 are even too, "
                            "4e6 (/25) is odd and runs the CIC alone)")
    group.add_argument("--gain", type=finite_float, default=_DEFAULT.gain_db, metavar="DB",
                       help=f"receive gain in dB (default {_DEFAULT.gain_db:g}; the run reports clipping or a low "
                            "peak with the change to make)")
    group.add_argument("--ant", default=_DEFAULT.antenna, metavar="NAME",
                       help="receive antenna port, e.g. RX2 or TX/RX (default: the device's, RX2 on an SBX)")
    group.add_argument("--subdev", default=_DEFAULT.subdev, metavar="SPEC",
                       help='receive subdevice, e.g. "A:0" (default: the device\'s)')
    group.add_argument("--lo-offset", type=finite_float, default=_DEFAULT.lo_offset_hz, metavar="HZ",
                       help=f"LO offset in Hz (default {eng(_DEFAULT.lo_offset_hz)}): the LO sits this far from the "
                            "centre and the DSP shifts back, keeping the radio's own DC offset and LO leakage "
                            "away from the reader's carrier; write a negative one as --lo-offset=-2e6")
    group.add_argument("--wire-format", choices=WIRE_FORMATS, default=_DEFAULT.wire_format,
                       help=f"sample format over the network (default {_DEFAULT.wire_format}; sc8 halves the "
                            "bandwidth for high rates at the cost of dynamic range)")


def usrp_config_from(args: argparse.Namespace, default_freq_hz: float) -> UsrpConfig:
    """The :class:`UsrpConfig` of parsed options (validated there; a bad value is one PoloError line);
    ``default_freq_hz`` is the centre frequency when ``--freq`` is not given (the array's carrier)."""
    return UsrpConfig(
        args=args.args,
        sample_rate_hz=args.rate,
        center_freq_hz=default_freq_hz if args.freq is None else args.freq,
        gain_db=args.gain,
        antenna=args.ant,
        subdev=args.subdev,
        lo_offset_hz=args.lo_offset,
        wire_format=args.wire_format,
    )

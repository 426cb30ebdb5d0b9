"""The MSP430G2553 firmware's C sources, shipped with the package so the emulated board can compile
the portable core for the host (see :mod:`polo.firmware.build`)."""

from pathlib import Path

__all__ = ["SOURCE_DIR"]

SOURCE_DIR = Path(__file__).resolve().parent


"""POLO: portable RFID localization for mobile robots.

Subpackages: :mod:`polo.localize` (CCC, CIM, SSDE, NRP and baselines), :mod:`polo.sdr` (receiver and the
loopback emulator), :mod:`polo.calibration` (calibration models and file format), :mod:`polo.hw` (the
hardware as data), :mod:`polo.cli` (the ``polo`` command).
"""

__version__ = "0.1.0"

__all__ = ["__version__"]

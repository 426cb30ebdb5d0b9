"""A tag report's values in SI units: the one conversion of Impinj's and LLRP's report fields, for both sides.

An Impinj reader (Octane LLRP extensions) reports the RF phase angle (ImpinjRFPhaseAngle) in 4096 steps per
2 pi and its peak RSSI (ImpinjPeakRSSI) in hundredths of a dBm; LLRP's own PeakRSSI is whole dBm and its
timestamps are microseconds (LLRP 1.0.1 section 16.2.7.3). The emulated reader encodes with `phase_steps`
and `rssi_centi_dbm`; the host decodes a tag report (sllurp's TagReportData dictionary, keyed by LLRP's
parameter names) with `tag_values`.

The time of a report is its LastSeenTimestampUTC, else its FirstSeenTimestampUTC. The client asks for one
report per read (sllurp's ``report_every_n_tags`` 1), so the two stamp the same read; for a reader that
merges several reads of a tag into one report, the time is that of the last of them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from polo.errors import PoloError

PHASE_STEPS = 4096
RSSI_STEPS_PER_DB = 100
_STEP_RAD = 2.0 * np.pi / PHASE_STEPS


class TagReportError(PoloError):
    """A tag report's field outside the range its unit allows."""


def phase_rad(steps: np.ndarray | int) -> np.ndarray:
    """Impinj's phase angle (0-4095) in radians, [0, 2 pi)."""
    return np.asarray(steps) * _STEP_RAD


def phase_steps(phase: np.ndarray | float) -> np.ndarray:
    """A phase (rad, any value) as the reader reports it: the nearest of the 4096 steps, wrapped."""
    return np.round(np.mod(phase, 2.0 * np.pi) / _STEP_RAD).astype(np.int64) % PHASE_STEPS


def quantised_phase_rad(phase: np.ndarray) -> np.ndarray:
    """A phase (rad) after the reader's 4096-step quantisation, in [0, 2 pi)."""
    return phase_rad(phase_steps(phase))


def rssi_centi_dbm(rssi_dbm: float) -> int:
    """Peak RSSI (dBm) in ImpinjPeakRSSI's hundredths of a dBm."""
    return int(round(rssi_dbm * RSSI_STEPS_PER_DB))


@dataclass(frozen=True)
class TagValues:
    """One tag report in SI units: EPC (hex, upper case), time (s, the reader's UTC clock), peak RSSI (dBm),
    channel index (1-based, into the reader's frequency table) and phase (rad, [0, 2 pi)); None where the
    report does not carry it."""

    epc_hex: str | None
    time_s: float | None
    rssi_dbm: float | None
    channel_index: int | None
    phase_rad: float | None


def _epc_hex(value: object) -> str:
    return (value.decode("ascii") if isinstance(value, bytes | bytearray) else str(value)).upper()


def tag_values(report: Mapping[str, Any]) -> TagValues:
    """The values of one TagReportData dictionary (see the module's note for the timestamp rule); an Impinj
    phase angle outside 0-4095 is a `TagReportError`."""
    epc = report.get("EPC", report.get("EPC-96"))
    stamp = report.get("LastSeenTimestampUTC", report.get("FirstSeenTimestampUTC"))
    angle = report.get("ImpinjRFPhaseAngle")
    if angle is not None and not 0 <= int(angle) < PHASE_STEPS:
        raise TagReportError(f"ImpinjRFPhaseAngle {angle} is outside 0-{PHASE_STEPS - 1}")
    if "ImpinjPeakRSSI" in report:
        rssi: float | None = float(report["ImpinjPeakRSSI"]) / RSSI_STEPS_PER_DB
    else:
        rssi = float(report["PeakRSSI"]) if "PeakRSSI" in report else None
    return TagValues(epc_hex=None if epc is None else _epc_hex(epc),
                     time_s=None if stamp is None else int(stamp) * 1e-6,
                     rssi_dbm=rssi,
                     channel_index=int(report["ChannelIndex"]) if "ChannelIndex" in report else None,
                     phase_rad=None if angle is None else float(phase_rad(int(angle))))

"""Phase reports from a live reader: sllurp's tag-report dictionaries to `PhaseReports`.

sllurp calls its tag-report callback with a list of TagReportData dictionaries, values passed through from
LLRP unconverted: ``EPC`` (hex bytes), ``ChannelIndex`` (1-based index into the reader's frequency table),
``PeakRSSI`` (dBm, integer), the Impinj extensions ``ImpinjRFPhaseAngle`` (0-4095 for 2 pi) and
``ImpinjPeakRSSI`` (dBm x 100), and ``FirstSeenTimestampUTC`` / ``LastSeenTimestampUTC`` (microseconds).
The reader knows nothing of the robot: the antenna pose at each read comes from ``pose_at`` (odometry).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from polo.errors import PoloError
from polo.sar.reports import IMPINJ_PHASE_STEPS, PhaseReports

PoseSource = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""Times (N,) s -> positions (N, 2) m, headings (N,) rad, covariances (N, 2, 2) m^2 (NaN where unknown)."""


def _epc(value: object) -> str:
    if isinstance(value, (bytes, bytearray)):
        return value.decode("ascii").upper()
    return str(value).upper()


def reports_from_sllurp(tag_reports: Sequence[dict], channels_hz: Sequence[float], pose_at: PoseSource
                        ) -> PhaseReports:
    """Convert sllurp TagReportData dictionaries; ``channels_hz`` is the reader's frequency table (LLRP
    ChannelIndex 1 is its first entry; for a regional plan, `ChannelPlan.centres_hz`)."""
    table = np.asarray(channels_hz, dtype=float)
    epc, t_us, channel, phase, rssi = [], [], [], [], []
    for n, report in enumerate(tag_reports, start=1):
        if "ImpinjRFPhaseAngle" not in report:
            raise PoloError(f"tag report {n} has no ImpinjRFPhaseAngle; enable Impinj phase reporting "
                            "(ImpinjEnableRFPhaseAngle) in the reader's ROSpec")
        if "ChannelIndex" not in report:
            raise PoloError(f"tag report {n} has no ChannelIndex; enable EnableChannelIndex in the ROSpec")
        stamp = report.get("LastSeenTimestampUTC", report.get("FirstSeenTimestampUTC"))
        if stamp is None or "EPC" not in report:
            raise PoloError(f"tag report {n} lacks an EPC or a timestamp; enable FirstSeenTimestamp in the ROSpec")
        index = int(report["ChannelIndex"])
        if not 1 <= index <= table.size:
            raise PoloError(f"tag report {n}: ChannelIndex {index} is outside the reader's {table.size}-channel "
                            "table; give the region the reader is configured for")
        angle = int(report["ImpinjRFPhaseAngle"])
        if not 0 <= angle < IMPINJ_PHASE_STEPS:
            raise PoloError(f"tag report {n}: ImpinjRFPhaseAngle {angle} is outside 0-4095")
        epc.append(_epc(report["EPC"]))
        t_us.append(int(stamp))
        channel.append(table[index - 1])
        phase.append(angle * 2.0 * np.pi / IMPINJ_PHASE_STEPS)
        rssi.append(report["ImpinjPeakRSSI"] / 100.0 if "ImpinjPeakRSSI" in report
                    else float(report.get("PeakRSSI", np.nan)))
    t_s = np.asarray(t_us, dtype=np.int64) * 1e-6
    order = np.argsort(t_s, kind="stable")
    t_s = t_s[order]
    pos, heading, cov = pose_at(t_s)
    return PhaseReports.from_columns({
        "epc": np.asarray(epc, dtype=str)[order], "t_s": t_s, "channel_hz": np.asarray(channel)[order],
        "phase_rad": np.asarray(phase)[order], "rssi_dbm": np.asarray(rssi, dtype=float)[order],
        "x_m": pos[:, 0], "y_m": pos[:, 1], "heading_rad": heading,
        "cov_xx_m2": cov[:, 0, 0], "cov_xy_m2": cov[:, 0, 1], "cov_yy_m2": cov[:, 1, 1]}, where="LLRP tag reports")

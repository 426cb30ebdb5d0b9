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
from polo.sar.logs import PoseLog
from polo.sar.reports import IMPINJ_PHASE_STEPS, PhaseReports, concat

PoseSource = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""Times (N,) s -> positions (N, 2) m, headings (N,) rad, covariances (N, 2, 2) m^2 (NaN where unknown)."""


def _epc(value: object) -> str:
    if isinstance(value, (bytes, bytearray)):
        return value.decode("ascii").upper()
    return str(value).upper()


def _stamp_us(report: dict, n: int) -> int:
    stamp = report.get("LastSeenTimestampUTC", report.get("FirstSeenTimestampUTC"))
    if stamp is None or "EPC" not in report:
        raise PoloError(f"tag report {n} lacks an EPC or a timestamp; enable FirstSeenTimestamp in the ROSpec")
    return int(stamp)


def report_times_s(tag_reports: Sequence[dict]) -> np.ndarray:
    """Each report's time (s; UTC for an LLRP reader): its last-seen timestamp, else its first-seen one."""
    return np.array([_stamp_us(r, n) for n, r in enumerate(tag_reports, start=1)], dtype=np.int64) * 1e-6


def reports_from_sllurp(tag_reports: Sequence[dict], channels_hz: Sequence[float] | np.ndarray, pose_at: PoseSource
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
        stamp = _stamp_us(report, n)
        index = int(report["ChannelIndex"])
        if not 1 <= index <= table.size:
            raise PoloError(f"tag report {n}: ChannelIndex {index} is outside the reader's {table.size}-channel "
                            "table; give the region the reader is configured for")
        angle = int(report["ImpinjRFPhaseAngle"])
        if not 0 <= angle < IMPINJ_PHASE_STEPS:
            raise PoloError(f"tag report {n}: ImpinjRFPhaseAngle {angle} is outside 0-4095")
        epc.append(_epc(report["EPC"]))
        t_us.append(stamp)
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


class PhaseRecorder:
    """A live reader's tag reports gathered into phase reports as they come: each with the antenna pose at its
    time from ``poses`` (reads outside the poses' time span wait, in case the odometry is catching up; at the
    end they are left out and counted)."""

    def __init__(self, channels_hz: Sequence[float], poses: PoseLog) -> None:
        self.channels_hz = np.asarray(channels_hz, dtype=float)
        self.poses = poses
        self.received = 0
        self._parts: list[PhaseReports] = []
        self._waiting: list[dict] = []

    def add(self, tag_reports: Sequence[dict]) -> None:
        self._waiting.extend(tag_reports)
        self.received += len(tag_reports)

    def flush(self) -> None:
        """Convert the waiting reports the poses cover."""
        if not self._waiting:
            return
        covered = self.poses.covers(report_times_s(self._waiting))
        if covered.any():
            self._parts.append(reports_from_sllurp([r for r, c in zip(self._waiting, covered, strict=True) if c],
                                                   self.channels_hz, self.poses))
            self._waiting = [r for r, c in zip(self._waiting, covered, strict=True) if not c]

    @property
    def uncovered_s(self) -> np.ndarray:
        """Times (s) of the reports no pose covers (yet)."""
        return report_times_s(self._waiting) if self._waiting else np.zeros(0)

    def reports(self) -> PhaseReports | None:
        """What was converted so far, in time order (None: nothing)."""
        if not self._parts:
            return None
        if len(self._parts) > 1:
            self._parts = [concat(self._parts)]
        return self._parts[0]

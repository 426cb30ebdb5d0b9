"""Phase reports from a live reader: sllurp's tag-report dictionaries to `PhaseReports`.

sllurp calls its tag-report callback with a list of TagReportData dictionaries, values passed through from
LLRP unconverted; `polo.protocol.impinj.tag_values` converts them (the same conversion as the reader client's,
with its one timestamp rule). ``ChannelIndex`` is a 1-based index into the reader's frequency table.
The reader knows nothing of the robot: the antenna pose at each read comes from ``pose_at`` (odometry).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from polo.errors import PoloError
from polo.protocol.impinj import TagReportError, TagValues, tag_values
from polo.protocol.phase_reports import PhaseReports, concat
from polo.sar.logs import PoseLog

PoseSource = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""Times (N,) s -> positions (N, 2) m, headings (N,) rad, covariances (N, 2, 2) m^2 (NaN where unknown)."""


def _values(report: dict, n: int) -> TagValues:
    try:
        values = tag_values(report)
    except TagReportError as exc:
        raise PoloError(f"tag report {n}: {exc}") from None
    if values.time_s is None or values.epc_hex is None:
        raise PoloError(f"tag report {n} lacks an EPC or a timestamp; enable FirstSeenTimestamp in the ROSpec")
    return values


def report_times_s(tag_reports: Sequence[dict]) -> np.ndarray:
    """Each report's time (s, the reader's UTC clock; `polo.protocol.impinj` says which timestamp)."""
    return np.array([_values(r, n).time_s for n, r in enumerate(tag_reports, start=1)], dtype=float)


def reports_from_sllurp(tag_reports: Sequence[dict], channels_hz: Sequence[float] | np.ndarray, pose_at: PoseSource
                        ) -> PhaseReports:
    """Convert sllurp TagReportData dictionaries; ``channels_hz`` is the reader's frequency table (LLRP
    ChannelIndex 1 is its first entry; for a regional plan, `ChannelPlan.centres_hz`)."""
    table = np.asarray(channels_hz, dtype=float)
    values = [_values(r, n) for n, r in enumerate(tag_reports, start=1)]
    for n, v in enumerate(values, start=1):
        if v.phase_rad is None:
            raise PoloError(f"tag report {n} has no ImpinjRFPhaseAngle; enable Impinj phase reporting "
                            "(ImpinjEnableRFPhaseAngle) in the reader's ROSpec")
        if v.channel_index is None:
            raise PoloError(f"tag report {n} has no ChannelIndex; enable EnableChannelIndex in the ROSpec")
        if not 1 <= v.channel_index <= table.size:
            raise PoloError(f"tag report {n}: ChannelIndex {v.channel_index} is outside the reader's {table.size}-"
                            "channel table; give the region the reader is configured for")
    t_s = np.array([v.time_s for v in values], dtype=float)
    order = np.argsort(t_s, kind="stable")
    t_s = t_s[order]
    pos, heading, cov = pose_at(t_s)
    rssi = np.array([np.nan if v.rssi_dbm is None else v.rssi_dbm for v in values], dtype=float)
    return PhaseReports.from_columns({
        "epc": np.array([v.epc_hex for v in values], dtype=str)[order], "t_s": t_s,
        "channel_hz": table[np.array([v.channel_index for v in values], dtype=int) - 1][order],
        "phase_rad": np.array([v.phase_rad for v in values], dtype=float)[order], "rssi_dbm": rssi[order],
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

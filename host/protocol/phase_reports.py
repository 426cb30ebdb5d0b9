"""Phase reports: what a reader says about each tag read, with the antenna's pose from odometry.

The one record of a live reader's reports (`polo.sar.sllurp_reports`), a phase log (`polo.sar.logs`) and the
emulated reader (`polo.sdr.emulator.phase_reader`), which the synthetic-aperture localizers read.

One record (`PhaseReport`) per tag read; many records are held column-wise (`PhaseReports`) so the
localizers work on numpy arrays. The phase follows PEC eq. 1: phi = (4 pi d / lambda + phi_r + phi_t) mod 2 pi,
in radians in [0, 2 pi). The pose is where the odometry believes the reader antenna was (not the truth), in
the odometry frame; its covariance is NaN when the robot does not report one.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields

import numpy as np

from polo.errors import PoloError

TWO_PI = 2.0 * np.pi
# Lowest and highest carrier a UHF RFID reader uses (every regional plan lies in 860-960 MHz); a value
# outside this range is a unit mistake (MHz or kHz for Hz).
CARRIER_RANGE_HZ = (800e6, 1000e6)


@dataclass(frozen=True)
class PhaseReport:
    """One tag read: EPC (hex), time (s), carrier (Hz), phase (rad, [0, 2 pi)), peak RSSI (dBm, NaN if
    unknown), antenna pose (x, y in m, heading in rad from +x, NaN if unknown) and the pose covariance
    (xx, xy, yy in m^2, NaN if unknown)."""

    epc: str
    t_s: float
    channel_hz: float
    phase_rad: float
    rssi_dbm: float = float("nan")
    x_m: float = 0.0
    y_m: float = 0.0
    heading_rad: float = float("nan")
    cov_xx_m2: float = float("nan")
    cov_xy_m2: float = float("nan")
    cov_yy_m2: float = float("nan")


COLUMNS: tuple[str, ...] = tuple(f.name for f in fields(PhaseReport))
REQUIRED: tuple[str, ...] = ("epc", "t_s", "channel_hz", "phase_rad", "x_m", "y_m")
FLOAT_COLUMNS: tuple[str, ...] = COLUMNS[1:]


def require_columns(columns: Mapping[str, object], required: tuple[str, ...], where: str, what: str) -> None:
    """One line naming the columns a ``what`` (a phase log, a pose log) lacks."""
    missing = [c for c in required if c not in columns]
    if missing:
        raise PoloError(f"{where}: missing column(s) {', '.join(missing)}; a {what} needs {', '.join(required)} "
                        "(see polo.sar.logs)")


def float_columns(columns: Mapping[str, np.ndarray | list], names: tuple[str, ...], n: int, where: str
                  ) -> dict[str, np.ndarray]:
    """The columns ``names`` as float64 (n,) arrays, NaN where a column is missing; one line for a value that is
    not a number."""
    out = {}
    for name in names:
        try:
            out[name] = np.asarray(columns[name], dtype=float).reshape(n) if name in columns else np.full(n, np.nan)
        except ValueError:
            raise PoloError(f"{where}: column {name} holds a value that is not a number; fix that row") from None
    return out


@dataclass(frozen=True)
class PhaseReports:
    """Reports column-wise: ``epc`` (N,) str and one float64 (N,) array per other `PhaseReport` field."""

    epc: np.ndarray
    t_s: np.ndarray
    channel_hz: np.ndarray
    phase_rad: np.ndarray
    rssi_dbm: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    cov_xx_m2: np.ndarray
    cov_xy_m2: np.ndarray
    cov_yy_m2: np.ndarray

    def __len__(self) -> int:
        return int(self.t_s.size)

    @classmethod
    def from_columns(cls, columns: dict[str, np.ndarray | list], *, where: str = "reports") -> PhaseReports:
        """Reports from a column dictionary (missing optional columns become NaN), validated."""
        require_columns(columns, REQUIRED, where, "phase log")
        n = len(columns["epc"])
        reports = cls(epc=np.asarray(columns["epc"], dtype=str).reshape(n),
                      **float_columns(columns, FLOAT_COLUMNS, n, where))
        reports.validate(where)
        return reports

    @classmethod
    def from_records(cls, records: Iterable[PhaseReport], *, where: str = "reports") -> PhaseReports:
        rows = list(records)
        return cls.from_columns({c: [getattr(r, c) for r in rows] for c in COLUMNS}, where=where)

    def records(self) -> list[PhaseReport]:
        return [PhaseReport(str(self.epc[i]), *(float(getattr(self, c)[i]) for c in FLOAT_COLUMNS))
                for i in range(len(self))]

    def columns(self) -> dict[str, np.ndarray]:
        return {c: getattr(self, c) for c in COLUMNS}

    def validate(self, where: str = "reports") -> None:
        """One clear line for what no localizer can use: NaN where a value is needed, phases outside
        [0, 2 pi), carriers that are not UHF, time going backwards (row numbers count from 1)."""
        for name in ("t_s", "channel_hz", "phase_rad", "x_m", "y_m"):
            bad = np.flatnonzero(~np.isfinite(getattr(self, name)))
            if bad.size:
                raise PoloError(f"{where}: row {bad[0] + 1}: {name} is empty or not finite; every read needs it")
        empty = np.flatnonzero(np.char.str_len(self.epc.astype(str)) == 0)
        if empty.size:
            raise PoloError(f"{where}: row {empty[0] + 1}: empty EPC; every read needs its tag's EPC")
        bad = np.flatnonzero((self.phase_rad < 0.0) | (self.phase_rad >= TWO_PI))
        if bad.size:
            raise PoloError(f"{where}: row {bad[0] + 1}: phase_rad {self.phase_rad[bad[0]]:.6g} is outside "
                            "[0, 2 pi); Impinj phase angles (0-4095) convert as value * 2 pi / 4096")
        lo, hi = CARRIER_RANGE_HZ
        bad = np.flatnonzero((self.channel_hz < lo) | (self.channel_hz > hi))
        if bad.size:
            raise PoloError(f"{where}: row {bad[0] + 1}: channel_hz {self.channel_hz[bad[0]]:.6g} is not a UHF "
                            "RFID carrier (800-1000 MHz); give the carrier in Hz")
        back = np.flatnonzero(np.diff(self.t_s) < 0.0)
        if back.size:
            raise PoloError(f"{where}: row {back[0] + 2}: time goes backwards ({self.t_s[back[0] + 1]:.6f} s after "
                            f"{self.t_s[back[0]]:.6f} s); sort the reads by time or fix the clock")

    def epcs(self) -> list[str]:
        """Tags in the order they were first read."""
        _, first = np.unique(self.epc, return_index=True)
        return [str(self.epc[i]) for i in np.sort(first)]

    def select(self, mask: np.ndarray) -> PhaseReports:
        return PhaseReports(**{c: getattr(self, c)[mask] for c in COLUMNS})

    def tag(self, epc: str) -> PhaseReports:
        return self.select(self.epc == epc)

    @property
    def positions_m(self) -> np.ndarray:
        """Antenna positions from odometry, (N, 2)."""
        return np.stack([self.x_m, self.y_m], axis=-1)

    @property
    def covariances_m2(self) -> np.ndarray:
        """Pose covariances (N, 2, 2); NaN where unknown."""
        cov = np.empty((len(self), 2, 2))
        cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 0], cov[:, 1, 1] = (self.cov_xx_m2, self.cov_xy_m2,
                                                                  self.cov_xy_m2, self.cov_yy_m2)
        return cov


def concat(parts: Iterable[PhaseReports]) -> PhaseReports:
    """Reports of several sources in time order (stable for equal times)."""
    items = list(parts)
    cols = {c: np.concatenate([getattr(p, c) for p in items]) for c in COLUMNS}
    order = np.argsort(cols["t_s"], kind="stable")
    return PhaseReports(**{c: v[order] for c, v in cols.items()})

"""Phase logs on disk: CSV or JSON Lines, one tag read per row, written atomically.

Schema (version 1), one column / key per `polo.protocol.phase_reports.PhaseReport` field:

=============  ========  ==========================================================================
column         unit      meaning
=============  ========  ==========================================================================
epc            hex text  the tag's EPC (required)
t_s            s         time of the read, non-decreasing down the file (required)
channel_hz     Hz        carrier of the read (required; LLRP ChannelIndex -> the region's plan)
phase_rad      rad       reported phase in [0, 2 pi) (required; Impinj 0-4095 -> value * 2 pi / 4096)
rssi_dbm       dBm       peak RSSI (optional; Impinj reports dBm x 100)
x_m, y_m       m         reader antenna position from odometry, odometry frame (required)
heading_rad    rad       antenna boresight from +x, counter-clockwise (optional)
cov_xx_m2 ...  m^2       odometry position covariance xx, xy, yy (optional)
=============  ========  ==========================================================================

Optional values may be empty (CSV) or absent / null (JSON Lines); they read as NaN. The format follows the
file name: ``.csv``, or ``.jsonl`` / ``.ndjson``. A CSV starts with a header row; column order is free and
unknown columns are ignored, so public Impinj datasets convert with a column rename.

Pose logs (odometry for ``polo sar record --odometry``), same formats, one pose per row:

=============  ========  ==========================================================================
column         unit      meaning
=============  ========  ==========================================================================
t_s            s         time of the pose on the reader's clock (UTC seconds since 1970 for an LLRP
                         reader: its timestamps are UTC), increasing down the file (required)
x_m, y_m       m         the reader antenna's position, odometry frame (required)
heading_rad    rad       the antenna's boresight from +x, counter-clockwise (required)
cov_xx_m2 ...  m^2       position covariance xx, xy, yy (optional)
=============  ========  ==========================================================================

A read takes the pose interpolated at its time (linear; the heading unwrapped); a read outside the log's
time span has no pose and is not written.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from polo.calibration.fileformat import write_atomically
from polo.errors import PoloError
from polo.localize.fusion import wrap_rad
from polo.protocol.json_lines import json_objects
from polo.protocol.phase_reports import (
    COLUMNS,
    FLOAT_COLUMNS,
    REQUIRED,
    PhaseReports,
    float_columns,
    require_columns,
)

SCHEMA_VERSION = 1
_JSONL = (".jsonl", ".ndjson")


def log_format(path: Path, what: str = "phase log") -> str:
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return "csv"
    if suffix in _JSONL:
        return "jsonl"
    raise PoloError(f"{path}: unknown {what} format '{suffix}'; name it .csv or .jsonl")


def write_log(path: str | Path, reports: PhaseReports) -> Path:
    """Write ``reports`` to ``path`` (CSV or JSON Lines by its suffix), atomically."""
    path = Path(path)
    fmt = log_format(path)
    cols = reports.columns()
    epcs = [str(e) for e in cols["epc"]]
    values = [[float(cols[c][i]) for c in FLOAT_COLUMNS] for i in range(len(reports))]
    buffer = io.StringIO()
    if fmt == "csv":
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(COLUMNS)
        writer.writerows([[epc] + ["" if math.isnan(v) else repr(v) for v in row] for epc, row in zip(
            epcs, values, strict=True)])
    else:
        for epc, row in zip(epcs, values, strict=True):
            obj = {"epc": epc} | {c: (None if math.isnan(v) else v) for c, v in zip(FLOAT_COLUMNS, row, strict=True)}
            buffer.write(json.dumps(obj) + "\n")
    return write_atomically(path, buffer.getvalue().encode())


def read_log(path: str | Path) -> PhaseReports:
    """Reports from a CSV or JSON Lines phase log, validated (one clear line for what is wrong)."""
    path = Path(path)
    fmt = log_format(path)
    if not path.is_file():
        raise PoloError(f"{path}: no such phase log; give the path of a .csv or .jsonl log")
    text = path.read_text(encoding="utf-8", errors="replace")
    columns = _read_csv(text, path) if fmt == "csv" else _read_jsonl(text, path)
    if not len(columns.get("epc", ())):
        raise PoloError(f"{path}: the log holds no reads; record a run first (polo sar simulate / record)")
    return PhaseReports.from_columns(columns, where=str(path))


def _read_csv(text: str, path: Path, names: tuple[str, ...] = COLUMNS, what: str = "a phase log") -> dict[str, list]:
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None:
        raise PoloError(f"{path}: empty file; {what} starts with a header row ({', '.join(names)})")
    header = [h.strip() for h in header]
    columns: dict[str, list] = {h: [] for h in header if h in names}
    for line, row in enumerate(reader, start=2):
        if not row:
            continue
        if len(row) != len(header):
            raise PoloError(f"{path}: line {line} has {len(row)} fields, the header {len(header)}; fix that row")
        for name, value in zip(header, row, strict=True):
            if name in columns:
                value = value.strip()
                columns[name].append(value if name == "epc" else (value or "nan"))
    return columns


def _read_jsonl(text: str, path: Path, names: tuple[str, ...] = COLUMNS,
                required: tuple[str, ...] = REQUIRED) -> dict[str, list]:
    columns: dict[str, list] = {}
    count = 0
    for line, obj in json_objects(text.splitlines(), str(path), "each line holds one read as a JSON object"):
        for name in names:
            if name not in obj:
                continue
            column = columns.setdefault(name, [float("nan")] * count if name != "epc" else [""] * count)
            value = obj[name]
            column.append(str(value) if name == "epc" else (np.nan if value is None else value))
        count += 1
        for name, column in columns.items():
            if len(column) < count:
                if name in required:
                    raise PoloError(f"{path}: line {line} has no '{name}'; every read needs it")
                column.append(float("nan"))
    return columns


POSE_COLUMNS = ("t_s", "x_m", "y_m", "heading_rad", "cov_xx_m2", "cov_xy_m2", "cov_yy_m2")
POSE_REQUIRED = POSE_COLUMNS[:4]


@dataclass(frozen=True)
class PoseLog:
    """Antenna poses over time (`polo.sar.sllurp_reports.PoseSource`): times (K,) s, increasing, positions
    (K, 2) m, headings (K,) rad, covariances (K, 2, 2) m^2 (NaN if unknown). One pose is a fixed antenna, at
    every time."""

    t_s: np.ndarray
    positions_m: np.ndarray
    heading_rad: np.ndarray
    covariances_m2: np.ndarray

    @classmethod
    def static(cls, x_m: float, y_m: float, heading_rad: float) -> PoseLog:
        return cls(np.zeros(1), np.array([[x_m, y_m]]), np.array([heading_rad]), np.full((1, 2, 2), np.nan))

    @classmethod
    def from_columns(cls, columns: Mapping[str, np.ndarray | list], *, where: str = "poses") -> PoseLog:
        """Poses from pose-log columns, validated (one clear line for what is wrong)."""
        require_columns(columns, POSE_REQUIRED, where, "pose log")
        n = len(columns["t_s"])
        values = float_columns(columns, POSE_COLUMNS, n, where)
        if n < 2:
            raise PoloError(f"{where}: {n} pose(s); odometry needs at least two, or give --static X,Y,HEADING")
        for name in POSE_REQUIRED:
            bad = np.flatnonzero(~np.isfinite(values[name]))
            if bad.size:
                raise PoloError(f"{where}: row {bad[0] + 1}: {name} is empty or not finite; every pose needs it")
        back = np.flatnonzero(np.diff(values["t_s"]) <= 0.0)
        if back.size:
            raise PoloError(f"{where}: row {back[0] + 2}: t_s does not increase ({values['t_s'][back[0] + 1]:.6f} s "
                            f"after {values['t_s'][back[0]]:.6f} s); sort the poses by time")
        cov = np.empty((n, 2, 2))
        cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 0], cov[:, 1, 1] = (values["cov_xx_m2"], values["cov_xy_m2"],
                                                                  values["cov_xy_m2"], values["cov_yy_m2"])
        return cls(values["t_s"], np.stack([values["x_m"], values["y_m"]], axis=-1),
                   np.unwrap(values["heading_rad"]), cov)

    @property
    def span_s(self) -> tuple[float, float]:
        if self.t_s.size == 1:
            return (-np.inf, np.inf)
        return (float(self.t_s[0]), float(self.t_s[-1]))

    def covers(self, t_s: np.ndarray) -> np.ndarray:
        """Which times (N,) lie within the log's time span."""
        lo, hi = self.span_s
        return (np.asarray(t_s) >= lo) & (np.asarray(t_s) <= hi)

    def __call__(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (N, 2), headings (N,) wrapped to [-pi, pi), covariances (N, 2, 2) at times (N,)."""
        t = np.asarray(t_s, dtype=float)
        if self.t_s.size == 1:
            return (np.repeat(self.positions_m, t.size, axis=0), np.repeat(self.heading_rad, t.size),
                    np.repeat(self.covariances_m2, t.size, axis=0))

        def at(v: np.ndarray) -> np.ndarray:
            return np.interp(t, self.t_s, v)

        pos = np.stack([at(self.positions_m[:, 0]), at(self.positions_m[:, 1])], axis=-1)
        heading = wrap_rad(at(self.heading_rad))
        cov = np.stack([np.stack([at(self.covariances_m2[:, i, j]) for j in range(2)], axis=-1)
                        for i in range(2)], axis=-2)
        return pos, heading, cov


def read_pose_log(path: str | Path) -> PoseLog:
    """Poses from a CSV or JSON Lines pose log (schema above), validated."""
    path = Path(path)
    fmt = log_format(path, "pose log")
    if not path.is_file():
        raise PoloError(f"{path}: no such pose log; give the path of a .csv or .jsonl odometry log")
    text = path.read_text(encoding="utf-8", errors="replace")
    columns = (_read_csv(text, path, POSE_COLUMNS, "a pose log") if fmt == "csv"
               else _read_jsonl(text, path, POSE_COLUMNS, POSE_REQUIRED))
    return PoseLog.from_columns(columns, where=str(path))

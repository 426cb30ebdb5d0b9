"""Phase logs on disk: CSV or JSON Lines, one tag read per row, written atomically.

Schema (version 1), one column / key per `polo.sar.reports.PhaseReport` field:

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
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from polo.calibration.fileformat import write_atomically
from polo.errors import PoloError
from polo.sar.reports import COLUMNS, FLOAT_COLUMNS, PhaseReports

SCHEMA_VERSION = 1
_JSONL = (".jsonl", ".ndjson")


def _format(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return "csv"
    if suffix in _JSONL:
        return "jsonl"
    raise PoloError(f"{path}: unknown phase log format '{suffix}'; name it .csv or .jsonl")


def write_log(path: str | Path, reports: PhaseReports) -> Path:
    """Write ``reports`` to ``path`` (CSV or JSON Lines by its suffix), atomically."""
    path = Path(path)
    fmt = _format(path)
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
    fmt = _format(path)
    if not path.is_file():
        raise PoloError(f"{path}: no such phase log; give the path of a .csv or .jsonl log")
    text = path.read_text(encoding="utf-8", errors="replace")
    columns = _read_csv(text, path) if fmt == "csv" else _read_jsonl(text, path)
    if not len(columns.get("epc", ())):
        raise PoloError(f"{path}: the log holds no reads; record a run first (polo sar simulate / record)")
    return PhaseReports.from_columns(columns, where=str(path))


def _read_csv(text: str, path: Path) -> dict[str, list]:
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None:
        raise PoloError(f"{path}: empty file; a phase log starts with a header row ({', '.join(COLUMNS)})")
    header = [h.strip() for h in header]
    columns: dict[str, list] = {h: [] for h in header if h in COLUMNS}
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


def _read_jsonl(text: str, path: Path) -> dict[str, list]:
    columns: dict[str, list] = {}
    count = 0
    for line, raw in enumerate(text.splitlines(), start=1):
        if not raw.strip():
            continue
        try:
            obj = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise PoloError(f"{path}: line {line} is not JSON ({exc.msg}); fix or remove it") from None
        if not isinstance(obj, dict):
            raise PoloError(f"{path}: line {line} is not a JSON object; each line holds one read")
        for name in COLUMNS:
            if name not in obj:
                continue
            column = columns.setdefault(name, [float("nan")] * count if name != "epc" else [""] * count)
            value = obj[name]
            column.append(str(value) if name == "epc" else (np.nan if value is None else value))
        count += 1
        for name, column in columns.items():
            if len(column) < count:
                if name in ("epc", "t_s", "channel_hz", "phase_rad", "x_m", "y_m"):
                    raise PoloError(f"{path}: line {line} has no '{name}'; every read needs it")
                column.append(float("nan"))
    return columns

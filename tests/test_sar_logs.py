"""Phase reports and logs: round trips, and one clear line for each kind of bad input."""

from __future__ import annotations

import numpy as np
import pytest

from polo.errors import EstimationError, PoloError
from polo.protocol.phase_reports import PhaseReport, PhaseReports
from polo.sar.aperture import Zone, build_aperture
from polo.sar.hologram import locate_hologram
from polo.sar.logs import read_log, write_log


def _reports(n: int = 12, length_m: float = 1.0) -> PhaseReports:
    x = np.linspace(0.0, length_m, n)
    k = 2 * np.pi * 915e6 / 299_792_458.0
    d = np.hypot(x - 0.4, 0.5)
    return PhaseReports.from_records(
        PhaseReport("E280AA", float(i) * 0.1, 915e6 if i % 2 else 915.5e6, float(np.mod(2 * k * d[i], 2 * np.pi)),
                    -55.0, float(x[i]), 0.0, np.pi / 2, cov_xx_m2=1e-4, cov_xy_m2=0.0, cov_yy_m2=1e-4)
        for i in range(n))


@pytest.mark.parametrize("name", ["log.csv", "log.jsonl"])
def test_round_trip(tmp_path, name):
    reports = _reports()
    back = read_log(write_log(tmp_path / name, reports))
    for column, values in reports.columns().items():
        np.testing.assert_array_equal(getattr(back, column), values)


def test_optional_columns_may_be_missing(tmp_path):
    path = tmp_path / "min.csv"
    path.write_text("epc,t_s,channel_hz,phase_rad,x_m,y_m\nAB,0.0,915e6,1.0,0.0,0.0\nAB,0.1,915e6,1.1,0.1,0.0\n")
    back = read_log(path)
    assert len(back) == 2 and np.isnan(back.rssi_dbm).all() and np.isnan(back.cov_xx_m2).all()


@pytest.mark.parametrize(("text", "needle"), [
    ("epc,t_s,channel_hz,x_m,y_m\nAB,0,915e6,0,0\n", "missing column(s) phase_rad"),
    ("epc,t_s,channel_hz,phase_rad,x_m,y_m\nAB,0,915e6,2048,0,0\n", "outside [0, 2 pi)"),
    ("epc,t_s,channel_hz,phase_rad,x_m,y_m\nAB,1,915e6,1,0,0\nAB,0.5,915e6,1,0,0\n", "time goes backwards"),
    ("epc,t_s,channel_hz,phase_rad,x_m,y_m\nAB,0,915,1,0,0\n", "not a UHF RFID carrier"),
    ("epc,t_s,channel_hz,phase_rad,x_m,y_m\nAB,0,915e6,1,,0\n", "x_m is empty"),
    ("epc,t_s,channel_hz,phase_rad,x_m,y_m\nAB,0,915e6,one,0,0\n", "not a number"),
])
def test_bad_csv_gives_one_line(tmp_path, text, needle):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(PoloError) as info:
        read_log(path)
    assert needle in str(info.value) and "\n" not in str(info.value)


def test_bad_jsonl_lines(tmp_path):
    path = tmp_path / "bad.jsonl"
    path.write_text('{"epc": "AB", "t_s": 0, "channel_hz": 915e6, "phase_rad": 1, "x_m": 0, "y_m": 0}\n{"epc": "AB"\n')
    with pytest.raises(PoloError, match="line 2 is not JSON"):
        read_log(path)
    path.write_text('{"epc": "AB", "t_s": 0, "channel_hz": 915e6, "phase_rad": 1, "x_m": 0, "y_m": 0}\n'
                    '{"epc": "AB", "t_s": 1, "channel_hz": 915e6, "phase_rad": 1, "x_m": 0}\n')
    with pytest.raises(PoloError, match="line 2 has no 'y_m'"):
        read_log(path)


def test_unknown_suffix_and_missing_file(tmp_path):
    with pytest.raises(PoloError, match="name it .csv or .jsonl"):
        read_log(tmp_path / "log.txt")
    with pytest.raises(PoloError, match="no such phase log"):
        read_log(tmp_path / "none.csv")


def test_tag_seen_once_is_refused():
    reports = _reports().select(np.arange(12) < 1)
    with pytest.raises(EstimationError, match="read 1 time"):
        build_aperture(reports, "E280AA")


def test_short_aperture_is_flagged():
    reports = _reports(n=12, length_m=0.2)
    aperture = build_aperture(reports, "E280AA")
    fix = locate_hologram(aperture, Zone.around(aperture, radial_m=(0.1, 1.0), spacing_m=0.02))
    assert fix.low_confidence and any("shorter than a wavelength" in r for r in fix.reasons)

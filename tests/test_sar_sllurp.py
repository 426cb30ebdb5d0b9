"""sllurp's tag-report dictionaries (decoded by sllurp itself from LLRP bytes) to phase reports."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from sllurp import llrp_proto

from polo.errors import PoloError
from polo.sar.sllurp_reports import reports_from_sllurp
from polo.sdr.gen2.regions import channel_plan


def _tag_report(epc_hex: str, channel: int, phase: int, rssi_centi_dbm: int, t_us: int) -> dict:
    """A TagReportData parameter as a reader sends it, decoded by sllurp."""
    body = bytes([0x80 | 13]) + bytes.fromhex(epc_hex)
    body += bytes([0x80 | 6]) + struct.pack("!b", rssi_centi_dbm // 100)
    body += bytes([0x80 | 7]) + struct.pack("!H", channel)
    body += bytes([0x80 | 2]) + struct.pack("!Q", t_us)
    body += bytes([0x80 | 4]) + struct.pack("!Q", t_us + 150)
    body += struct.pack("!HHIIH", 1023, 14, 25882, 56, phase)
    body += struct.pack("!HHIIh", 1023, 14, 25882, 57, rssi_centi_dbm)
    name, par, _ = llrp_proto.decode_param(struct.pack("!HH", 240, 4 + len(body)) + body)
    assert name == "TagReportData"
    return par


def _poses(t_s: np.ndarray):
    x = 0.5 * (t_s - 1_700_000_000.0)
    return (np.stack([x, np.zeros_like(x)], axis=-1), np.full(t_s.size, np.pi / 2),
            np.broadcast_to(np.eye(2) * 1e-4, (t_s.size, 2, 2)))


def test_units_are_converted():
    plan = channel_plan("fcc")
    t0 = 1_700_000_000_000_000
    raw = [_tag_report("e2801160600002084f2b0a01", 3, 1024, -6050, t0 + 20_000),
           _tag_report("e2801160600002084f2b0a01", 50, 4095, -5825, t0)]
    reports = reports_from_sllurp(raw, plan.centres_hz, _poses)
    assert list(reports.epc) == ["E2801160600002084F2B0A01"] * 2
    np.testing.assert_allclose(reports.t_s - 1_700_000_000.0, [0.000150, 0.020150], atol=1e-6)
    np.testing.assert_allclose(reports.channel_hz, [plan.centres_hz[49], plan.centres_hz[2]])
    np.testing.assert_allclose(reports.phase_rad, [4095 * 2 * np.pi / 4096, np.pi / 2])
    np.testing.assert_allclose(reports.rssi_dbm, [-58.25, -60.5])
    np.testing.assert_allclose(reports.x_m, 0.5 * (reports.t_s - 1_700_000_000.0))


def test_missing_phase_and_bad_channel_are_one_line():
    plan = channel_plan("fcc")
    report = _tag_report("e2801160600002084f2b0a01", 7, 1024, -6050, 1)
    without = {k: v for k, v in report.items() if k != "ImpinjRFPhaseAngle"}
    with pytest.raises(PoloError, match="ImpinjEnableRFPhaseAngle"):
        reports_from_sllurp([without], plan.centres_hz, _poses)
    with pytest.raises(PoloError, match="outside the reader's 4-channel table"):
        reports_from_sllurp([report], channel_plan("etsi").centres_hz, _poses)


def test_the_reader_client_and_the_phase_log_convert_a_report_alike():
    """One conversion: the survey's `TagRead` and the phase log hold the same time, phase and RSSI for a report
    whose first and last seen differ (the last one is its time)."""
    from polo.reader.llrp import _read

    t0 = 1_700_000_000_000_000
    report = _tag_report("e2801160600002084f2b0a01", 3, 3000, -6125, t0)
    read = _read(report)
    log = reports_from_sllurp([report], channel_plan("fcc").centres_hz, _poses)
    assert read is not None and read.epc_hex == log.epc[0]
    assert read.time_s == pytest.approx(log.t_s[0]) and log.t_s[0] == pytest.approx((t0 + 150) * 1e-6)
    assert read.phase_rad == pytest.approx(log.phase_rad[0]) == pytest.approx(3000 / 4096 * 2 * np.pi)
    assert read.rssi_dbm == pytest.approx(log.rssi_dbm[0]) == pytest.approx(-61.25)


def test_a_phase_angle_outside_impinj_range_is_one_line():
    report = _tag_report("e2801160600002084f2b0a01", 3, 4096, -6050, 1)
    with pytest.raises(PoloError, match="tag report 1: ImpinjRFPhaseAngle 4096 is outside 0-4095"):
        reports_from_sllurp([report], channel_plan("fcc").centres_hz, _poses)


def test_the_emulated_reader_encodes_what_the_host_decodes():
    """The emulator's 4096-step encoding and the host's decoding meet within half a step, wrapped."""
    from polo.protocol.impinj import phase_rad, phase_steps

    phase = np.random.default_rng(3).uniform(-20.0, 20.0, 1000)
    decoded = phase_rad(phase_steps(phase))
    assert decoded.min() >= 0.0 and decoded.max() < 2 * np.pi
    error = np.angle(np.exp(1j * (decoded - phase)))
    assert np.abs(error).max() <= np.pi / 4096 + 1e-12

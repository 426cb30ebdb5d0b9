"""The comparisons behind issue 10 items 4 and 6: far error at fixed ranges against an oracle measured there, and a
file per reader channel against a file of one channel on a hopping reader's snapshots."""

from __future__ import annotations

import json

import pytest

from polo.array import load_array
from polo.calibration.hop_check import HopCheck, hop_check
from polo.calibration.plan import CalibrationPlan
from polo.calibration.range_check import RangeCheck, range_check
from polo.cli.main import main

ARRAY = load_array()
COARSE = CalibrationPlan(far_theta_step_deg=5.0, near_step_m=0.1, packets=32, near_far_near_step_m=0.2,
                         near_far_far_theta_step_deg=35.0, near_far_far_distances_m=(2.0, 5.0))


def test_at_the_calibration_range_the_three_models_are_one() -> None:
    """At 3 m the oracle is the calibration itself and both wavefronts are 3 m's: the same fixes, exactly."""
    report = range_check(ARRAY, RangeCheck(ranges_m=(3.0, 5.0), seeds=(1, 2), points=6, plan=COARSE))
    at3, at5 = report["ranges"]
    assert at3["design_mean_error_deg"] == at3["stored_at_range_mean_error_deg"] == at3["oracle_mean_error_deg"]
    assert at3["design_minus_oracle_deg"] == 0.0
    assert at5["answered"] > 0 and at5["design_mean_error_deg"] != at5["oracle_mean_error_deg"]
    assert all(0.0 < at5[f"{m}_mean_error_deg"] < 5.0 for m in ("design", "stored_at_range", "oracle"))


def test_a_model_per_channel_locates_a_hopping_readers_snapshots_better() -> None:
    """Outdoors (one path, so the channel's coupling is what is left) at 32 packets, every 10th FCC channel in the
    per-channel file: the snapshots between them are served by the nearest one."""
    report = hop_check(ARRAY, HopCheck(scene="outdoor", seeds=(1,), points=16, packets=32, plan=COARSE,
                                       channel_stride=10))
    assert report["channels"] == 5 and report["rooms"][0]["channels_seen"] >= 10
    assert report["per_channel_mean_error_deg"] < 0.9 * report["single_channel_mean_error_deg"]


def test_range_check_cli_prints_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["calibrate", "range-check", "--ranges-m", "3", "--seeds", "1", "--points", "3",
                 "--free-space", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["multipath"] is False and report["ranges"][0]["range_m"] == 3.0
    assert main(["calibrate", "hop-check", "--hop", "mars"]) == 2
    assert "unknown channel plan 'mars'" in capsys.readouterr().err

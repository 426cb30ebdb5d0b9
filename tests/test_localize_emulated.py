"""POLO's localizers on the physical emulator, calibrated outdoors through the channel-level TCE model.

Accuracy is checked against positions the localizers never see; bounds are loose enough to hold for any seed
and tight enough to fail if CCC, CIM, SSDE or NRP break.
"""

from __future__ import annotations

import numpy as np
import pytest

from polo.array import load_array
from polo.calibration.procedure import far_position_m, near_position_m
from polo.errors import CalibrationError, EstimationError
from polo.evaluation import PAPER_NRP, EvaluationSetup, evaluate_far, evaluate_near, prepare
from polo.fixes import fix_record
from polo.localize.arraytrack import ArrayTrack
from polo.localize.locator import Locator
from polo.localize.nrp import Nrp
from polo.localize.rfly import RFly
from polo.localize.ssde import Ssde, SsdeConfig
from polo.sdr.snapshot import ChannelSnapshot

ARRAY = load_array()


@pytest.fixture(scope="module")
def outdoor() -> EvaluationSetup:
    return prepare(ARRAY, "outdoor", 11)


# Measured on these objects with noise seeds 5-7 (`-69.5..69.5` deg): SSDE's mean error 0.47-0.52 deg on the default
# array, 0.25-0.37 deg on the strong-coupling one; ArrayTrack's 0.87-1.10 deg; the ratio of their largest errors
# 3.0-4.7. The bounds keep a margin of about 1.4-1.5x.
SSDE_MEAN_BOUND_DEG = 0.75
MAX_ERROR_RATIO = 2.0


@pytest.mark.parametrize("array_name, mode", [("default", "equivalent"), ("strong-coupling", "interpolated")])
def test_ssde_beats_arraytrack_across_directions_at_6m(outdoor: EvaluationSetup, array_name: str, mode: str) -> None:
    """POLO Fig. 21: directions -70..70 deg at 6 m outdoors in the paper's 2-degree steps, each halfway between two
    of the calibration's 1-degree CIM directions (on them, the model is the measurement itself). The coupling model
    must matter: ArrayTrack, the same estimator without it, fails the mean bound SSDE has to meet (and so does the
paper's SSDE without the refinement: 0.79 deg on the default array, measured)."""
    array = load_array(array_name)
    setup = outdoor if array_name == "default" else prepare(array, "outdoor", 11)
    cal = setup.calibration
    theta = np.deg2rad(np.arange(-69.5, 70.0, 2.0))
    grid_deg = np.rad2deg(cal.cim_far.theta_rad)
    assert np.min(np.abs(np.rad2deg(theta)[:, None] - grid_deg[None, :])) > 0.4
    snaps = setup.meter.snapshots(far_position_m(theta, 6.0), 8, np.random.default_rng(5))
    answered = np.array([s.valid for s in snaps])
    assert answered.mean() > 0.6  # the reader's panel does not power tags at the widest angles
    theta, snaps = theta[answered], [s for s in snaps if s.valid]
    ssde, at = Ssde(array, cal.ccc, cal.cim_far, SsdeConfig(mode=mode)), ArrayTrack(array, cal.ccc)
    e_ssde = np.abs(np.rad2deg([ssde.estimate(s).theta_rad for s in snaps] - theta))
    e_at = np.abs(np.rad2deg([at.estimate(s).theta_rad for s in snaps] - theta))
    assert np.mean(e_ssde) < SSDE_MEAN_BOUND_DEG
    assert np.mean(e_at) > SSDE_MEAN_BOUND_DEG
    assert np.max(e_ssde) * MAX_ERROR_RATIO <= np.max(e_at)


def test_nrp_outdoors_is_subcentimetre_on_average(outdoor: EvaluationSetup) -> None:
    result = evaluate_near(outdoor, 30, 3)
    assert result.report["mean_error_m"] < 0.01
    assert result.report["mean_error_m"] < 0.5 * result.report["rfly_mean_error_m"]
    assert result.report["near_far_accuracy"] >= 0.95


def test_far_evaluation_reports_the_documented_keys(outdoor: EvaluationSetup) -> None:
    report = evaluate_far(outdoor, 12, 4).report
    for key in ("n", "mean_error_deg", "p90_error_deg", "max_error_deg", "arraytrack_mean_error_deg",
                "arraytrack_max_error_deg"):
        assert key in report
    assert report["n"] == 12
    assert report["mean_error_deg"] <= report["max_error_deg"]


# Measured at these two objects over noise seeds 0-9: the far direction within 0.63 deg, the near position within
# 0.61 cm (RFly, without the coupling model, 3.7 cm); the bounds keep a margin of 1.6x.
FAR_BOUND_DEG = 1.0
NEAR_BOUND_M = 0.01


def test_locator_decides_near_and_far(outdoor: EvaluationSetup) -> None:
    """A far and a near object, each between the calibration's grid points (20.5 deg between the 1-degree CIM
    directions; the centre of a 5 cm near-grid cell), located through the Locator; the near fix reaches its users
    (the fixes JSON) in the array frame, x along the array, y away from it."""
    cal = outdoor.calibration
    locator = Locator(ARRAY, cal)
    far_deg, near_paper_m = 20.5, (0.625, 0.125)  # NRP's frame: x away from the array, y along it
    truth_xy_m = np.array([near_paper_m[1], near_paper_m[0]])
    assert np.min(np.abs(np.rad2deg(cal.cim_far.theta_rad) - far_deg)) == pytest.approx(0.5)
    assert np.min(np.abs(cal.cim_near.x_m - near_paper_m[0])) == pytest.approx(0.025)
    assert np.min(np.abs(cal.cim_near.y_m - near_paper_m[1])) == pytest.approx(0.025)
    positions = np.vstack([far_position_m(np.deg2rad([far_deg]), 4.5),
                           near_position_m(np.array([near_paper_m[0]]), np.array([near_paper_m[1]]))])
    far_snap, near_snap = outdoor.meter.snapshots(positions, 8, np.random.default_rng(2))
    far_fix, near_fix = locator.locate(far_snap), locator.locate(near_snap)
    assert not far_fix.near and far_fix.direction is not None
    assert abs(far_fix.direction.theta_deg - far_deg) < FAR_BOUND_DEG
    assert near_fix.near and near_fix.location is not None
    assert np.hypot(*(near_fix.location.array_xy_m - truth_xy_m)) < NEAR_BOUND_M
    # The bound fails without the coupling model (RFly), and with the nearest reference point's coupling (the
    # paper's NRP: 2.0 cm here, 0.05 cm on a grid point, where the interpolation this bound checks is not needed).
    for baseline in (RFly(ARRAY, cal.ccc, cal.cim_near), Nrp(ARRAY, cal.ccc, cal.cim_near, PAPER_NRP)):
        assert np.hypot(*(baseline.estimate(near_snap).array_xy_m - truth_xy_m)) > NEAR_BOUND_M
    record = fix_record(near_fix, near_snap, locator, sample_rate_hz=4e6, start_utc=None)
    assert record["frame"] == "array"
    assert np.hypot(record["x_m"] - truth_xy_m[0], record["y_m"] - truth_xy_m[1]) < NEAR_BOUND_M


def test_bad_snapshots_are_refused(outdoor: EvaluationSetup) -> None:
    cal = outdoor.calibration
    ssde = Ssde(ARRAY, cal.ccc, cal.cim_far)
    n = ARRAY.count
    with pytest.raises(EstimationError, match="NaN"):
        ssde.estimate(ChannelSnapshot("e", np.full(n, np.nan + 0j), 0.0, 8, np.ones(n)))
    with pytest.raises(EstimationError, match="elements"):
        ssde.estimate(ChannelSnapshot("e", np.ones(n - 1, complex), 0.0, 8, np.ones(n - 1)))


def test_locator_refuses_calibration_of_another_array(outdoor: EvaluationSetup) -> None:
    with pytest.raises(CalibrationError, match="made for array"):
        Locator(load_array("strong-coupling"), outdoor.calibration)


def test_too_few_subarrays_for_the_elements_is_refused(outdoor: EvaluationSetup) -> None:
    cal = outdoor.calibration
    with pytest.raises(EstimationError, match="rank-deficient"):
        Ssde(ARRAY, cal.ccc, cal.cim_far, SsdeConfig(subarrays=3))


def test_objects_outside_the_models_are_flagged(outdoor: EvaluationSetup) -> None:
    """A far object pushed through NRP, or a direction beyond the calibrated +-75 deg, is never a silent fix."""
    cal = outdoor.calibration
    locator = Locator(ARRAY, cal)
    far_snap = outdoor.meter.snapshot(far_position_m(np.deg2rad([10.0]), 3.0)[0], 8, np.random.default_rng(1))
    fix = locator.nrp.estimate(far_snap)
    assert {"low_confidence", "outside_near_model"} & set(fix.flags)
    beyond = cal.ccc.h0 * locator.ssde.equivalent.steering(np.deg2rad([84.0]), ARRAY.count)[0]
    d = locator.ssde.estimate(ChannelSnapshot("e", beyond, 0.0, 8, np.full(ARRAY.count, 1e-6)))
    assert "outside_calibrated_range" in d.flags

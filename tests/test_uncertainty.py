"""Fix uncertainty: the CRB part follows the snapshot's noise; the near covariance is in the world frame."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from polo.array import load_array
from polo.calibration.procedure import far_position_m
from polo.evaluation import EvaluationSetup, prepare
from polo.localize.locator import Locator
from polo.localize.nrp import LocationFix
from polo.localize.uncertainty import (
    FAR_CORE_FLOOR_RAD,
    FAR_FLOOR_RAD,
    core_std_rad,
    direction_core_std_rad,
    direction_crb_part_rad,
    direction_std_rad,
    location_cov_m2,
    location_crb_part_m2,
)


@pytest.fixture(scope="module")
def setup() -> tuple[EvaluationSetup, Locator]:
    s = prepare(load_array(), "outdoor", 11)
    return s, Locator(s.array, s.calibration)


def test_far_uncertainty_grows_with_noise(setup: tuple[EvaluationSetup, Locator]) -> None:
    s, locator = setup
    snap = s.meter.snapshot(far_position_m(np.deg2rad(np.array([20.0])), 4.0)[0], 8, np.random.default_rng(1))
    fix = locator.ssde.estimate(snap)
    noisy = replace(snap, noise_std=snap.noise_std * 10.0)
    assert direction_crb_part_rad(locator, noisy, fix) == pytest.approx(10 * direction_crb_part_rad(locator, snap, fix))
    assert direction_std_rad(locator, noisy, fix) > direction_std_rad(locator, snap, fix) >= FAR_FLOOR_RAD
    # the core std keeps the same CRB part under the core floor, and is recovered from the stated std
    for s_ in (snap, noisy):
        core = direction_core_std_rad(locator, s_, fix)
        assert FAR_CORE_FLOOR_RAD <= core < direction_std_rad(locator, s_, fix)
        assert core_std_rad(direction_std_rad(locator, s_, fix)) == pytest.approx(core, rel=1e-9)


def test_near_covariance_is_in_the_world_frame(setup: tuple[EvaluationSetup, Locator]) -> None:
    s, locator = setup
    # paper frame (x away from the array, y along it) = world (y, x): a tag 0.5 m broadside, 0.2 m along +x
    snap = s.meter.snapshot(np.array([0.2, 0.5, 0.0]), 8, np.random.default_rng(2))
    fix = locator.nrp.estimate(snap)
    assert fix.array_xy_m == pytest.approx([0.2, 0.5], abs=0.03)
    crb = location_crb_part_m2(locator, snap, fix)
    # broadside of a 0.8 m aperture at 0.5 m, the range (world y) is worse known than the position along it
    assert crb[1, 1] > crb[0, 0] > 0
    # the CRB of a point moved along the array grows along world x (the array sees it more obliquely)
    moved = LocationFix(fix.x_paper_m, fix.y_paper_m + 0.3, fix.reference_m, fix.peak, fix.gamma)
    assert location_crb_part_m2(locator, snap, moved)[0, 0] > crb[0, 0]
    cov = location_cov_m2(locator, snap, fix)
    assert cov.shape == (2, 2) and np.all(np.linalg.eigvalsh(cov) > 0)
    noisy = replace(snap, noise_std=snap.noise_std * 5.0)
    assert np.trace(location_crb_part_m2(locator, noisy, fix)) == pytest.approx(25 * np.trace(crb))

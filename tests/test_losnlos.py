"""LOS/NLOS recognition by direction stability (POLO III-E3)."""

from __future__ import annotations

import numpy as np
import pytest

from polo.errors import EstimationError
from polo.localize.doa import DirectionFix
from polo.localize.losnlos import recognise_los


def fix(*paths_deg: float) -> DirectionFix:
    theta = np.deg2rad(np.array(paths_deg))
    return DirectionFix(float(theta[0]), theta, np.ones(theta.size, complex), theta, np.ones(theta.size),
                        np.ones(theta.size))


def test_stable_path_is_los_even_when_weaker() -> None:
    rng = np.random.default_rng(0)
    fixes = []
    for k in range(6):
        los = 20.0 + rng.normal(0, 0.3)
        nlos = 40.0 + 1.6 * k  # a reflection swings as the robot advances
        fixes.append(fix(nlos, los) if k % 2 else fix(los, nlos))
    decision = recognise_los(fixes)
    assert abs(np.rad2deg(decision.los_bearing_rad) - 20.0) < 1.0
    assert len(decision.tracks) == 2


def test_heading_from_odometry_is_applied() -> None:
    headings = np.deg2rad([0.0, 5.0, 10.0])
    fixes = [fix(30.0 - 5.0 * k, -10.0 - 9.0 * k) for k in range(3)]
    decision = recognise_los(fixes, headings)
    assert abs(np.rad2deg(decision.los_bearing_rad) - 30.0) < 1e-6


def test_needs_two_positions() -> None:
    with pytest.raises(EstimationError, match="two robot positions"):
        recognise_los([fix(10.0)])

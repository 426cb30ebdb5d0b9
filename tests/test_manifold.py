"""SSDE on the calibrated manifold: the path reported as the object's must not depend on a wrong model order.

The channels are superpositions of the emulator's own outdoor responses (the array's physics, not the
localizer's model): a line of sight and coherent image sources, as a reflector would add them."""

from __future__ import annotations

import numpy as np
import pytest

from polo.array import load_array
from polo.errors import EstimationError
from polo.evaluation import EvaluationSetup, far_position_m, prepare
from polo.localize.ssde import MODES, Ssde, SsdeConfig
from polo.sdr.snapshot import ChannelSnapshot

ARRAY = load_array()


@pytest.fixture(scope="module")
def outdoor() -> EvaluationSetup:
    return prepare(ARRAY, "outdoor", 29)


def _multipath(setup: EvaluationSetup, los_deg: float, images: list[tuple[float, float, float]]) -> ChannelSnapshot:
    """A snapshot of a tag at ``los_deg`` (4 m) plus image sources (direction deg, relative amplitude, phase rad)."""
    rng = np.random.default_rng(3)
    theta = np.deg2rad([los_deg, *[d for d, _, _ in images]])
    snaps = setup.meter.snapshots(far_position_m(theta, 4.0), 8, rng)
    weights = np.r_[1.0, [a * np.exp(1j * p) for _, a, p in images]]
    h = sum(w * s.h for w, s in zip(weights, snaps, strict=True))
    noise = np.sqrt(sum(np.abs(w) ** 2 * s.noise_std**2 for w, s in zip(weights, snaps, strict=True)))
    return ChannelSnapshot(snaps[0].epc, h, 0.0, 8, noise)


@pytest.mark.parametrize("mode", MODES)
def test_the_object_path_survives_a_wrong_model_order(outdoor: EvaluationSetup, mode: str) -> None:
    cal = outdoor.calibration
    cases = [(12.0, [(-30.0, 0.8, 2.0), (45.0, 0.5, -1.0)]), (-25.0, [(5.0, 0.85, 0.7), (-60.0, 0.4, 2.5)]),
             (40.0, [(15.0, 0.7, -2.2), (-10.0, 0.6, 1.1), (-45.0, 0.4, 0.3)])]
    for los_deg, images in cases:
        snap = _multipath(outdoor, los_deg, images)
        for order in (1, 2, 3, 4, None):
            fix = Ssde(ARRAY, cal.ccc, cal.cim_far, SsdeConfig(mode=mode, max_paths=order)).estimate(snap)
            # four coherent paths are more than six smoothed subarrays resolve: a few degrees of bias remain,
            # but the estimate never jumps to an image (26-56 deg off with the strongest-path rule, order 1)
            assert abs(fix.theta_deg - los_deg) < 7.0, (los_deg, order, fix.theta_deg)
            if len(images) == 2 and order is None:
                assert abs(fix.theta_deg - los_deg) < 1.5, (los_deg, fix.theta_deg)


def test_outdoor_directions_stay_within_a_degree_or_two(outdoor: EvaluationSetup) -> None:
    cal = outdoor.calibration
    theta = np.deg2rad(np.arange(-60.0, 61.0, 15.0))
    snaps = outdoor.meter.snapshots(far_position_m(theta, 4.0), 8, np.random.default_rng(6))
    for mode in MODES:
        ssde = Ssde(ARRAY, cal.ccc, cal.cim_far, SsdeConfig(mode=mode))
        err = np.abs(np.rad2deg([ssde.estimate(s).theta_rad for s in snaps] - theta))
        assert np.mean(err) < 0.7 and np.max(err) < 2.0, (mode, err)


def test_unknown_path_selection_is_refused(outdoor: EvaluationSetup) -> None:
    cal = outdoor.calibration
    with pytest.raises(EstimationError, match="path selection"):
        Ssde(ARRAY, cal.ccc, cal.cim_far, SsdeConfig(path_selection="loudest"))

"""POLO's per-element channels in the joint estimate: bearings from the array carried on the antenna's support
(emulated through the channel-level TCE model, located by the calibrated SSDE pipeline), their geometry, and a
ghost they break. Only the tests read the emulator's truth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from polo.sar.bearings import Bearings, cauchy_residual, predicted_theta_rad, triangulate
from polo.sar.evaluation import measure_aoa_response
from polo.sar.isar_eval import bearing_errors_rad, carried_locator, isar_bearings, isar_run
from polo.sar.isar_sar import IsarSarConfig, isar_sar
from polo.sar.joint import joint_estimate


def test_theta_convention_and_gradient():
    antenna = np.array([[0.0, 0.0], [0.3, -0.1], [1.0, 0.5]])
    tags = np.array([[0.0, 2.0], [1.3, 1.5], [-0.5, 2.5]])
    boresight = np.full(3, np.pi / 2)
    theta, grad = predicted_theta_rad(antenna, tags, boresight)
    # straight ahead is broadside; a tag towards the array's +x (the world's +x at this boresight) is positive
    assert theta[0] == pytest.approx(0.0)
    assert theta[1] > 0 > theta[2]
    step = 1e-6
    for c in range(2):
        moved = tags.copy()
        moved[:, c] += step
        numeric = (predicted_theta_rad(antenna, moved, boresight)[0] - theta) / step
        np.testing.assert_allclose(grad[:, c], numeric, rtol=1e-4, atol=1e-7)


def test_cauchy_residual_is_linear_near_zero_bounded_far_and_its_slope_exact():
    scale = np.deg2rad(5.0)
    r = np.linspace(-1.0, 1.0, 201)
    g, slope = cauchy_residual(r, scale)
    small = np.abs(r) < 0.05 * scale
    np.testing.assert_allclose(g[small], r[small], rtol=1e-3)
    assert np.all(np.abs(g) <= np.abs(r) + 1e-12)
    assert abs(g[-1]) < 3.0 * scale        # a bearing 57 deg off weighs as one 15 deg off, not 57
    step = 1e-7
    numeric = (cauchy_residual(r + step, scale)[0] - cauchy_residual(r - step, scale)[0]) / (2 * step)
    np.testing.assert_allclose(slope, numeric, rtol=1e-5, atol=1e-7)


def test_triangulation_ignores_an_outlier():
    rng = np.random.default_rng(1)
    tag = np.array([0.4, 1.6])
    antenna = np.column_stack([np.linspace(-1.5, 1.5, 30), np.zeros(30)])
    world = np.arctan2(tag[1] - antenna[:, 1], tag[0] - antenna[:, 0]) + rng.normal(0.0, np.deg2rad(1.0), 30)
    world[7] += np.deg2rad(40.0)
    assert np.linalg.norm(triangulate(antenna, world) - tag) < 0.03


@pytest.fixture(scope="module")
def carried():
    return carried_locator(0)


@pytest.fixture(scope="module")
def line():
    return isar_run(3, "line", drift_per_m=0.1, scene="outdoor", speed_m_s=0.2)


@pytest.fixture(scope="module")
def bearings(line, carried):
    return isar_bearings(line, carried, every_s=1.0)


def test_carried_array_gives_bearings_of_every_tag(line, bearings):
    assert isinstance(bearings, Bearings)
    assert set(bearings.epc) == set(line.run.tags_m)
    assert np.all(np.diff(bearings.t_s[bearings.epc == bearings.epc[0]]) > 0)
    error_deg = np.rad2deg(np.abs(bearing_errors_rad(bearings, line)))
    assert np.median(error_deg) < 2.0
    assert np.percentile(error_deg, 90) < 6.0


def test_bearings_bring_a_target_back_from_a_ghost(line, bearings):
    """A target started 0.9 m from its place (as the room's ghost puts it) stays in that basin on phases alone;
    its bearings bring it back."""
    config = IsarSarConfig(response=measure_aoa_response(0))
    reports = line.run.reports
    initial = isar_sar(reports, line.references_m, line.start_m, config, start_t_s=0.0)
    epc = sorted(line.targets_m)[3]
    ghost = replace(initial, targets_m={**initial.targets_m, epc: line.targets_m[epc] + np.array([0.9, 0.1])})
    alone = joint_estimate(reports, line.references_m, line.start_m, ghost, config, start_t_s=0.0)
    joint = joint_estimate(reports, line.references_m, line.start_m, ghost, config, start_t_s=0.0,
                           bearings=bearings)
    assert np.linalg.norm(alone.targets_m[epc] - line.targets_m[epc]) > 0.3
    assert np.linalg.norm(joint.targets_m[epc] - line.targets_m[epc]) < 0.05
    assert joint.bearings_used > 0.9 * len(bearings)
    assert np.deg2rad(0.5) <= joint.bearing_sigma_rad < np.deg2rad(10.0)
    others = [e for e in line.targets_m if e != epc]
    with_b = np.mean([np.linalg.norm(joint.targets_m[e] - line.targets_m[e]) for e in others])
    without = np.mean([np.linalg.norm(alone.targets_m[e] - line.targets_m[e]) for e in others])
    assert with_b < without + 0.01

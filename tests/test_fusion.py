"""Bearing fusion: triangulation with covariance, NLOS rejection, degenerate geometry."""

from __future__ import annotations

import numpy as np

from polo.localize.fusion import Bearing, fuse_bearings

TARGET = np.array([1.5, 4.0])


def bearings_to(target: np.ndarray, poses: np.ndarray, std_rad: float, rng: np.random.Generator) -> list[Bearing]:
    out = []
    for p in poses:
        d = target - p
        out.append(Bearing(p, np.eye(2) * 1e-4, float(np.arctan2(d[0], d[1]) + rng.normal(0, std_rad)), std_rad))
    return out


def poses_along_path() -> np.ndarray:
    return np.column_stack([np.linspace(-1.0, 1.5, 8), np.linspace(0.0, 1.5, 8)])


def test_recovers_point_with_consistent_covariance() -> None:
    rng = np.random.default_rng(1)
    std = np.deg2rad(1.0)
    errors, sigmas, rejected = [], [], 0
    for _ in range(200):
        fused = fuse_bearings(bearings_to(TARGET, poses_along_path(), std, rng))
        assert fused.observable
        rejected += len(fused.rejected)
        errors.append(fused.position_m - TARGET)
        sigmas.append(np.sqrt(np.diag(fused.cov_m2)))
    assert rejected < 0.03 * 200 * 8  # a 3-sigma gate on Gaussian bearings drops few
    errors_arr = np.array(errors)
    assert np.linalg.norm(np.mean(errors_arr, axis=0)) < 0.05
    # the covariance predicts the scatter of the estimate (within 30 %)
    ratio = np.std(errors_arr, axis=0) / np.mean(sigmas, axis=0)
    assert np.all((ratio > 0.7) & (ratio < 1.3)), ratio


def test_rejects_an_injected_nlos_bearing() -> None:
    rng = np.random.default_rng(2)
    bearings = bearings_to(TARGET, poses_along_path(), np.deg2rad(1.0), rng)
    bad = bearings[3]
    bearings[3] = Bearing(bad.pose_xy_m, bad.pose_cov_m2, bad.bearing_rad + np.deg2rad(25.0), bad.std_rad)
    fused = fuse_bearings(bearings)
    assert fused.observable
    assert fused.rejected == (3,)
    assert 3 not in fused.used and len(fused.used) == 7
    assert np.linalg.norm(fused.position_m - TARGET) < 0.3


def test_odometry_error_widens_the_bearings() -> None:
    rng = np.random.default_rng(3)
    tight = fuse_bearings(bearings_to(TARGET, poses_along_path(), np.deg2rad(1.0), rng))
    loose = fuse_bearings([Bearing(b.pose_xy_m, np.eye(2) * 0.1**2, b.bearing_rad, b.std_rad, np.deg2rad(2.0))
                           for b in bearings_to(TARGET, poses_along_path(), np.deg2rad(1.0), rng)])
    assert np.trace(loose.cov_m2) > 2 * np.trace(tight.cov_m2)


def test_degenerate_geometry_is_not_yet_observable() -> None:
    rng = np.random.default_rng(4)
    assert not fuse_bearings([]).observable
    one = fuse_bearings(bearings_to(TARGET, poses_along_path()[:1], 0.01, rng))
    assert not one.observable and "fewer than 2" in one.reason
    # every pose on the bearing line: the rays coincide
    u = TARGET / np.linalg.norm(TARGET)
    on_line = np.outer(np.linspace(0.0, 2.0, 5), u)
    fused = fuse_bearings(bearings_to(TARGET, on_line, 0.0, rng))
    assert not fused.observable
    assert np.all(np.isnan(fused.position_m)) or np.max(np.linalg.eigvalsh(fused.cov_m2)) > 1.0

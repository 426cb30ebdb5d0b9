"""Bearing fusion: triangulation with covariance, NLOS rejection, heading drift, degenerate geometry, and the
static sources of multipath bearings."""

from __future__ import annotations

import numpy as np

from polo.localize.fusion import Bearing, FusionConfig, PathBearings, fuse_bearings, path_sources, wrap_rad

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
    """Position error accumulated between a pose and the latest widens its ray; error common to all (the
    same covariance everywhere: the odometry frame absorbs it) does not."""
    rng = np.random.default_rng(3)
    tight = fuse_bearings(bearings_to(TARGET, poses_along_path(), np.deg2rad(1.0), rng))
    grown = [Bearing(b.pose_xy_m, np.eye(2) * (0.05 * k) ** 2, b.bearing_rad, b.std_rad)
             for k, b in enumerate(bearings_to(TARGET, poses_along_path(), np.deg2rad(1.0), rng))]
    common = [Bearing(b.pose_xy_m, np.eye(2) * 0.3**2, b.bearing_rad, b.std_rad, np.deg2rad(5.0))
              for b in bearings_to(TARGET, poses_along_path(), np.deg2rad(1.0), rng)]
    assert np.trace(fuse_bearings(grown).cov_m2) > 2 * np.trace(tight.cov_m2)
    assert np.trace(fuse_bearings(common).cov_m2) < 2 * np.trace(tight.cov_m2)


def test_heading_drift_is_estimated_with_the_position() -> None:
    """Bearings turned by a heading error that grows along the path (a systematic rate, UMBmark's dominant
    odometry error) are fused better when the drift is a parameter than when it is ignored."""
    rng = np.random.default_rng(5)
    poses = poses_along_path()
    travelled = np.r_[0.0, np.cumsum(np.hypot(*np.diff(poses, axis=0).T))]
    rate_std = np.deg2rad(1.0)  # per metre
    heading_std = rate_std * travelled
    with_drift, without = [], []
    for _ in range(100):
        rate = rng.normal(0.0, rate_std)
        error = rate * (travelled - travelled[-1])  # relative to the latest pose
        bearings = [Bearing(b.pose_xy_m, b.pose_cov_m2, b.bearing_rad + e, b.std_rad, float(h))
                    for b, e, h in zip(bearings_to(TARGET, poses, np.deg2rad(0.3), rng), error, heading_std,
                                       strict=True)]
        with_drift.append(np.linalg.norm(fuse_bearings(bearings).position_m - TARGET))
        without.append(np.linalg.norm(fuse_bearings(bearings, FusionConfig(estimate_drift=False)).position_m - TARGET))
    assert np.sqrt(np.mean(np.square(with_drift))) < 0.7 * np.sqrt(np.mean(np.square(without)))


def test_a_crossing_of_two_rays_or_next_to_the_robot_is_not_observable() -> None:
    """Two rays always cross, a wrong one included, and a crossing within a far fix's minimum range
    contradicts the fix: neither is reported as a position."""
    rng = np.random.default_rng(6)
    two = fuse_bearings(bearings_to(TARGET, poses_along_path()[[0, -1]], np.deg2rad(0.5), rng))
    assert not two.observable and "needed" in two.reason
    near = np.array([0.2, 1.9])  # 0.4 m from the last pose
    close = fuse_bearings(bearings_to(near, poses_along_path()[:5] * 0.2 + [0.0, 1.5], np.deg2rad(0.5), rng))
    assert not close.observable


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


def test_the_nearest_static_source_of_multipath_bearings_is_the_tag() -> None:
    """A tag and its mirror image in a wall (a reflection's source, stronger here: the LOS is shadowed) seen
    from poses along a path: the paths' rays meet at both, and the direct path's source is the nearer."""
    rng = np.random.default_rng(7)
    tag = np.array([1.5, 3.0])
    image = np.array([2 * 3.0 - tag[0], tag[1]])  # wall at x = 3.0
    std = np.deg2rad(1.0)
    fixes = []
    for k, p in enumerate(np.column_stack([np.linspace(0.0, 1.0, 8), np.linspace(0.0, 0.9, 8)])):
        b = [float(np.arctan2(*(s - p)) + rng.normal(0, std)) for s in (image, tag)]
        if k % 3 == 2:
            b = b[:1]  # the weak direct path is not resolved at every pose
        fixes.append(PathBearings(p, np.eye(2) * 1e-4, np.array(b), std))
    sources = path_sources(fixes)
    assert len(sources) == 2
    ranges = [np.linalg.norm(f.position_m - fixes[-1].pose_xy_m) for _, f in sources]
    j, nearest = sources[int(np.argmin(ranges))]
    assert j == 1 and np.linalg.norm(nearest.position_m - tag) < 0.3
    assert abs(wrap_rad(fixes[-1].bearings_rad[j] - np.arctan2(*(tag - fixes[-1].pose_xy_m)))) < 3 * std

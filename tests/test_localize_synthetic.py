"""SSDE, NRP and baselines on an ideal, coupling-free array: the algorithms themselves, against exact geometry."""

from __future__ import annotations

import numpy as np
import pytest

from polo.array import load_array
from polo.calibration.model import CccReference, CimFar, CimNear
from polo.errors import EstimationError
from polo.localize.arraytrack import ArrayTrack
from polo.localize.music import count_paths, minimum_subarrays, smoothed_covariance
from polo.localize.nrp import Nrp, NrpConfig
from polo.localize.rfly import RFly
from polo.localize.ssde import Ssde, SsdeConfig
from polo.peaks import find_peaks_1d
from polo.sdr.snapshot import ChannelSnapshot

ARRAY = load_array()
N = ARRAY.count


def plane(theta_deg: float) -> np.ndarray:
    return np.exp(1j * ARRAY.wavenumber_rad_m * ARRAY.element_x_m * np.sin(np.deg2rad(theta_deg)))


def ideal_far_model() -> CimFar:
    theta = np.deg2rad(np.arange(-75.0, 75.5, 1.0))
    return CimFar(theta, np.stack([plane(np.rad2deg(t)) for t in theta]), distance_m=1e9)


def snapshot(h: np.ndarray, noise: float = 1e-4) -> ChannelSnapshot:
    return ChannelSnapshot("e", h, 0.0, 8, np.full(N, noise))


CCC = CccReference(np.ones(N, complex), 1e9)


def test_smoothing_needs_enough_elements() -> None:
    assert minimum_subarrays(11) == 6
    with pytest.raises(EstimationError):
        smoothed_covariance(np.ones(3, complex), 3)


def test_path_count_from_noise_edge() -> None:
    rng = np.random.default_rng(1)
    h = 1.0 * plane(-20) + 0.6 * plane(25) + 1e-3 * (rng.standard_normal(N) + 1j * rng.standard_normal(N))
    eig = np.sort(np.linalg.eigvalsh(smoothed_covariance(h, 6)))[::-1]
    assert count_paths(eig, noise_power=1e-6, model_error=1e-3) == 2
    assert count_paths(eig, noise_power=1.0, model_error=1e-3) == 1


@pytest.mark.parametrize("mode", ["equivalent", "interpolated"])
def test_ssde_resolves_coherent_paths(mode: str) -> None:
    ssde = Ssde(ARRAY, CCC, ideal_far_model(), SsdeConfig(mode=mode))
    h = plane(-33.3) + 0.5 * np.exp(1j * 0.7) * plane(41.0)
    fix = ssde.estimate(snapshot(h))
    assert abs(fix.theta_deg - (-33.3)) < 0.05
    assert np.min(np.abs(np.rad2deg(fix.paths_theta_rad) - 41.0)) < 0.2


def test_arraytrack_equals_ssde_without_coupling() -> None:
    h = plane(12.34)
    a = ArrayTrack(ARRAY, CCC).estimate(snapshot(h)).theta_deg
    s = Ssde(ARRAY, CCC, ideal_far_model()).estimate(snapshot(h)).theta_deg
    assert abs(a - 12.34) < 0.02 and abs(s - 12.34) < 0.02


def test_ssde_rejects_nan() -> None:
    h = plane(0.0)
    h[3] = np.nan
    with pytest.raises(EstimationError, match="NaN"):
        Ssde(ARRAY, CCC, ideal_far_model()).estimate(snapshot(h))


def ideal_near_model() -> CimNear:
    x = np.arange(21) * 0.05
    y = -0.5 + np.arange(21) * 0.05
    xx, yy = np.meshgrid(x, y, indexing="ij")
    h = ARRAY.ideal_channel(np.stack([yy, xx], axis=-1))
    return CimNear(x, y, h, xx >= 0.1)


@pytest.mark.parametrize("xy", [(0.13, 0.52), (-0.31, 0.83), (0.02, 0.41)])
def test_nrp_and_rfly_locate_exactly_without_coupling(xy: tuple[float, float]) -> None:
    """The truth in the array frame (x along the array, y away from it), as every user reads the fix."""
    h = ARRAY.ideal_channel(np.array(xy))
    model = ideal_near_model()
    nrp = Nrp(ARRAY, CCC, model, NrpConfig(cancel_paths=0))
    for fix in (nrp.estimate(snapshot(h)), RFly(ARRAY, CCC, model).estimate(snapshot(h))):
        assert np.hypot(*(fix.array_xy_m - xy)) < 2e-3
        assert (fix.x_paper_m, fix.y_paper_m) == (fix.array_xy_m[1], fix.array_xy_m[0])  # NRP's own frame: Fig. 11b


@pytest.mark.parametrize("mode", ["equivalent", "interpolated"])
def test_an_invalid_snapshot_is_refused_not_located(mode: str) -> None:
    """The receiver's 'invalid' snapshot (h = 0, no noise estimate) must not become the 0-degree reference."""
    ssde = Ssde(ARRAY, CCC, ideal_far_model(), SsdeConfig(mode=mode))
    dead = ChannelSnapshot("e", np.zeros(N, complex), 0.0, 8, np.full(N, np.inf), ("invalid",))
    with pytest.raises(EstimationError, match="unusable"):
        ssde.estimate(dead)
    with pytest.raises(EstimationError, match="unusable"):
        Nrp(ARRAY, CCC, ideal_near_model(), NrpConfig(cancel_paths=0)).estimate(dead)


def test_interpolated_mode_checks_the_subarrays_too() -> None:
    with pytest.raises(EstimationError, match="rank-deficient"):
        Ssde(ARRAY, CCC, ideal_far_model(), SsdeConfig(mode="interpolated", subarrays=2))


def test_search_is_limited_to_the_calibrated_span_and_flags_its_edge() -> None:
    theta = np.deg2rad(np.arange(-40.0, 40.5, 1.0))
    narrow = CimFar(theta, np.stack([plane(np.rad2deg(t)) for t in theta]), distance_m=1e9)
    fix = Ssde(ARRAY, CCC, narrow).estimate(snapshot(plane(60.0)))
    assert "outside_calibrated_range" in fix.flags
    inside = Ssde(ARRAY, CCC, narrow, SsdeConfig(search_min_deg=-75.0, search_max_deg=30.0)).estimate(
        snapshot(plane(-20.0)))
    assert abs(inside.theta_deg + 20.0) < 0.05 and not inside.flags


def test_nrp_never_returns_nan_in_the_unmeasured_strip() -> None:
    h = ARRAY.ideal_channel(np.array([0.1, 0.06]))  # paper (0.06, 0.10): in front of the first measured row
    def far(theta: np.ndarray) -> np.ndarray:
        return np.exp(1j * ARRAY.wavenumber_rad_m * np.outer(np.sin(theta), ARRAY.element_x_m))

    fix = Nrp(ARRAY, CCC, ideal_near_model(), NrpConfig(), far_manifold=far).estimate_calibrated(h)
    assert np.all(np.isfinite(fix.array_xy_m))
    assert "outside_near_model" in fix.flags


def test_peaks_are_interior_maxima_unless_the_spectrum_has_none() -> None:
    """`find_peaks_1d` as its docstring says: the ends are not maxima, a flat top counts once at its first
    sample, and a monotonic spectrum gives its global maximum, an end."""
    rising_edge = np.array([0.0, 2.0, 1.0, 3.0, 3.0, 1.0, 4.0, 5.0])
    assert find_peaks_1d(rising_edge, 5).tolist() == [3, 1]
    assert find_peaks_1d(rising_edge, 1).tolist() == [3]
    assert find_peaks_1d(np.arange(6.0), 2).tolist() == [5]
    assert find_peaks_1d(np.arange(6.0)[::-1], 2).tolist() == [0]

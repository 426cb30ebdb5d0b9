"""POLO Observation 1 and 2 (Fig. 10): anisotropic coupling comes out of the electromagnetic model."""

import dataclasses

import numpy as np
import pytest

from polo.array import load_array
from polo.sdr.emulator.physics import ArrayPhysics
from polo.sdr.emulator.scene import make_scene

FAR_M = 6.0
FAR_DIRECTIONS_DEG = (-10.0, -30.0, -50.0)
NEAR_POINTS_M = ((0.0, 0.4, 0.0), (0.0, 0.7, 0.0), (0.0, 1.0, 0.0))   # paper (0.4, 0) .. (1, 0) m


def far_point(theta_deg: float) -> np.ndarray:
    th = np.radians(theta_deg)
    return np.array([FAR_M * np.sin(th), FAR_M * np.cos(th), 0.0])


def calibrated_deviation(physics: ArrayPhysics, point: np.ndarray) -> np.ndarray:
    """CCC-calibrated phase minus the ideal phase, mean reference removed (rad, (N,))."""
    scene = make_scene("outdoor").without_multipath().without_drift()
    n = physics.array.count
    states = np.vstack([np.zeros(n, dtype=bool), np.eye(n, dtype=bool)])

    def tce(p: np.ndarray) -> np.ndarray:
        r = physics.received(p, scene, states)
        return r[1:] - r[0]

    ref = far_point(0.0)
    calibrated = tce(point) / tce(ref)
    ideal = physics.array.ideal_channel(point) / physics.array.ideal_channel(ref)
    dev = calibrated * np.conj(ideal)
    return np.angle(dev * np.conj(np.mean(dev / np.abs(dev))))


@pytest.fixture(scope="module")
def default_physics():
    return ArrayPhysics.build(load_array())


def deviations(physics, points):
    return np.array([calibrated_deviation(physics, np.asarray(p)) for p in points])


def test_observation_1_far_deviations_differ_per_element_and_reach_about_a_radian(default_physics):
    dev = deviations(default_physics, [far_point(t) for t in FAR_DIRECTIONS_DEG])
    assert np.abs(dev).max() > 0.5
    assert np.all(np.std(dev, axis=1) > 0.1)


def test_observation_2_far_deviations_change_with_direction(default_physics):
    dev = deviations(default_physics, [far_point(t) for t in FAR_DIRECTIONS_DEG])
    for a in range(3):
        for b in range(a + 1, 3):
            assert np.sqrt(np.mean(np.angle(np.exp(1j * (dev[a] - dev[b]))) ** 2)) > 0.1


def test_observation_1_and_2_near(default_physics):
    dev = deviations(default_physics, NEAR_POINTS_M)
    assert np.abs(dev).max() > 0.2
    assert np.all(np.std(dev, axis=1) > 0.05)

    def rms(a: int, b: int) -> float:
        return float(np.sqrt(np.mean(np.angle(np.exp(1j * (dev[a] - dev[b]))) ** 2)))

    # the change is largest between 0.4 m and 1 m; neighbours still differ by more than the
    # weak-coupling model's residue (< 0.02 rad)
    assert rms(0, 2) > 0.1
    assert rms(0, 1) > 0.03 and rms(1, 2) > 0.03


def test_weakly_coupled_array_follows_the_ideal_phases():
    # the deviations come from coupling (between elements, and with the resonant receiver antenna that
    # re-radiates onto them): 3 cm dipoles with the receiver 3 m away leave almost the ideal phases
    base = load_array()
    weak = dataclasses.replace(base, dipole_length_m=0.03, receiver_position_m=(0.0, -3.0, 0.0),
                               source_text=base.source_text + "\n# weak-coupling test\n")
    physics = ArrayPhysics.build(weak, spread=False)
    dev = deviations(physics, [far_point(t) for t in FAR_DIRECTIONS_DEG] + [np.array(p) for p in NEAR_POINTS_M])
    assert np.abs(dev).max() < 0.03


def test_strong_coupling_variant_is_stronger(default_physics):
    strong = ArrayPhysics.build(load_array("strong-coupling"))
    points = [far_point(t) for t in FAR_DIRECTIONS_DEG]
    assert np.abs(deviations(strong, points)).max() > 1.5 * np.abs(deviations(default_physics, points)).max()

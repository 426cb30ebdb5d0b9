"""The line of sight chosen by its delay over a hopping reader's channels (polo.localize.delay), on synthetic
channels whose paths, delays and per-dwell phases are known."""

from __future__ import annotations

import numpy as np
import pytest

from polo.array import SPEED_OF_LIGHT_M_S
from polo.localize.delay import DelayConfig, delay_choice, relative_delay_s
from polo.sdr.gen2.regions import channel_plan

SPACING_M = 0.08
ELEMENTS = 11
GRID_RAD = np.deg2rad(np.arange(-75.0, 75.01, 0.25))


def manifold(frequency_hz: np.ndarray, theta_rad: np.ndarray) -> np.ndarray:
    """A uniform linear array's steering vectors (L, G, N) on each carrier."""
    k = 2.0 * np.pi * frequency_hz / SPEED_OF_LIGHT_M_S
    return np.exp(1j * k[:, None, None] * SPACING_M * np.sin(theta_rad)[None, :, None] * np.arange(ELEMENTS))


def channels(frequency_hz: np.ndarray, theta_deg: list[float], gain: list[float], excess_m: list[float],
             rng: np.random.Generator, displacement_m: np.ndarray | None = None, noise: float = 0.02) -> np.ndarray:
    """h_l = c_l sum_k g_k exp(-j k_l L_k) a_l(theta_k) + noise, with an unknown phase c_l per dwell (the reader's
    and the receiver's retuning) and, when the array moved by p_l, each path's length shortened by u_k . p_l."""
    theta = np.deg2rad(theta_deg)
    k = 2.0 * np.pi * frequency_hz / SPEED_OF_LIGHT_M_S
    length = np.asarray(excess_m)[None, :] * np.ones((frequency_hz.size, 1))
    if displacement_m is not None:
        length = length - displacement_m @ np.stack([np.sin(theta), np.cos(theta)])
    amp = np.asarray(gain)[None, :] * np.exp(-1j * k[:, None] * length)                  # (L, K)
    h = np.einsum("lk,lkn->ln", amp, manifold(frequency_hz, theta))
    dwell = np.exp(2j * np.pi * rng.random(frequency_hz.size))[:, None]
    return dwell * h + noise * (rng.standard_normal(h.shape) + 1j * rng.standard_normal(h.shape))


def test_earliest_path_is_taken_over_a_stronger_wall_image() -> None:
    """The aisle's case: a wall image 2 dB above the line of sight, 35 deg off it, 1.3 m longer, and a weaker
    second image: the strongest path is the image, the delays over the FCC band pick the line of sight."""
    f = channel_plan("fcc").centres_hz
    rng = np.random.default_rng(3)
    h = channels(f, [10.0, -25.0, 48.0], [1.0, 1.26, 0.6], [0.0, 1.3, 2.1], rng)
    paths = delay_choice(manifold(f, GRID_RAD), h, f, GRID_RAD)
    strongest = int(np.argmax(paths.power))
    assert np.rad2deg(paths.theta_rad[strongest]) == pytest.approx(-25.0, abs=0.5)
    assert np.rad2deg(paths.theta_rad[paths.chosen]) == pytest.approx(10.0, abs=0.3)
    assert paths.resolved
    # the line of sight leads the image by its 1.3 m excess path
    assert paths.delay_s[paths.chosen] * SPEED_OF_LIGHT_M_S == pytest.approx(-1.3, abs=0.1)


def test_delay_ignores_the_phase_of_each_dwell() -> None:
    f = channel_plan("fcc").centres_hz
    k = 2.0 * np.pi * f / SPEED_OF_LIGHT_M_S
    z = 0.5 * np.exp(-1j * k * 1.3) * np.exp(1j * 0.7)
    tau, std = relative_delay_s(z, f, DelayConfig())
    assert tau * SPEED_OF_LIGHT_M_S == pytest.approx(1.3, abs=0.01)
    assert std < 1e-12
    # a common phase per dwell cancels in the product of two paths' amplitudes
    dwell = np.exp(2j * np.pi * np.random.default_rng(1).random(f.size))
    g_los, g_image = dwell * 1.0, dwell * z
    assert relative_delay_s(g_image * g_los.conj(), f, DelayConfig())[0] == pytest.approx(tau, abs=1e-12)


def test_motion_is_taken_out_of_the_paths_phases() -> None:
    """The robot drives 0.5 m towards the line of sight while the reader hops: each path's phase moves by
    k u . p, far more than the 1.3 m excess path turns it across the band; the odometry takes that out."""
    f = channel_plan("fcc").centres_hz[np.random.default_rng(5).permutation(50)]
    s = np.linspace(0.0, 0.5, f.size)
    p = s[:, None] * np.array([np.sin(np.deg2rad(10.0)), np.cos(np.deg2rad(10.0))])
    h = channels(f, [10.0, -25.0], [1.0, 1.26], [0.0, 1.3], np.random.default_rng(6), displacement_m=p)
    tables = manifold(f, GRID_RAD)
    moved = delay_choice(tables, h, f, GRID_RAD, DelayConfig(paths=2), displacement_m=p)
    assert np.rad2deg(moved.theta_rad[moved.chosen]) == pytest.approx(10.0, abs=0.5)
    assert moved.delay_s[moved.chosen] * SPEED_OF_LIGHT_M_S == pytest.approx(-1.3, abs=0.15)
    unmoved = delay_choice(tables, h, f, GRID_RAD, DelayConfig(paths=2))
    assert abs(unmoved.delay_s[unmoved.chosen] * SPEED_OF_LIGHT_M_S + 1.3) > 0.5


def test_no_choice_without_a_band() -> None:
    """All looks on nearly one carrier: the delays are not resolved and the strongest path is kept."""
    f = 915e6 + np.linspace(0.0, 10e3, 20)
    h = channels(f, [10.0, -25.0], [1.0, 1.26], [0.0, 1.3], np.random.default_rng(2), noise=0.05)
    paths = delay_choice(manifold(f, GRID_RAD), h, f, GRID_RAD, DelayConfig(paths=2))
    assert not paths.resolved
    assert paths.chosen == int(np.argmax(paths.power))

"""Cramer-Rao bound on a single path's direction for one channel snapshot (deterministic signal model).

For h = s a(theta) + w with white complex noise of power sigma^2 per element, the bound is
var(theta) >= sigma^2 / (2 |s|^2 ||P_a^perp da/dtheta||^2) (Stoica & Nehorai, IEEE T-ASSP 1989, single snapshot).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def direction_crb_rad(
    manifold: Callable[[np.ndarray], np.ndarray], theta_rad: float, amplitude: complex, noise_power: float
) -> float:
    """Standard deviation bound (radians) on theta for a path of complex ``amplitude`` on ``manifold``."""
    step = 1e-5
    a_m, a0, a_p = manifold(np.array([theta_rad - step, theta_rad, theta_rad + step]))
    derivative = (a_p - a_m) / (2 * step)
    projected = derivative - a0 * (a0.conj() @ derivative) / (a0.conj() @ a0)
    fisher = 2.0 * abs(amplitude) ** 2 * float(np.real(projected.conj() @ projected)) / noise_power
    return float(1.0 / np.sqrt(fisher))

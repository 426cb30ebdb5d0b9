"""Pictures of a calibration file (matplotlib, no display needed): each element's coupling phase deviation
against direction (POLO Fig. 10) and the equivalent spacing d_v(theta) (POLO eq. 13, Fig. 20)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from polo.array import ArrayDefinition
from polo.calibration.model import Calibration, plane_wave
from polo.localize.equivalent_array import EquivalentArray


def coupling_figures(array: ArrayDefinition, calibration: Calibration, out: Path) -> list[Path]:
    """Write ``phase_deviation.png`` and ``equivalent_spacing.png`` into ``out``; returns their paths."""
    from polo.plots import pyplot, save_figure

    plt = pyplot()
    far = calibration.cim_far
    theta_deg = np.rad2deg(far.theta_rad)
    # Deviation from the coupling-free plane wave (the paper's "theo" lines), the mean element phase removed.
    dev = far.h * np.conj(plane_wave(array, far.theta_rad)) if not np.isfinite(far.distance_m) else far.h
    dev = dev * np.conj(np.exp(1j * np.angle(dev.sum(axis=1, keepdims=True))))
    fig, ax = plt.subplots(figsize=(6, 4))
    for i in range(far.h.shape[1]):
        ax.plot(theta_deg, np.rad2deg(np.angle(dev[:, i])), lw=1, label=f"{i + 1}")
    ax.set_xlabel("direction (deg)")
    ax.set_ylabel("phase deviation (deg)")
    ax.set_title(f"anisotropic coupling, array '{array.name}'")
    ax.grid(alpha=0.3)
    ax.legend(title="element", ncol=4, fontsize=7)
    paths = [save_figure(fig, out / "phase_deviation.png")]
    eq = EquivalentArray.fit(far, array.wavelength_m, array.spacing_m)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(theta_deg, 100 * eq.spacing_v_m, label="d_v (eq. 13)")
    ax.axhline(100 * array.spacing_m, color="k", ls="--", label="element spacing d")
    ax.set_xlabel("direction (deg)")
    ax.set_ylabel("equivalent spacing (cm)")
    ax.set_title(f"equivalent uniform array, array '{array.name}'")
    ax.grid(alpha=0.3)
    ax.legend()
    paths.append(save_figure(fig, out / "equivalent_spacing.png"))
    return paths


"""The paper's pictures from an evaluation, as PNG files (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from polo.calibration.model import Calibration
from polo.localize.doa import DirectionFix
from polo.localize.equivalent_array import EquivalentArray
from polo.localize.nrp import LocationFix


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    pyplot().close(fig)
    return path


def _cdf(ax, errors: np.ndarray, label: str) -> None:
    x = np.sort(errors)
    ax.step(x, np.arange(1, x.size + 1) / x.size, where="post", label=label)


def error_cdf(path: Path, curves: dict[str, np.ndarray], xlabel: str, title: str) -> Path:
    """Error CDFs side by side (POLO Fig. 22, 25)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for label, errors in curves.items():
        _cdf(ax, errors, label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("CDF")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, path)


def music_spectrum(path: Path, fix: DirectionFix, truth_rad: float) -> Path:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    spectrum_db = 10 * np.log10(fix.spectrum / np.max(fix.spectrum))
    ax.plot(np.rad2deg(fix.grid_theta_rad), spectrum_db)
    ax.axvline(np.rad2deg(truth_rad), color="k", ls="--", label="truth")
    ax.axvline(fix.theta_deg, color="r", ls=":", label="estimate")
    ax.set_xlabel("direction (deg)")
    ax.set_ylabel("MUSIC spectrum (dB)")
    ax.legend()
    return save_figure(fig, path)


def similarity_map(path: Path, calibration: Calibration, fix: LocationFix, truth_m: np.ndarray) -> Path:
    """Gamma(x_l, y_l) over the reference grid (POLO Fig. 15)."""
    plt = pyplot()
    cim = calibration.cim_near
    fig, ax = plt.subplots(figsize=(4.5, 4))
    mesh = ax.pcolormesh(cim.y_m, cim.x_m, fix.gamma, shading="nearest", vmin=0, vmax=1)
    ax.plot(truth_m[1], truth_m[0], "w+", ms=12, label="truth")
    ax.plot(fix.y_m, fix.x_m, "rx", ms=8, label="NRP")
    ax.set_xlabel("y (m, along the array)")
    ax.set_ylabel("x (m, away from the array)")
    fig.colorbar(mesh, ax=ax, label="Gamma")
    ax.legend(loc="lower right")
    return save_figure(fig, path)


def equivalent_spacing(path: Path, equivalent: EquivalentArray) -> Path:
    """d_v(theta) (POLO Fig. 20)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(np.rad2deg(equivalent.theta_rad), 100 * equivalent.spacing_v_m)
    ax.axhline(100 * equivalent.spacing_m, color="k", ls="--", lw=0.8, label="physical spacing")
    ax.set_xlabel("direction (deg)")
    ax.set_ylabel("d_v (cm)")
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, path)

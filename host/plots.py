"""The paper's pictures from an evaluation, as PNG files (matplotlib, no display needed).

A figure is rendered whole in memory and written through a temporary and a rename
(`polo.calibration.fileformat.write_atomically`): an existing figure at the path is replaced only by a whole
new one, and a run killed while saving leaves the old one, never half a figure.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from polo.calibration.fileformat import write_atomically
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
    """Write ``fig`` to ``path`` atomically (its folder made if missing), in the format its suffix names (PNG
    without one), and close it."""
    path = Path(path)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    try:
        fig.savefig(buffer, format=path.suffix.lstrip(".").lower() or "png", dpi=120)
    finally:
        pyplot().close(fig)
    return write_atomically(path, buffer.getvalue())


# A CDF's x axis ends a little past the largest curve's 95th percentile, so one method's outliers (a baseline
# 140 deg off) do not squeeze every curve against the axis; the legend counts what lies beyond.
CDF_AXIS_QUANTILE = 0.95


def draw_error_cdf(ax, curves: Mapping[str, np.ndarray], xlabel: str,
                   unanswered: Mapping[str, int] | None = None) -> None:
    """Error CDFs on ``ax``, each labelled with its count n, what lies beyond the axis and the objects the method
    gave no answer for (``unanswered``, by label)."""
    finite = {label: np.sort(np.asarray(e, dtype=float)[np.isfinite(e)]) for label, e in curves.items()}
    ends = [float(np.quantile(x, CDF_AXIS_QUANTILE)) for x in finite.values() if x.size]
    right = 1.1 * max(ends) if ends and max(ends) > 0 else None
    for label, x in finite.items():
        notes = [f"n={x.size}"]
        beyond = int(np.sum(x > right)) if right is not None else 0
        if beyond:
            notes.append(f"{beyond} beyond {right:.3g}")
        missing = (unanswered or {}).get(label, 0)
        if missing:
            notes.append(f"{missing} unanswered")
        ax.step(x, np.arange(1, x.size + 1) / max(x.size + missing, 1), where="post",
                label=f"{label} ({', '.join(notes)})")
    if right is not None:
        ax.set_xlim(0.0, right)
    ax.set_ylim(0.0, 1.0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction of objects within the error")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small", loc="lower right")


def error_cdf(path: Path, curves: dict[str, np.ndarray], xlabel: str, title: str,
              unanswered: Mapping[str, int] | None = None) -> Path:
    """Error CDFs side by side (POLO Fig. 22, 25); an unanswered object counts as beyond every error."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    draw_error_cdf(ax, curves, xlabel, unanswered)
    ax.set_title(title)
    return save_figure(fig, path)


def music_spectrum(path: Path, fix: DirectionFix, truth_rad: float, title: str = "MUSIC spectrum") -> Path:
    """The spectrum of one fix with the truth and the estimate marked; ``title`` names its object."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    spectrum_db = 10 * np.log10(fix.spectrum / np.max(fix.spectrum))
    ax.plot(np.rad2deg(fix.grid_theta_rad), spectrum_db)
    ax.axvline(np.rad2deg(truth_rad), color="k", ls="--", label="truth")
    ax.axvline(fix.theta_deg, color="r", ls=":", label="estimate")
    ax.set_xlabel("direction (deg)")
    ax.set_ylabel("MUSIC spectrum (dB)")
    ax.set_title(title)
    ax.legend()
    return save_figure(fig, path)


def similarity_map(path: Path, calibration: Calibration, fix: LocationFix, truth_m: np.ndarray) -> Path:
    """The similarity Gamma(x_l, y_l) over the reference grid (POLO Fig. 15), in the paper's frame (x away from
    the array, y along it), the truth and NRP's estimate marked."""
    plt = pyplot()
    cim = calibration.cim_near
    fig, ax = plt.subplots(figsize=(4.5, 4))
    mesh = ax.pcolormesh(cim.y_m, cim.x_m, fix.gamma, shading="nearest", vmin=0, vmax=1)
    ax.plot(truth_m[1], truth_m[0], "+", color="white", mec="black", mew=2.5, ms=14, label="truth")
    ax.plot(truth_m[1], truth_m[0], "+", color="white", mew=1.2, ms=14)
    ax.plot(fix.y_m, fix.x_m, "rx", ms=8, mew=2, label="NRP")
    ax.set_xlabel("y (m, paper frame: along the array)")
    ax.set_ylabel("x (m, paper frame: away from the array)")
    fig.colorbar(mesh, ax=ax, label="similarity \u0393")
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

"""The paper's pictures from an evaluation, as PNG, PDF or SVG files (matplotlib, no display needed).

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
from polo.calibration.model import CimNear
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
# The formats a figure may be written in (`--plot-format`): raster for a quick look, vector for a paper.
PLOT_FORMATS = ("png", "pdf", "svg")
# Curves told apart by line style as well as colour, so that a figure printed in grey stays readable.
_LINE_STYLES = ("-", "--", "-.", ":")


def draw_error_cdf(ax, curves: Mapping[str, np.ndarray], xlabel: str,
                   unanswered: Mapping[str, int] | None = None) -> None:
    """Error CDFs on ``ax``, each labelled with its count n, what lies beyond the axis and the objects the method
    gave no answer for (``unanswered``, by label)."""
    finite = {label: np.sort(np.asarray(e, dtype=float)[np.isfinite(e)]) for label, e in curves.items()}
    ends = [float(np.quantile(x, CDF_AXIS_QUANTILE)) for x in finite.values() if x.size]
    right = 1.1 * max(ends) if ends and max(ends) > 0 else None
    for index, (label, x) in enumerate(finite.items()):
        notes = [f"n={x.size}"]
        beyond = int(np.sum(x > right)) if right is not None else 0
        if beyond:
            notes.append(f"{beyond} beyond {right:.3g}")
        missing = (unanswered or {}).get(label, 0)
        if missing:
            notes.append(f"{missing} unanswered")
        ax.step(x, np.arange(1, x.size + 1) / max(x.size + missing, 1), where="post",
                ls=_LINE_STYLES[index % len(_LINE_STYLES)], label=f"{label} ({', '.join(notes)})")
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


def draw_music_spectrum(ax, fix: DirectionFix, truth_rad: float, title: str) -> None:
    """The MUSIC pseudo-spectrum P(theta) (POLO eq. 18) of one fix on ``ax``, with the truth and the estimate
    marked; ``title`` names its object."""
    spectrum_db = 10 * np.log10(fix.spectrum / np.max(fix.spectrum))
    ax.plot(np.rad2deg(fix.grid_theta_rad), spectrum_db, color="C0", label="P(\u03b8), eq. 18")
    ax.axvline(np.rad2deg(truth_rad), color="k", ls="--", label=f"truth {np.rad2deg(truth_rad):+.1f} deg")
    ax.axvline(fix.theta_deg, color="r", ls=":", label=f"estimate {fix.theta_deg:+.1f} deg")
    ax.set_xlabel("direction (deg from broadside, array frame: + towards +x)")
    ax.set_ylabel("P(\u03b8), dB below its peak")
    ax.set_title(title)
    ax.legend(fontsize="small")


def music_spectrum(path: Path, fix: DirectionFix, truth_rad: float, title: str) -> Path:
    """:func:`draw_music_spectrum` as a file."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    draw_music_spectrum(ax, fix, truth_rad, title)
    return save_figure(fig, path)


def draw_similarity_map(ax, cim_near: CimNear, fix: LocationFix, truth_xy_m: np.ndarray, title: str):
    """The similarity Gamma(x_l, y_l) (POLO eq. 19, Fig. 15) over the reference grid on ``ax``, in the array frame
    (x along the array, y away from it, metres), with the truth ``truth_xy_m`` (2,) and NRP's estimate marked;
    ``title`` names the object. Returns the colour mesh (for its colour bar)."""
    # The near model's grid is NRP's paper frame (rows away from the array, columns along it): transposed here.
    mesh = ax.pcolormesh(cim_near.y_m, cim_near.x_m, fix.gamma, shading="nearest", vmin=0, vmax=1)
    # A white cross on a black halo reads on every colour of the map; both above the estimate's marker.
    ax.plot(*fix.array_xy_m, "x", color="red", mec="black", ms=9, mew=2, label="NRP", zorder=3)
    ax.plot(*truth_xy_m, "+", color="black", mew=4.0, ms=16, zorder=4)
    ax.plot(*truth_xy_m, "+", color="white", mew=1.5, ms=14, label="truth", zorder=5)
    ax.set_xlabel("x (m, array frame: along the array)")
    ax.set_ylabel("y (m, array frame: away from the array)")
    ax.set_aspect("equal")
    ax.set_title(title, fontsize="medium")
    ax.legend(loc="best", fontsize="small")
    return mesh


def similarity_map(path: Path, cim_near: CimNear, fix: LocationFix, truth_xy_m: np.ndarray, title: str) -> Path:
    """:func:`draw_similarity_map` as a file, with Gamma's colour bar."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(4.5, 4))
    mesh = draw_similarity_map(ax, cim_near, fix, truth_xy_m, title)
    fig.colorbar(mesh, ax=ax, label="similarity \u0393 (eq. 19)")
    return save_figure(fig, path)


def equivalent_spacing(path: Path, equivalent: EquivalentArray, title: str = "equivalent spacing") -> Path:
    """d_v(theta) (POLO eq. 13, Fig. 20); ``title`` names the array and its calibration."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(np.rad2deg(equivalent.theta_rad), 100 * equivalent.spacing_v_m, label="d_v(\u03b8), eq. 13")
    ax.axhline(100 * equivalent.spacing_m, color="k", ls="--", lw=0.8, label="physical spacing")
    ax.set_xlabel("direction (deg from broadside, array frame: + towards +x)")
    ax.set_ylabel("d_v (cm)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, path)

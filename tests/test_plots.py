"""The evaluation figures: readable beside outliers, counts in the legend, frames and objects named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from polo.array import load_array, paper_to_world
from polo.calibration.model import CccReference, CimNear
from polo.localize.doa import DirectionFix
from polo.localize.nrp import Nrp, NrpConfig
from polo.plots import PLOT_FORMATS, draw_error_cdf, draw_music_spectrum, draw_similarity_map, error_cdf, pyplot

ARRAY = load_array()


def test_a_cdf_stays_readable_beside_a_baselines_outliers() -> None:
    rng = np.random.default_rng(1)
    ours = np.abs(rng.normal(0.0, 1.0, 200))
    baseline = np.concatenate([np.abs(rng.normal(0.0, 3.0, 190)), np.full(10, 140.0)])
    fig, ax = pyplot().subplots()
    draw_error_cdf(ax, {"SSDE": ours, "ArrayTrack": baseline}, "error (deg)", unanswered={"SSDE": 4})
    right = ax.get_xlim()[1]
    assert np.quantile(baseline, 0.95) < right < 140.0
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[0] == "SSDE (n=200, 4 unanswered)"
    assert labels[1].startswith("ArrayTrack (n=200, 10 beyond ")
    assert ax.get_lines()[0].get_ydata().max() == 200 / 204
    pyplot().close(fig)


def _ideal_near_model() -> CimNear:
    x = np.arange(21) * 0.05
    y = -0.5 + np.arange(21) * 0.05
    xx, yy = np.meshgrid(x, y, indexing="ij")
    return CimNear(x, y, ARRAY.ideal_channel(paper_to_world(xx, yy)), xx >= 0.1)


def test_the_similarity_map_is_drawn_in_the_array_frame_with_the_truth_on_top() -> None:
    """Gamma of a tag at array-frame (0.2, 0.6) peaks there on the plot's axes (x along the array, y away from
    it), and the truth marker is drawn above the map and the estimate, in white on a black halo."""
    cim = _ideal_near_model()
    truth = np.array([0.2, 0.6])
    nrp = Nrp(ARRAY, CccReference(np.ones(ARRAY.count, complex), 1e9), cim, NrpConfig(cancel_paths=0))
    fix = nrp.estimate_calibrated(ARRAY.ideal_channel(truth))
    fig, ax = pyplot().subplots()
    mesh = draw_similarity_map(ax, cim, fix, truth, "room seed 1, object 1")
    peak = np.unravel_index(int(np.argmax(mesh.get_array())), fix.gamma.shape)
    assert (cim.y_m[peak[1]], cim.x_m[peak[0]]) == pytest.approx(tuple(truth), abs=0.026)
    assert "array frame" in ax.get_xlabel() and "along the array" in ax.get_xlabel()
    assert "away from the array" in ax.get_ylabel() and ax.get_title() == "room seed 1, object 1"
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert lines["truth"].get_color() == "white" and lines["truth"].get_zorder() > lines["NRP"].get_zorder()
    halo = [line for line in ax.get_lines() if line.get_color() == "black"]
    assert halo and halo[0].get_markeredgewidth() > lines["truth"].get_markeredgewidth()
    assert np.allclose(lines["truth"].get_xydata()[0], truth)
    assert np.allclose(lines["NRP"].get_xydata()[0], fix.array_xy_m)
    pyplot().close(fig)


def test_the_music_spectrum_names_its_object_truth_and_estimate() -> None:
    theta = np.deg2rad(np.linspace(-75, 75, 301))
    spectrum = 1.0 / (1e-3 + (theta - np.deg2rad(12.0)) ** 2)
    fix = DirectionFix(np.deg2rad(12.1), np.deg2rad([12.1]), np.ones(1, complex), theta, spectrum, np.ones(6))
    fig, ax = pyplot().subplots()
    draw_music_spectrum(ax, fix, np.deg2rad(12.0), "SSDE equivalent: room seed 1, object 1 at +12.0 deg")
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "truth +12.0 deg" in labels and "estimate +12.1 deg" in labels
    assert ax.get_title().startswith("SSDE equivalent: room seed 1, object 1")
    assert "from broadside" in ax.get_xlabel()
    pyplot().close(fig)


def test_the_curves_differ_in_line_style_for_a_grey_print() -> None:
    rng = np.random.default_rng(2)
    fig, ax = pyplot().subplots()
    draw_error_cdf(ax, {name: np.abs(rng.normal(0, 1, 50)) for name in "ABCD"}, "error (deg)")
    assert len({line.get_linestyle() for line in ax.get_lines()}) == 4
    pyplot().close(fig)


@pytest.mark.parametrize("fmt, magic", [("png", b"\x89PNG"), ("pdf", b"%PDF"), ("svg", b"<?xml")])
def test_figures_are_written_in_the_format_asked_for(tmp_path: Path, fmt: str, magic: bytes) -> None:
    assert fmt in PLOT_FORMATS
    path = error_cdf(tmp_path / f"cdf.{fmt}", {"SSDE": np.arange(5.0)}, "error (deg)", "title")
    assert path.read_bytes().startswith(magic)
    assert [p.name for p in tmp_path.iterdir()] == [f"cdf.{fmt}"]  # no temporary left behind


def test_eval_far_draws_both_ssde_modes_and_the_papers_beside_arraytrack(tmp_path: Path) -> None:
    """`polo eval far --plot DIR --plot-format svg`: every figure in the format asked for, the CDF with the
    paper's SSDE and both of our modes beside ArrayTrack, each labelled with its count."""
    from polo.cli.main import main

    assert main(["eval", "far", "--scene", "outdoor", "--points", "4", "--seed", "2", "--plot", str(tmp_path),
                 "--plot-format", "svg", "--json"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["equivalent_spacing.svg", "far_error_cdf.svg",
                                                          "music_spectrum.svg"]
    cdf = (tmp_path / "far_error_cdf.svg").read_text()
    for label in ("SSDE equivalent (n=4", "SSDE interpolated (n=4", "paper's SSDE (III-E) (n=4",
                  "ArrayTrack (n=4"):
        assert label in cdf, label
    assert "object 1 at" in (tmp_path / "music_spectrum.svg").read_text()

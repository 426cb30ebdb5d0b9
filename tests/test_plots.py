"""The evaluation figures: readable beside outliers, counts in the legend."""

from __future__ import annotations

import numpy as np

from polo.plots import draw_error_cdf, pyplot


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

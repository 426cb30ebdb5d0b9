"""ISAR (trajectory from reference tags), the ISAR-SAR loop, the L path's split and bad input, on the emulator.

Only the tests read the emulator's truth (true antenna positions, target positions)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from polo.cli.main import main
from polo.errors import EstimationError, PoloError
from polo.sar.evaluation import measure_aoa_response
from polo.sar.isar import IsarConfig, ReferenceReads, isar
from polo.sar.isar_eval import isar_run, trajectory_mae_m
from polo.sar.isar_sar import IsarSarConfig, isar_sar, sar_targets, split_path


@pytest.fixture(scope="module")
def response():
    return measure_aoa_response(0)


@pytest.fixture(scope="module")
def line_run():
    return isar_run(3, "line", drift_per_m=0.1, scene="outdoor", speed_m_s=0.2)


def _errors(positions: dict, truth: dict) -> np.ndarray:
    return np.array([np.linalg.norm(positions[e] - truth[e]) for e in truth])


def test_isar_recovers_the_trajectory(line_run, response):
    reports = line_run.run.reports
    seg = split_path(reports)[0]
    reads = ReferenceReads.from_reports(reports, line_run.references_m)
    speed = np.linalg.norm(reports.positions_m[-1] - reports.positions_m[0]) / (seg.t1_s - seg.t0_s)
    config = IsarConfig(0.25, (0.8 * speed * 0.25, 1.2 * speed * 0.25),
                        (seg.direction_rad - 0.05, seg.direction_rad + 0.05))
    trajectory = isar(reads, line_run.start_m, 0.0, seg.t1_s, config, response)
    error = np.linalg.norm(trajectory.at(reports.t_s) - line_run.run.true_antenna_m, axis=1)
    odometry = np.linalg.norm(reports.positions_m - line_run.run.true_antenna_m, axis=1)
    assert error.mean() < 0.05
    assert error.mean() < odometry.mean()
    assert np.nanmean(trajectory.match) > 0.5


def test_loop_beats_raw_odometry(line_run, response):
    reports = line_run.run.reports
    config = IsarSarConfig(response=response)
    result = isar_sar(reports, line_run.references_m, line_run.start_m, config, start_t_s=0.0)
    odometry_mae = float(np.mean(np.linalg.norm(reports.positions_m - line_run.run.true_antenna_m, axis=1)))
    assert trajectory_mae_m(result, line_run) < 0.05
    assert trajectory_mae_m(result, line_run) < odometry_mae
    assert set(result.targets_m) == set(line_run.targets_m)
    odo = sar_targets(reports, reports.positions_m, result.segments, set(line_run.targets_m), config)
    assert np.median(_errors(result.targets_m, line_run.targets_m)) < np.median(_errors(odo, line_run.targets_m))
    assert result.reference_error_m[0] < 0.15


def test_l_path_splits_at_the_turn():
    run = isar_run(1, "lshape", scene="outdoor", speed_m_s=0.25)
    segments = split_path(run.run.reports)
    assert len(segments) == 2
    assert abs(segments[0].direction_rad) < np.deg2rad(5)
    assert abs(segments[1].direction_rad - np.pi / 2) < np.deg2rad(5)
    corner = np.argmin(np.linalg.norm(run.run.true_antenna_m - np.array([1.5, 0.0]), axis=1))
    assert abs(segments[0].t1_s - run.run.reports.t_s[corner]) < 1.0
    assert segments[1].boresight_rad == pytest.approx(np.pi, abs=0.05)


def test_too_few_reference_tags(line_run):
    two = dict(list(line_run.references_m.items())[:2])
    with pytest.raises(EstimationError, match="at least 3 reference tags") as info:
        ReferenceReads.from_reports(line_run.run.reports, two)
    assert "\n" not in str(info.value)


def test_path_shorter_than_a_wavelength(line_run):
    reports = line_run.run.reports
    short = reports.select(reports.t_s < 1.0)
    with pytest.raises(PoloError, match="shorter than a wavelength") as info:
        isar_sar(short, line_run.references_m, line_run.start_m)
    assert "\n" not in str(info.value)


def test_l_second_leg_reanchored_on_the_reference_tags(response):
    """The second leg inherits the first's end error as an offset; the reference tags seen from it take it out."""
    run = isar_run(3, "lshape", speed_m_s=0.25)
    reports = run.run.reports
    config = IsarSarConfig(response=response)
    kept = isar_sar(reports, run.references_m, run.start_m, replace(config, reanchor=False), start_t_s=0.0)
    moved = isar_sar(reports, run.references_m, run.start_m, config, start_t_s=0.0)
    assert moved.reference_error_m[0] == kept.reference_error_m[0]
    assert moved.reference_error_m[1] < kept.reference_error_m[1]
    moved_err = _errors(moved.targets_m, run.targets_m).mean()
    assert moved_err < 0.6 * _errors(kept.targets_m, run.targets_m).mean()
    assert moved_err < 0.05


def test_cli_bench_isar_quick_keys(capsys):
    """The bench's keys on its cheap set-up (what is timed is the full one: `polo bench isar --json`)."""
    assert main(["bench", "isar", "--quick", "--repeats", "1", "--json"]) == 0
    bench = json.loads(capsys.readouterr().out)
    assert bench["quick"] is True and bench["clock"] == "process_time"
    assert bench["isar_run_s"] > 0.0 and bench["joint_run_s"] > 0.0
    assert bench["reads"] > 1000 and bench["reference_tags"] == 16 and bench["targets"] == 8
    with pytest.raises(SystemExit) as bad:
        main(["bench", "isar", "--repeats", "0"])
    assert bad.value.code == 2

"""The joint estimator (trajectory, drift, targets and phase offsets by least squares) against ISAR-SAR, the
fused hologram kernel against the numpy measurement matrix, and ISAR-SAR's bad-input flags, on the emulator.

Only the tests read the emulator's truth (true antenna positions, target positions)."""

from __future__ import annotations

import numpy as np
import pytest

from polo.errors import EstimationError
from polo.sar import kernels, model
from polo.sar.aoa import PhaseResponse
from polo.sar.evaluation import measure_aoa_response
from polo.sar.isar import MIN_REFERENCE_READS, ReferenceReads
from polo.sar.isar_eval import isar_run, path_coverage, trajectory_mae_m
from polo.sar.isar_sar import IsarSarConfig, isar_sar
from polo.sar.joint import joint_estimate


@pytest.fixture(scope="module")
def config():
    return IsarSarConfig(response=measure_aoa_response(0))


@pytest.fixture(scope="module")
def line_run():
    return isar_run(3, "line", drift_per_m=0.1, scene="outdoor", speed_m_s=0.2)


@pytest.fixture(scope="module")
def estimates(line_run, config):
    reports = line_run.run.reports
    initial = isar_sar(reports, line_run.references_m, line_run.start_m, config, start_t_s=0.0)
    return initial, joint_estimate(reports, line_run.references_m, line_run.start_m, initial, config,
                                   start_t_s=0.0)


def _errors(positions: dict, truth: dict) -> np.ndarray:
    return np.array([np.linalg.norm(positions[e] - truth[e]) for e in truth])


def test_joint_beats_isar_sar(line_run, estimates):
    initial, joint = estimates
    assert joint.success
    assert set(joint.targets_m) == set(line_run.targets_m)
    assert trajectory_mae_m(joint, line_run) < trajectory_mae_m(initial, line_run)
    assert trajectory_mae_m(joint, line_run) < 0.02
    joint_err = _errors(joint.targets_m, line_run.targets_m)
    assert joint_err.mean() < _errors(initial.targets_m, line_run.targets_m).mean()
    assert np.median(joint_err) < 0.03
    assert not any(joint.reasons.values())
    assert joint.warnings == ()


def test_joint_uncertainty(line_run, estimates):
    _, joint = estimates
    for epc in line_run.targets_m:
        cov = joint.target_covariance_m2[epc]
        assert np.allclose(cov, cov.T)
        assert np.all(np.linalg.eigvalsh(cov) > 0.0)
        # a few millimetres to a few centimetres: the local precision, not the grid
        assert 1e-3 < np.sqrt(np.trace(cov)) < 0.1
    # the reference tags' check-point floor makes the covariance cover multipath's smooth bias
    err = _errors(joint.targets_m, line_run.targets_m)
    sigma = np.array([np.sqrt(np.trace(joint.target_covariance_m2[e])) for e in line_run.targets_m])
    assert np.mean(err <= 3.0 * sigma) >= 0.75
    sd = np.sqrt(np.trace(joint.antenna_covariance_m2, axis1=1, axis2=2))
    assert sd[0] < sd[len(sd) // 2]
    doc = joint.to_json()
    assert len(doc["targets"]) == len(line_run.targets_m)


def test_path_covariance_floor_from_the_reference_tags(config):
    """In the room the path's local precision alone is overconfident; the floor from the reference tags'
    residuals brings the reported covariance's coverage of the true error near a Gaussian's."""
    run = isar_run(3, "line")
    reports = run.run.reports
    initial = isar_sar(reports, run.references_m, run.start_m, config, start_t_s=0.0)
    joint = joint_estimate(reports, run.references_m, run.start_m, initial, config, start_t_s=0.0)
    floor = joint.antenna_covariance_m2 - joint.antenna_local_covariance_m2
    assert np.all(np.linalg.eigvalsh(floor) >= -1e-12)
    trace = np.trace(floor, axis1=1, axis2=2)
    assert trace[0] < 0.1 * np.median(trace)      # the first read is next to the known start
    coverage = path_coverage(joint, run)
    assert coverage["path_local_within_2_sigma"] < 0.7
    assert 0.7 <= coverage["path_within_2_sigma"] <= 0.97
    assert coverage["path_within_1_sigma"] <= coverage["path_within_2_sigma"]


@pytest.mark.parametrize("response", [PhaseResponse(), PhaseResponse((0.0, 0.1, 1.2, 0.3), 0.3, 2.8)])
def test_fused_hologram_matches_the_matrix(response):
    rng = np.random.default_rng(5)
    m = 60
    antenna = np.stack([np.linspace(0.0, 1.0, m), rng.normal(0.0, 0.005, m)], axis=-1)
    k = 2.0 * np.pi * rng.choice([865.7e6, 866.3e6, 866.9e6], m) / 299_792_458.0
    channel = np.unique(k, return_inverse=True)[1]
    reference = np.array([np.flatnonzero(channel == c)[0] for c in channel])
    phase = rng.uniform(0.0, 2.0 * np.pi, m)
    relative = phase - phase[reference]
    cells = np.stack(np.meshgrid(np.linspace(-0.5, 1.5, 9), np.linspace(0.2, 2.0, 7)), -1).reshape(-1, 2)
    a = model.measurement_matrix(antenna, k, reference, cells, response)
    matched = np.exp(1j * relative)[:, None] * a
    want = sum(np.abs(matched[channel == c].sum(axis=0)) for c in np.unique(channel)) / m
    got = kernels.per_channel_hologram(antenna, k, reference, relative, cells, response)
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_psi_at_matches_numpy():
    response = PhaseResponse((0.0, 0.1, 1.2, 0.3), 0.3, 2.8)
    antenna = np.array([[0.1, -0.02]])
    cells = np.array([[1.0, 1.5], [-0.7, 0.4], [0.1, 2.0]])
    k2 = 2.0 * 18.2
    want = model.psi(antenna, np.array([18.2]), cells, response)[0]
    got = [kernels.psi_at(0.1, -0.02, c[0], c[1], k2, 1.0, 0.0, np.asarray(response.coefficients), 0.3, 2.8)
           for c in cells]
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_reference_tags_read_too_rarely(line_run):
    reports = line_run.run.reports
    refs = sorted(line_run.references_m)
    # every reference but two keeps only a few reads: they count as not seen
    rank = np.zeros(len(reports), dtype=int)
    for e in refs[2:]:
        rows = np.flatnonzero(reports.epc == e)
        rank[rows] = np.arange(rows.size)
    rare = reports.select(~np.isin(reports.epc, refs[2:]) | (rank < MIN_REFERENCE_READS - 1))
    with pytest.raises(EstimationError, match="at least 3 reference tags") as info:
        ReferenceReads.from_reports(rare, line_run.references_m)
    assert "2 were" in str(info.value) and "\n" not in str(info.value)


def test_wrong_reference_position_is_flagged(line_run, config, estimates):
    initial, _ = estimates
    assert initial.reasons == ()
    wrong = dict(line_run.references_m)
    epc = sorted(wrong)[3]
    wrong[epc] = wrong[epc] + np.array([0.3, 0.0])
    result = isar_sar(line_run.run.reports, wrong, line_run.start_m, config, start_t_s=0.0)
    assert result.low_confidence
    assert any(epc in r for r in result.reasons)

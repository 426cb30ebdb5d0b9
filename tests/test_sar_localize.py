"""Hologram and PEC on emulated passes, against ground truth the localizers never see; the CLI."""

from __future__ import annotations

import json

import numpy as np
from scipy.optimize import approx_fprime

from polo.cli.main import main
from polo.sar import model, pec_kernels
from polo.sar.aoa import PhaseResponse, fit_response
from polo.sar.aperture import Zone, build_aperture
from polo.sar.hologram import locate_hologram
from polo.sar.pec import ErrorPrior, PecConfig, aperture_error_loss, locate_pec, stwgp
from polo.sdr.emulator import phase_reader as pr
from polo.sdr.emulator.scene import make_scene


def _run(seed: int, drift_m: float, tags: int = 3, heading_sigma_rad: float = 0.0, noise_sigma_m: float = 0.01
         ) -> pr.PhaseRun:
    rng = np.random.default_rng(seed)
    positions = {f"T{i}": np.array([x, 0.5]) for i, x in enumerate(np.linspace(-0.3, 0.3, tags))}
    return pr.simulate_pass(make_scene("room", seed=seed), positions, pr.Drive(start_m=(-0.5, 0.0)),
                            pr.Odometry(noise_sigma_m, drift_m, heading_sigma_rad),
                            pr.PhaseReaderConfig(), rng)


def test_reader_model_hops_quantises_and_reads_20_to_30():
    run = _run(1, 0.1, tags=5)
    counts = [int((run.reports.epc == e).sum()) for e in run.tags_m]
    assert 15 <= np.mean(counts) <= 32
    steps = run.reports.phase_rad / (2 * np.pi / 4096)
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
    assert np.unique(run.reports.channel_hz).size >= 3


def test_aoa_response_measurement_recovers_the_antenna_shape():
    config = pr.PhaseReaderConfig()
    run = pr.aoa_calibration_pass(config, np.random.default_rng(2), make_scene("outdoor").without_multipath())
    r = run.reports
    fit = fit_response(r.positions_m, r.phase_rad, float(r.channel_hz[0]), np.array(pr.AOA_CALIBRATION_TAG_M))
    theta = np.linspace(np.pi / 4, 3 * np.pi / 4, 9)
    truth = config.antenna.phase_rad(theta - np.pi / 2)
    # the near-field of the tag's dipole at 0.13 m bends the measured curve too; its shape must follow
    assert np.corrcoef(fit(theta), truth)[0, 1] > 0.95


def test_hologram_and_pec_locate_without_drift():
    run = _run(4, 0.0, noise_sigma_m=0.002)
    truth_response = PhaseResponse(pr.ReaderAntenna().phase_response, 0.0, np.pi)
    holo_errors, pec_errors = [], []
    for epc, truth in run.tags_m.items():
        aperture = build_aperture(run.reports, epc)
        zone = Zone.around(aperture, radial_m=(0.1, 1.2), spacing_m=0.01)
        holo_errors.append(np.abs(locate_hologram(aperture, zone).position_m - truth))
        pec = locate_pec(aperture, zone, truth_response, PecConfig(compensate=False))
        pec_errors.append(np.abs(pec.position_m - truth))
        assert np.all(np.isfinite(pec.covariance_m2)) and pec.coherence > 0.5
    # the room's multipath still moves single tags by several cm: the means must stay at the cm level
    assert np.mean(holo_errors, axis=0)[0] < 0.04
    assert np.all(np.mean(pec_errors, axis=0) < [0.04, 0.10])


def test_stwgp_finds_the_single_column_whatever_each_channels_offset():
    rng = np.random.default_rng(0)
    a = np.exp(1j * rng.uniform(0, 2 * np.pi, (20, 300)))
    group = np.repeat([0, 1, 2, 3], 5)
    for offsets in (np.zeros(4), rng.uniform(0, 2 * np.pi, 4)):
        r = stwgp(a, 0.8 * a[:, 123] * np.exp(1j * offsets[group]), group, 1.0, 3)
        assert r.shape == (4, 300) and int(np.argmax(np.linalg.norm(r, axis=0))) == 123
        # one coefficient per channel: each channel's own offset is in its r
        np.testing.assert_allclose(np.angle(r[:, 123] * np.exp(-1j * offsets)), 0.0, atol=1e-6)


def test_aperture_error_gradient_is_analytic():
    rng = np.random.default_rng(0)
    m, s = 8, 5
    antenna = np.c_[np.linspace(0, 1, m), rng.normal(0, 0.01, m)]
    k = np.where(np.arange(m) < 4, 19.0, 19.2)
    ref = np.array([0, 0, 0, 0, 4, 4, 4, 4])
    cells = np.c_[rng.uniform(0, 1, s), rng.uniform(0.3, 0.7, s)]
    r_rows = rng.normal(size=(m, s)) + 1j * rng.normal(size=(m, s))
    sig = np.exp(1j * rng.uniform(0, 6, m))
    response = PhaseResponse((0.0, 0.1, 1.2, 0.3), 0.2, 2.9)
    growth = np.cumsum(rng.uniform(0, 0.01, (m, 2)), axis=0)
    prior = ErrorPrior(growth - growth[0])
    x = rng.normal(0, 1.0, 2)
    for misfit in (model.misfit_gradient, pec_kernels.misfit_gradient):
        def loss(v, misfit=misfit):
            return aperture_error_loss(v, antenna, k, ref, cells, r_rows, sig, response, prior, 0.1, misfit)

        numeric = approx_fprime(x, lambda v, loss=loss: loss(v)[0], 1e-7)
        np.testing.assert_allclose(loss(x)[1], numeric, rtol=1e-4, atol=1e-3 * np.abs(numeric).max())


def test_cli_simulate_then_locate(tmp_path, capsys):
    log = tmp_path / "run.jsonl"
    assert main(["sar", "simulate", "--out", str(log), "--books", "2", "--seed", "3"]) == 0
    assert main(["sar", "locate", str(log), "--method", "hologram", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert len(report["tags"]) == 2 and {"x_m", "sigma_x_m", "low_confidence"} <= set(report["tags"][0])
    bad = tmp_path / "bad.csv"
    bad.write_text("epc,t_s\n")
    assert main(["sar", "locate", str(bad)]) == 2


def test_compiled_measurement_matrix_matches_numpy():
    from polo.sar import kernels, model

    rng = np.random.default_rng(1)
    antenna = np.c_[np.linspace(0, 1, 12), rng.normal(0, 0.01, 12)]
    reference = np.repeat([0, 4, 8], 4)
    k = np.repeat([19.0, 19.1, 19.3], 4)
    cells = np.c_[rng.uniform(-0.3, 1.3, 500), rng.uniform(0.1, 1.2, 500)]
    for response in (PhaseResponse(), PhaseResponse((0.0, 0.1, 1.2, 0.3), 0.3, 2.8)):
        np.testing.assert_allclose(kernels.measurement_matrix(antenna, k, reference, cells, response),
                                   model.measurement_matrix(antenna, k, reference, cells, response), atol=1e-9)


def test_cli_bench_and_aoa_file(tmp_path, capsys):
    assert main(["bench", "pec", "--json"]) == 0
    bench = json.loads(capsys.readouterr().out)
    assert bench["aperture_points"] == 20 and bench["grid_cells"] == 10_000 and bench["pec_fix_ms"] > 0
    bad = tmp_path / "aoa.json"
    bad.write_text("{}")
    log = tmp_path / "run.csv"
    assert main(["sar", "simulate", "--out", str(log), "--books", "1"]) == 0
    assert main(["sar", "locate", str(log), "--aoa", str(bad)]) == 2
    assert "not an AoA response file" in capsys.readouterr().err

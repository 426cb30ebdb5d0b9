"""PEC's compiled steps against their numpy references; the channels joined through one delay, against the
emulator's ground truth; bad input through `polo sar locate`: one line, or a flagged fix."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from polo.array import SPEED_OF_LIGHT_M_S
from polo.cli.main import main
from polo.sar import model, pec_kernels
from polo.sar.aoa import PhaseResponse
from polo.sar.aperture import Zone, build_aperture
from polo.sar.pec import PecConfig, channel_groups, locate_pass, locate_pec
from polo.sdr.emulator import phase_reader as pr
from polo.sdr.emulator.scene import make_scene

RESPONSE = PhaseResponse((0.0, 0.1, 1.2, 0.3), 0.25, 2.9)


def _geometry(seed: int, m: int = 20, n: int = 3000):
    rng = np.random.default_rng(seed)
    antenna = np.c_[np.linspace(0, 1, m), rng.normal(0, 0.01, m)]
    reference = np.repeat(np.arange(0, m, 4), 4)
    k = 2 * np.pi * rng.choice([903e6, 910e6, 915e6, 921e6, 927e6], m // 4).repeat(4) / SPEED_OF_LIGHT_M_S
    cells = np.c_[rng.uniform(-0.3, 1.3, n), rng.uniform(-0.2, 1.2, n)]
    return rng, antenna, k, reference, cells


@pytest.mark.parametrize("response", [PhaseResponse(), RESPONSE])
def test_compiled_dictionary_matches_numpy(response):
    _, antenna, k, reference, cells = _geometry(1)
    # cells behind, beside and in front of the antenna, so every branch of the arctangent is taken
    np.testing.assert_allclose(pec_kernels.dictionary(antenna, k, reference, cells, response),
                               model.measurement_matrix(antenna, k, reference, cells, response), atol=1e-6)


def test_compiled_misfit_and_group_correlation_match_numpy():
    rng, antenna, k, reference, cells = _geometry(2)
    support = cells[:7]
    r_rows = rng.normal(size=(20, 7)) + 1j * rng.normal(size=(20, 7))
    s = np.exp(1j * rng.uniform(0, 6, 20))
    v_np, g_np = model.misfit_gradient(antenna, k, reference, support, r_rows, s, RESPONSE)
    v_nb, g_nb = pec_kernels.misfit_gradient(antenna, k, reference, support, r_rows, s, RESPONSE)
    assert v_nb == pytest.approx(v_np, rel=1e-9)
    np.testing.assert_allclose(g_nb, g_np, rtol=1e-7, atol=1e-9 * np.abs(g_np).max())
    a = model.measurement_matrix(antenna, k, reference, cells, RESPONSE)
    group = channel_groups(reference)
    weight = 1.0 / np.bincount(group)
    corr = np.empty((group.max() + 1, cells.shape[0]), dtype=complex)
    score = np.empty(cells.shape[0])
    pec_kernels.group_correlation(a, s, group, weight, corr, score)
    expected = np.stack([a[group == c].conj().T @ s[group == c] for c in range(group.max() + 1)])
    np.testing.assert_allclose(corr, expected, atol=1e-9)
    np.testing.assert_allclose(score, weight @ np.abs(expected) ** 2, rtol=1e-9)


def _noise_only_pass(seed: int, tags: int = 6) -> pr.PhaseRun:
    rng = np.random.default_rng([seed, 7])
    positions = {f"C{i}": np.array([x, 0.5]) for i, x in enumerate(np.linspace(-0.35, 0.35, tags))}
    return pr.simulate_pass(make_scene("room", seed=seed), positions, pr.Drive(start_m=(-0.5, 0.0)),
                            pr.Odometry(noise_sigma_m=0.01, drift_m=0.0, heading_sigma_rad=0.0),
                            pr.PhaseReaderConfig(), rng)


def test_one_delay_joins_the_channels_and_beats_the_per_channel_model():
    lateral: dict[str, list[float]] = {"coherent": [], "per_channel": []}
    for seed in (3, 4):
        run = _noise_only_pass(seed)
        apertures = [build_aperture(run.reports, epc) for epc in run.tags_m]
        zones = [Zone.around(ap, radial_m=(0.1, 1.2)) for ap in apertures]
        truth = np.array(list(run.tags_m.values()))
        config = PecConfig(compensate=False)
        joined = locate_pass(apertures, zones, config=config)
        alone = locate_pass(apertures, zones, config=replace(config, coherent_channels=False))
        assert joined.delay_m is not None and alone.delay_m is None
        for name, result in (("coherent", joined), ("per_channel", alone)):
            lateral[name].extend(np.abs(np.array([f.position_m for f in result.fixes]) - truth)[:, 0])
        # the emulated reader's cable delay, both ways, is a range offset of c tau; each tag's chip adds its own
        # (0.5 m rms) and the 26 MHz band resolves it only to c / (2 B) ~ 6 m, so within a third of that
        cable_m = SPEED_OF_LIGHT_M_S * pr.PhaseReaderConfig().cable_delay_s
        assert abs(joined.delay_m - cable_m) < 2.0
    assert np.mean(lateral["coherent"]) < 0.6 * np.mean(lateral["per_channel"])
    assert np.mean(lateral["coherent"]) < 0.025


def test_a_pass_whose_joined_fixes_move_keeps_the_per_channel_model():
    run = _noise_only_pass(5, tags=3)
    apertures = [build_aperture(run.reports, epc) for epc in run.tags_m]
    zones = [Zone.around(ap, radial_m=(0.1, 1.2)) for ap in apertures]
    config = PecConfig(compensate=False, max_joined_shift_m=0.0)
    result = locate_pass(apertures, zones, config=config)
    assert result.delay_m is None and "not one delay" in result.note
    for fix, ap, zone in zip(result.fixes, apertures, zones, strict=True):
        np.testing.assert_array_equal(fix.position_m, locate_pec(ap, zone, config=config).position_m)


def _log(tmp_path, books: int = 2):
    log = tmp_path / "run.csv"
    assert main(["sar", "simulate", "--out", str(log), "--books", str(books), "--seed", "5"]) == 0
    return log, log.read_text().splitlines()


def test_bad_logs_are_one_line_through_locate(tmp_path, capsys):
    log, lines = _log(tmp_path)
    header = lines[0].split(",")
    phase = header.index("phase_rad")
    rows = [line.split(",") for line in lines[1:]]
    cases = {
        "missing": (",".join(h for h in header if h != "channel_hz"),
                    [",".join(v for j, v in enumerate(r) if header[j] != "channel_hz") for r in rows],
                    "missing column(s) channel_hz"),
        "range": (lines[0], [",".join(str(4095) if j == phase else v for j, v in enumerate(r)) for r in rows],
                  "outside [0, 2 pi)"),
        "backwards": (lines[0], [lines[2], lines[1], *lines[3:]], "time goes backwards"),
    }
    capsys.readouterr()
    for name, (head, body, needle) in cases.items():
        bad = tmp_path / f"{name}.csv"
        bad.write_text("\n".join([head, *body]) + "\n")
        assert main(["sar", "locate", str(bad), "--json"]) == 2
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1


def test_a_tag_seen_once_is_unlocated_and_a_short_aperture_flagged(tmp_path, capsys):
    log, lines = _log(tmp_path)
    header = lines[0].split(",")
    epc, t = header.index("epc"), header.index("t_s")
    once = lines[1].split(",")
    once[epc] = "0BAD"
    (tmp_path / "once.csv").write_text("\n".join([lines[0], lines[1], ",".join(once), *lines[2:]]) + "\n")
    capsys.readouterr()
    assert main(["sar", "locate", str(tmp_path / "once.csv"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [u["epc"] for u in report["unlocated"]] == ["0BAD"] and "read 1 time" in report["unlocated"][0]["reason"]
    assert len(report["tags"]) == 2
    # the first 0.25 s of the pass: the robot has moved a few cm, less than a wavelength (0.33 m)
    first = [line for line in lines[1:] if float(line.split(",")[t]) < 0.25]
    (tmp_path / "short.csv").write_text("\n".join([lines[0], *first]) + "\n")
    code = main(["sar", "locate", str(tmp_path / "short.csv"), "--json"])
    out = capsys.readouterr()
    if code == 0:
        for fix in json.loads(out.out)["tags"]:
            assert fix["low_confidence"] and any("shorter than a wavelength" in r for r in fix["reasons"])
    else:
        assert code == 2 and len(out.err.strip().splitlines()) == 1

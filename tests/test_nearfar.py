"""The near/far decision: the fit statistic on synthetic wavefronts, the trained rule and its file entries."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from polo.array import load_array, paper_to_world
from polo.calibration import fileformat
from polo.calibration.fileformat import load_calibration, save_calibration
from polo.calibration.model import NearFarRule, plane_wave
from polo.errors import CalibrationError, EstimationError
from polo.localize.nearfar import FAR_QUANTILE, choose_rule, decide_near, fit_log_ratio
from tests.test_calibration_file import small_calibration

ARRAY = load_array()
XS, YS = np.arange(0.3, 1.01, 0.05), np.arange(-0.5, 0.51, 0.05)
NEAR = ARRAY.ideal_channel(paper_to_world(*np.meshgrid(XS, YS, indexing="ij"))).reshape(-1, ARRAY.count)
FAR = plane_wave(ARRAY, np.deg2rad(np.arange(-90.0, 90.01, 0.5)))


def _channel(rng: np.random.Generator, direct: np.ndarray, snr_db: float = 25.0) -> np.ndarray:
    """A direct path plus two weaker reflections from far image sources, with white noise."""
    reflections = plane_wave(ARRAY, rng.uniform(-1.2, 1.2, 2)) * (0.3 * np.exp(2j * np.pi * rng.random(2)))[:, None]
    h = direct + reflections.sum(axis=0)
    noise = rng.standard_normal(h.size) + 1j * rng.standard_normal(h.size)
    return h + noise * 10 ** (-snr_db / 20) * np.linalg.norm(direct) / np.sqrt(2 * h.size)


def test_fit_statistic_separates_near_from_far_wavefronts() -> None:
    rng = np.random.default_rng(7)
    near, far = [], []
    for _ in range(30):
        x, y = rng.uniform(0.4, 0.9), rng.uniform(-0.4, 0.4)  # off the reference grid
        near.append(fit_log_ratio(_channel(rng, ARRAY.ideal_channel(paper_to_world(x, y))), NEAR, FAR))
        theta, r = rng.uniform(-1.2, 1.2), rng.uniform(3.0, 6.0)
        world = np.array([r * np.sin(theta), r * np.cos(theta), 0.0])
        far.append(fit_log_ratio(_channel(rng, ARRAY.ideal_channel(world)), NEAR, FAR))
    assert min(near) > 1.0
    assert np.median(far) < 0.5
    assert min(near) > np.quantile(far, 0.9)


def test_fit_statistic_refuses_an_empty_channel() -> None:
    with pytest.raises(EstimationError, match="measure again"):
        fit_log_ratio(np.zeros(ARRAY.count, complex), NEAR, FAR)


def test_rule_takes_the_far_training_quantile_and_reports_its_accuracy() -> None:
    rng = np.random.default_rng(3)
    weak, strong = np.full(10, 0.5), np.full(10, 0.99)
    near_g = [strong] * 20 + [weak] * 20  # half the near placements fail the count, as multipath makes them
    far_g = [weak] * 40
    near_f, far_f = list(rng.uniform(2.0, 4.0, 40)), list(rng.uniform(-1.0, 1.0, 40))
    rule = choose_rule(near_g, far_g, near_fits=near_f, far_fits=far_f)
    assert rule.fit_paths > 0
    assert rule.fit_log_ratio == pytest.approx(np.quantile(far_f, FAR_QUANTILE))
    said_far = np.mean([not rule.is_near(g, f) for g, f in zip(far_g, far_f, strict=True)])
    assert rule.training_accuracy == pytest.approx(0.5 * (1.0 + said_far))
    assert choose_rule(near_g, far_g).fit_paths == 0  # without fits: the paper's count rule alone
    with pytest.raises(EstimationError, match="one fit statistic"):
        choose_rule(near_g, far_g, near_fits=near_f[:3], far_fits=far_f)


def test_decision_uses_the_fit_only_when_the_count_says_far() -> None:
    rule = NearFarRule(0.95, 3.5, 1.0, fit_paths=2, fit_log_ratio=1.0)
    weak = np.full(10, 0.5)
    direct = ARRAY.ideal_channel(paper_to_world(0.6, 0.1))
    assert decide_near(rule, np.full(10, 0.99), np.zeros(ARRAY.count, complex), NEAR, FAR)  # count: no fit needed
    assert decide_near(rule, weak, direct, NEAR, FAR)
    assert not decide_near(dataclasses.replace(rule, fit_paths=0), weak, direct, NEAR, FAR)
    assert not decide_near(rule, weak, plane_wave(ARRAY, np.array([0.4]))[0], NEAR, FAR)


def _meta(path: Path) -> tuple[dict, dict]:
    with np.load(path, allow_pickle=False) as npz:
        contents = {name: npz[name] for name in npz.files}
    return json.loads(bytes(contents.pop("meta")).decode()), contents


def _write(path: Path, meta: dict, contents: dict) -> None:
    meta["meta_sha256"] = fileformat._meta_digest({k: v for k, v in meta.items() if k != "meta_sha256"})
    np.savez(path, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **contents)


def test_fit_rule_round_trips_and_older_files_load_as_the_count_rule(tmp_path: Path) -> None:
    rule = NearFarRule(0.95, 6.5, 0.97, fit_paths=2, fit_log_ratio=1.25)
    path = save_calibration(dataclasses.replace(small_calibration(), near_far=rule), tmp_path / "cal.npz")
    assert load_calibration(path, ARRAY).near_far == rule
    meta, contents = _meta(path)
    del meta["near_far"]["fit_paths"], meta["near_far"]["fit_log_ratio"]
    _write(path, meta, contents)
    assert load_calibration(path, ARRAY).near_far == NearFarRule(0.95, 6.5, 0.97)


@pytest.mark.parametrize(("key", "value"), [("fit_paths", -1), ("fit_paths", 2.5), ("fit_paths", "2"),
                                            ("fit_paths", True), ("fit_log_ratio", None), ("fit_log_ratio", 1e9)])
def test_bad_fit_entries_are_refused(tmp_path: Path, key: str, value: object) -> None:
    path = save_calibration(dataclasses.replace(small_calibration(), near_far=NearFarRule(0.95, 6.5, 0.97, 2, 1.0)),
                            tmp_path / "cal.npz")
    meta, contents = _meta(path)
    meta["near_far"][key] = value
    _write(path, meta, contents)
    with pytest.raises(CalibrationError, match=f"near_far.{key}"):
        load_calibration(path, ARRAY)


def test_nrp_helpers_need_the_far_manifold_and_agree_with_the_plain_functions() -> None:
    from polo.calibration.model import CccReference, CimNear
    from polo.localize.nearfar import is_near, nrp_fit_log_ratio
    from polo.localize.nrp import Nrp, NrpConfig

    cim = CimNear(XS, YS, NEAR.reshape(XS.size, YS.size, -1), np.ones((XS.size, YS.size), bool))
    ccc = CccReference(np.ones(ARRAY.count, complex), 4.0)
    hc = _channel(np.random.default_rng(1), ARRAY.ideal_channel(paper_to_world(0.55, -0.2)))
    with pytest.raises(EstimationError, match="far-field manifold"):
        nrp_fit_log_ratio(Nrp(ARRAY, ccc, cim, NrpConfig(cancel_paths=0)), hc)
    nrp = Nrp(ARRAY, ccc, cim, far_manifold=lambda theta: plane_wave(ARRAY, theta))
    assert nrp_fit_log_ratio(nrp, hc) == pytest.approx(fit_log_ratio(hc, NEAR, nrp.far_vectors))
    rule = NearFarRule(0.95, 1e6, 1.0, fit_paths=2, fit_log_ratio=1.0)  # the count can never say near
    assert is_near(rule, nrp, hc)

"""Near-range fusion over robot poses: each look's NRP fix mapped through odometry into the first look's frame and
fused by the geometric median, checked against object positions the localizers never see."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.optimize import minimize

from polo.array import load_array
from polo.errors import PoloError
from polo.evaluation import Diversity, EvaluationSetup, evaluate_near, prepare
from polo.localize.diversity import Look, geometric_median, in_first_frame
from polo.localize.nrp import LocationFix
from polo.sdr.snapshot import ChannelSnapshot

ARRAY = load_array()


def test_geometric_median_minimises_the_distance_sum_and_ignores_an_outlier() -> None:
    rng = np.random.default_rng(3)
    pts = np.vstack([rng.normal([0.6, 0.1], 0.01, size=(8, 2)), [[0.9, -0.4]]])
    g = geometric_median(pts)
    ref = minimize(lambda q: np.linalg.norm(pts - q, axis=1).sum(), pts.mean(axis=0), method="Nelder-Mead",
                   options={"xatol": 1e-9, "fatol": 1e-12}).x
    assert np.linalg.norm(g - ref) < 1e-5
    assert np.linalg.norm(g - [0.6, 0.1]) < 0.015 < np.linalg.norm(pts.mean(axis=0) - [0.6, 0.1])


def test_fixes_from_moved_poses_map_back_to_the_first_frame() -> None:
    obj_paper = np.array([0.7, 0.2])                   # x away from the array, y along it
    obj_world = obj_paper[::-1]                        # the array frame: x along it, y broadside
    looks, fixes = [], []
    dummy = ChannelSnapshot("E200", np.ones(ARRAY.count, dtype=complex), 0.0, 1, np.zeros(ARRAY.count))
    for pose, psi in (((0.0, 0.0), 0.0), ((0.05, 0.12), 0.1), ((-0.03, 0.2), -0.2)):
        # the robot turned by psi sees the world rotated by -psi about its pose (the far fusion's convention)
        rot = np.array([[np.cos(psi), -np.sin(psi)], [np.sin(psi), np.cos(psi)]])
        bx, by = rot @ (obj_world - np.asarray(pose))
        looks.append(Look(dummy, np.asarray(pose), psi))
        fixes.append(LocationFix(float(by), float(bx), (0.0, 0.0), 1.0, np.zeros((1, 1))))
    mapped = in_first_frame(looks, fixes)
    assert np.allclose(mapped, obj_paper[None, :], atol=1e-12)


@pytest.fixture(scope="module")
def room() -> EvaluationSetup:
    return prepare(ARRAY, "room", 31)


def test_fusion_over_motion_beats_one_look_in_the_room(room: EvaluationSetup) -> None:
    result = evaluate_near(room, 10, 31, diversity=Diversity(motion_m=0.3))
    r = result.report
    assert r["looks"] == 9 and r["looks_used_mean"] > 7
    assert r["mean_error_m"] < 0.7 * r["single_mean_error_m"]
    assert r["nrp_paper_fused_mean_error_m"] < r["nrp_paper_mean_error_m"]


def test_near_range_refuses_a_hopping_reader_without_near_models_per_channel(room: EvaluationSetup) -> None:
    with pytest.raises(PoloError, match="--near-channels"):
        evaluate_near(room, 5, 31, diversity=Diversity(hop="fcc"))


def test_eval_near_motion_reports_the_fused_and_the_single_look_keys(capsys: pytest.CaptureFixture[str]) -> None:
    from polo.cli.main import main

    assert main(["eval", "near", "--scene", "outdoor", "--points", "4", "--seed", "12", "--motion-m", "0.2",
                 "--looks", "3", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["looks"] == 3 and report["motion_m"] == 0.2
    for key in ("mean_error_m", "single_mean_error_m", "nrp_paper_fused_mean_error_m", "nrp_paper_mean_error_m",
                "nrp_paper_fused_room_mean_error_m", "near_far_accuracy"):
        assert key in report, key
    assert report["mean_error_m"] < 0.02  # outdoors one path: every look is near the truth
    assert main(["eval", "near", "--scene", "outdoor", "--points", "4", "--motion-m", "0.2", "--signal"]) == 2
    assert "--signal" in capsys.readouterr().err


def test_the_ideal_channel_follows_the_carrier() -> None:
    pts = np.array([[0.1, 0.6], [-0.3, 0.45]])
    base = ARRAY.ideal_channel(pts)
    assert np.array_equal(ARRAY.ideal_channel(pts, None), base)
    # exp(-j 2k L) is the square of exp(-j k L): twice the carrier doubles every phase
    assert np.allclose(ARRAY.ideal_channel(pts, 2.0 * ARRAY.frequency_hz), base**2, atol=1e-12)

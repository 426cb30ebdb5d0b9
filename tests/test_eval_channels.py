"""The evaluation on a per-channel calibration: each snapshot located with its channel's model (far and near), the
fusion's manifold per channel, near range on a hopping reader, and objects at a fixed range; checked against
object positions the localizers never see."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from polo.array import load_array
from polo.calibration.fileformat import save_calibration
from polo.calibration.model import Calibration
from polo.calibration.plan import CalibrationPlan
from polo.calibration.procedure import run_calibration
from polo.errors import PoloError
from polo.evaluation import (
    Diversity,
    EvaluationSetup,
    angle_error_deg,
    evaluate_far,
    evaluate_near,
    far_by_channel,
    far_position_m,
    prepare,
)
from polo.localize.diversity import DiversityFusion, Look
from polo.localize.ssde import Ssde
from polo.sdr.emulator.measure import ChannelLevelTce, HopSchedule
from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
from polo.sdr.emulator.scene import make_scene
from polo.sdr.gen2.regions import channel_plan

ARRAY = load_array()
PHYSICS = ArrayPhysics.build(ARRAY, seed=UNIT_SEED)
# The coarse test plan of test_calibration_channels (16 packets, 5 deg far arc, 10 cm near grid).
COARSE = CalibrationPlan(far_theta_step_deg=5.0, near_step_m=0.1, packets=16, near_far_near_step_m=0.2,
                         near_far_far_theta_step_deg=35.0, near_far_far_distances_m=(2.0, 5.0))
FCC_SUBSET = (902.75e6, 912.75e6, 922.25e6)


def calibrate(channels: tuple[float, ...], near_hz: float) -> Calibration:
    plan = dataclasses.replace(COARSE, frequency_hz=near_hz, channels_hz=channels, near_on_channels=True)
    outdoor = ChannelLevelTce(PHYSICS, make_scene("outdoor", seed=5))
    return run_calibration(ARRAY, outdoor, np.random.default_rng(5), plan)


@pytest.fixture(scope="module")
def fcc3() -> Calibration:
    """Three FCC channels 10 MHz apart, the near grid on each."""
    return calibrate(FCC_SUBSET, 922.25e6)


@pytest.fixture(scope="module")
def china() -> Calibration:
    """Every channel of the China plan, the near grid on each."""
    centres = tuple(channel_plan("china").centres_hz)
    return calibrate(centres, min(centres, key=lambda f: abs(f - ARRAY.frequency_hz)))


def lowest_channel_snapshots(setup: EvaluationSetup, count: int) -> tuple[np.ndarray, list]:
    """Far objects outdoors measured on 902.75 MHz (a dwell of the hopping reader on it), 20 MHz below the one-
    channel view's carrier."""
    hop = HopSchedule.from_plan("fcc", 2)
    starts = np.arange(200) * hop.dwell_s + 0.01
    start = starts[hop.channel_hz(starts) == FCC_SUBSET[0]][0]
    rng = np.random.default_rng(3)
    theta, dist = np.deg2rad(rng.uniform(-60, 60, count)), rng.uniform(2.0, 6.0, count)
    meter = ChannelLevelTce(setup.physics, setup.scene, hop=hop)
    snaps = meter.snapshots(far_position_m(theta, dist), 8, rng, start_times_s=np.full(count, start))
    assert {s.channel_hz for s in snaps} == {FCC_SUBSET[0]}
    return theta, snaps


def test_far_localizers_are_built_on_each_snapshots_channel(fcc3: Calibration) -> None:
    setup = prepare(ARRAY, "outdoor", 21, calibration=fcc3)
    get = far_by_channel(setup, lambda a, c, f: (a, c, f))
    for model in fcc3.channels:
        array, ccc, far = get(model.channel_hz + 3e3)  # the radio's carrier offset: still that channel
        assert array.frequency_hz == model.channel_hz and ccc is model.ccc and far is model.cim_far
    assert get(907e6) is get(FCC_SUBSET[0])              # not calibrated: the nearest channel, built once
    assert get(None)[0].frequency_hz == fcc3.metadata.frequency_hz


def test_ssde_on_the_snapshots_channel_beats_the_one_channel_model(fcc3: Calibration) -> None:
    theta, snaps = lowest_channel_snapshots(prepare(ARRAY, "outdoor", 21, calibration=fcc3), 30)
    errors = {}
    for name, cal in (("per_channel", fcc3), ("one_channel", dataclasses.replace(fcc3, channels=()))):
        get = far_by_channel(prepare(ARRAY, "outdoor", 21, calibration=cal), lambda a, c, f: Ssde(a, c, f))
        errors[name] = np.mean(angle_error_deg(np.array([get(s.channel_hz).estimate(s).theta_rad for s in snaps]),
                                               theta))
    assert errors["per_channel"] < 0.5
    assert errors["per_channel"] < 0.6 * errors["one_channel"]


def test_fusion_uses_each_channels_reference_and_manifold(fcc3: Calibration) -> None:
    setup = prepare(ARRAY, "outdoor", 21, calibration=fcc3)
    theta, snaps = lowest_channel_snapshots(setup, 30)
    per, one = DiversityFusion(ARRAY, fcc3), DiversityFusion(ARRAY, dataclasses.replace(fcc3, channels=()))
    low = FCC_SUBSET[0]
    assert not np.allclose(per.vectors(low), one.vectors(low))  # the 902.75 MHz far model, not 922.25 MHz's ramped
    assert np.allclose(per.vectors(FCC_SUBSET[2]), one.vectors(FCC_SUBSET[2]))  # the file's own channel
    errors = {name: np.mean(angle_error_deg(np.array([f.estimate([Look(s)]).theta_rad for s in snaps]), theta))
              for name, f in (("per", per), ("one", one))}
    assert errors["per"] < 0.4
    assert errors["per"] <= errors["one"]


def test_far_evaluation_on_a_hopping_reader_fuses_on_the_channel_models(fcc3: Calibration) -> None:
    result = evaluate_far(prepare(ARRAY, "outdoor", 23, calibration=fcc3), 16, 23, diversity=Diversity(hop="fcc",
                                                                                                        looks=8))
    r = result.report
    assert r["calibrated_channels"] == 3 and r["looks"] == 8
    assert r["mean_error_deg"] < 0.4
    assert r["mean_error_deg"] < r["single_mean_error_deg"] and r["mean_error_deg"] < r["ssde_paper_mean_error_deg"]


def test_objects_at_a_fixed_range() -> None:
    setup = prepare(ARRAY, "outdoor", 25)
    result = evaluate_far(setup, 6, 25, range_m=4.5)
    assert result.report["range_m"] == 4.5 and result.report["worst_case"]["distance_m"] == pytest.approx(4.5)
    assert result.report["mean_error_deg"] < 1.0
    with pytest.raises(PoloError, match="range-m"):
        evaluate_far(prepare(ARRAY, "room", 25, calibration=setup.calibration), 3, 25, range_m=40.0)


def test_near_range_on_a_hopping_reader_with_near_models_per_channel(china: Calibration) -> None:
    result = evaluate_near(prepare(ARRAY, "outdoor", 27, calibration=china), 5, 27, diversity=Diversity(hop="china"))
    r = result.report
    assert r["hop"] == "china" and r["looks"] == 16 and r["looks_used_mean"] > 12
    assert r["calibrated_channels"] == 16
    assert r["mean_error_m"] < 0.02  # outdoors one path: every channel's look near the truth
    assert r["near_far_accuracy"] > 0.9


def test_near_range_on_a_hopping_reader_is_refused_without_them(china: Calibration) -> None:
    one = prepare(ARRAY, "outdoor", 27, calibration=dataclasses.replace(china, channels=()))
    with pytest.raises(PoloError, match="--near-channels"):
        evaluate_near(one, 3, 27, diversity=Diversity(hop="china"))
    # near models on some channels only: the others would borrow a neighbour's coupling
    partial = dataclasses.replace(china, channels=tuple(dataclasses.replace(c, cim_near=None) if k % 2 else c
                                                        for k, c in enumerate(china.channels)))
    with pytest.raises(PoloError, match="every channel"):
        evaluate_near(prepare(ARRAY, "outdoor", 27, calibration=partial), 3, 27, diversity=Diversity(hop="china"))
    with pytest.raises(PoloError, match="every channel"):
        evaluate_near(prepare(ARRAY, "outdoor", 27, calibration=china), 3, 27, diversity=Diversity(hop="fcc"))


def test_eval_cli_takes_the_per_channel_file_and_the_range(china: Calibration, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    from polo.cli.main import main

    path = tmp_path / "china.npz"
    save_calibration(china, path)
    assert main(["eval", "near", "--scene", "outdoor", "--points", "2", "--seed", "29", "--hop", "china",
                 "--calibration", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["hop"] == "china" and report["calibrated_channels"] == 16 and report["mean_error_m"] < 0.03
    assert main(["eval", "far", "--scene", "outdoor", "--points", "3", "--seed", "29", "--range-m", "3.5",
                 "--calibration", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["range_m"] == 3.5
    one = tmp_path / "one.npz"
    save_calibration(dataclasses.replace(china, channels=()), one)
    assert main(["eval", "near", "--scene", "outdoor", "--points", "2", "--hop", "china",
                 "--calibration", str(one)]) == 2
    err = capsys.readouterr().err
    assert "--near-channels" in err and len(err.strip().splitlines()) == 1
    assert main(["eval", "near", "--scene", "outdoor", "--hop", "fcc"]) == 2  # refused before calibrating
    assert "--calibration" in capsys.readouterr().err

"""Channel-level hopping (each packet on the channel of its time) and the fusion of an object's looks over
channels and robot poses, checked against object positions the localizers never see."""

from __future__ import annotations

import numpy as np
import pytest

from polo.array import load_array
from polo.errors import PoloError
from polo.evaluation import EvaluationSetup, angle_error_deg, far_position_m, prepare, replace_meter, static_looks
from polo.localize.diversity import DiversityConfig, DiversityFusion, Look
from polo.localize.ssde import Ssde
from polo.sdr.emulator.measure import ChannelLevelTce, HopSchedule, physics_at
from polo.sdr.gen2.regions import channel_plan

ARRAY = load_array()


@pytest.fixture(scope="module")
def outdoor() -> EvaluationSetup:
    return prepare(ARRAY, "outdoor", 17)


def test_schedule_follows_the_plan_and_keeps_snapshots_inside_a_dwell() -> None:
    plan = channel_plan("fcc")
    hop = HopSchedule.from_plan("fcc", 3)
    assert sorted(hop.order.tolist()) == list(range(plan.count))  # every channel once per cycle
    times = np.arange(plan.count) * plan.max_dwell_s + 0.1
    assert np.array_equal(np.sort(hop.channel_hz(times)), plan.centres_hz)
    starts = hop.within_dwell(np.array([0.1, plan.max_dwell_s - 0.01]), 0.05)
    assert starts[0] == pytest.approx(0.1) and starts[1] == pytest.approx(plan.max_dwell_s)
    with pytest.raises(PoloError, match="fewer packets"):
        hop.within_dwell(np.zeros(1), 2 * plan.max_dwell_s)


def test_snapshots_are_measured_and_tagged_on_their_channel(outdoor: EvaluationSetup) -> None:
    hop = HopSchedule.from_plan("fcc", 5)
    meter = ChannelLevelTce(outdoor.physics, outdoor.scene, hop=hop)
    pos = np.repeat(far_position_m(np.deg2rad([30.0]), 4.0), 3, axis=0)
    starts = np.array([0.0, hop.dwell_s, 2 * hop.dwell_s]) + 0.01
    snaps = meter.snapshots(pos, 8, np.random.default_rng(1), start_times_s=starts)
    assert [s.channel_hz for s in snaps] == pytest.approx(hop.channel_hz(starts).tolist())
    # the same object on another carrier: the array's response changes (physics at that frequency) ...
    assert np.linalg.norm(snaps[0].h - snaps[1].h) > 0.05 * np.linalg.norm(snaps[0].h)
    # ... and is what the array solved at that carrier gives, wire lengths unchanged
    other = physics_at(outdoor.physics, float(snaps[1].channel_hz))
    assert np.array_equal(other.element_lengths_m, outdoor.physics.element_lengths_m)
    assert other.array.frequency_hz == snaps[1].channel_hz


def test_static_looks_are_measured_for_all_objects_on_the_dwells_that_follow(outdoor: EvaluationSetup) -> None:
    hop = HopSchedule.from_plan("fcc", 6)
    setup = replace_meter(outdoor, ChannelLevelTce(outdoor.physics, outdoor.scene, hop=hop))
    objects = far_position_m(np.deg2rad([-20.0, 5.0, 40.0]), np.array([2.5, 3.0, 4.0]))
    first = setup.meter.snapshots(objects, 8, np.random.default_rng(2))
    looks = static_looks(setup, objects, first, 5, hop, 8, np.random.default_rng(3))
    for obj, snap, own in zip(objects, first, looks, strict=True):
        assert own[0].snapshot is snap and len(own) == 5
        expected = hop.channel_hz(snap.time_s + hop.dwell_s * np.arange(5))
        assert [lk.snapshot.channel_hz for lk in own] == pytest.approx(expected.tolist())
        # each look is its own object's channel: measuring that object alone on that carrier gives it, up to the
        # receiver noise (4 standard deviations of the difference)
        b = own[2].snapshot
        a = setup.meter.snapshots(obj[None], 8, np.random.default_rng(4), start_times_s=np.array([b.time_s]))[0]
        assert np.linalg.norm(a.h - b.h) < 4.0 * np.sqrt(np.sum(a.noise_std**2 + b.noise_std**2))


def test_fusion_over_fcc_channels_beats_one_snapshot(outdoor: EvaluationSetup) -> None:
    cal = outdoor.calibration
    hop = HopSchedule.from_plan("fcc", 9)
    meter = ChannelLevelTce(outdoor.physics, outdoor.scene, hop=hop)
    rng = np.random.default_rng(4)
    theta = np.deg2rad(rng.uniform(-60, 60, 10))
    dist = rng.uniform(2.0, 6.0, 10)
    ssde, fusion = Ssde(ARRAY, cal.ccc, cal.cim_far), DiversityFusion(ARRAY, cal)
    single, fused = [], []
    for j, obj in enumerate(far_position_m(theta, dist)):
        looks = meter.snapshots(np.repeat(obj[None], 8, axis=0), 8, rng,
                                start_times_s=(8 * j + np.arange(8)) * hop.dwell_s + 0.01)
        assert len({s.channel_hz for s in looks}) == 8
        single.append(angle_error_deg(ssde.estimate(looks[0]).theta_rad, theta[j]))
        fused.append(angle_error_deg(fusion.estimate([Look(s) for s in looks]).theta_rad, theta[j]))
    assert np.mean(fused) < 0.6
    assert np.mean(fused) < np.mean(single)


def test_fusion_over_poses_uses_odometry(outdoor: EvaluationSetup) -> None:
    """The robot slides 0.6 m sideways past an object 2.5 m away: the bearing turns by ~14 deg over the poses,
    which the fusion must follow through the (2 % wrong) odometry to give the direction from the first pose."""
    cal = outdoor.calibration
    fusion = DiversityFusion(ARRAY, cal)
    rng = np.random.default_rng(8)
    theta0 = np.deg2rad(10.0)
    obj = far_position_m(np.array([theta0]), 2.5)[0]
    poses = np.column_stack([np.linspace(0.0, 0.6, 7), np.zeros(7)])
    looks = []
    for p in poses:
        snap = outdoor.meter.snapshot(obj - np.r_[p, 0.0], 8, rng)
        looks.append(Look(snap, 1.02 * p, 0.0))
    err = angle_error_deg(fusion.estimate(looks).theta_rad, theta0)
    unmoved = angle_error_deg(fusion.estimate([Look(lk.snapshot) for lk in looks]).theta_rad, theta0)
    assert err < 0.7
    assert unmoved > 3.0


def test_delay_choice_finds_the_line_of_sight_in_the_aisle(outdoor: EvaluationSetup) -> None:
    """In the warehouse aisle the shelving's images are nearly as strong as the line of sight, and the fused
    spectrum's peak often sits on one; the paths' delays over the FCC band pick the line of sight."""
    aisle = prepare(ARRAY, "warehouse", 41, calibration=outdoor.calibration)
    hop = HopSchedule.from_plan("fcc", 41)
    meter = ChannelLevelTce(aisle.physics, aisle.scene, hop=hop)
    rng = np.random.default_rng(41)
    theta, dist = np.deg2rad(rng.uniform(-35, 35, 6)), rng.uniform(2.5, 5.5, 6)
    looks = [meter.snapshots(np.repeat(obj[None], 50, axis=0), 8, rng,
                             start_times_s=(50 * j + np.arange(50)) * hop.dwell_s + 0.01)
             for j, obj in enumerate(far_position_m(theta, dist))]
    errors = {}
    for name, config in (("delay", DiversityConfig()), ("spectrum", DiversityConfig(delay=None))):
        fusion = DiversityFusion(ARRAY, outdoor.calibration, config)
        errors[name] = angle_error_deg(np.array([fusion.estimate([Look(s) for s in obj if s.valid]).theta_rad
                                                 for obj in looks]), theta)
    assert np.mean(errors["delay"]) < 0.5 * np.mean(errors["spectrum"])
    assert np.max(errors["delay"]) < 10.0

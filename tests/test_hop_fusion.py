"""Channel-level hopping (each packet on the channel of its time) and the fusion of an object's looks over
channels and robot poses, checked against object positions the localizers never see."""

from __future__ import annotations

import numpy as np
import pytest

from polo.array import load_array
from polo.errors import PoloError
from polo.evaluation import EvaluationSetup, angle_error_deg, far_position_m, prepare
from polo.localize.diversity import DiversityFusion, Look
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

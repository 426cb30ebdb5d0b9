"""A calibration per reader channel: plan, measurement, journal and resume, file format, and the locator's choice of
the snapshot's channel model."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from polo.array import load_array, paper_to_world
from polo.calibration.fileformat import load_calibration, save_calibration
from polo.calibration.journal import Identity, Journal, read_journal
from polo.calibration.meter import Measurement, SnapshotMeterAdapter
from polo.calibration.model import Calibration
from polo.calibration.plan import CalibrationPlan, Placement, far_position_m, make_plan, resolve_channels
from polo.calibration.procedure import Session, build_calibration
from polo.errors import CalibrationError
from polo.localize.locator import Locator
from polo.sdr.emulator.measure import ChannelLevelTce, HopSchedule
from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
from polo.sdr.emulator.scene import make_scene

ARRAY = load_array()
PHYSICS = ArrayPhysics.build(ARRAY, seed=UNIT_SEED)
CHANNELS = (902.75e6, 912.75e6, 922.25e6)
# 3 CCC + 31 x 3 far + 90 near + training: the test plan of test_calibration_procedure on three channels.
PLAN = CalibrationPlan(far_theta_step_deg=5.0, near_step_m=0.1, packets=16, near_far_near_step_m=0.2,
                       near_far_far_theta_step_deg=35.0, near_far_far_distances_m=(2.0, 5.0),
                       frequency_hz=922.25e6, channels_hz=CHANNELS)


def meter() -> SnapshotMeterAdapter:
    return SnapshotMeterAdapter(ChannelLevelTce(PHYSICS, make_scene("outdoor", seed=0)))


def identity(plan: CalibrationPlan = PLAN) -> Identity:
    return Identity.make(ARRAY, plan, seed=3, method="channel-level emulator", scene="outdoor")


def calibrate(path: Path, m: object = None) -> Calibration:
    journal = Journal.create(path, identity())
    Session(ARRAY, identity(), m or meter()).measure(journal, {})
    return build_calibration(ARRAY, identity(), read_journal(path).records, created_utc="x")


@pytest.fixture(scope="module")
def journal_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("multi") / "j.jsonl"


@pytest.fixture(scope="module")
def multi(journal_path: Path) -> Calibration:
    return calibrate(journal_path)


def test_plan_measures_every_channel_before_moving_on() -> None:
    placements = make_plan(PLAN)
    assert [(p.step, p.channel_hz) for p in placements[:3]] == [("ccc", f) for f in CHANNELS]
    far = [p for p in placements if p.step == "far"]
    assert len(far) == 31 * 3
    for k in range(0, len(far), 3):
        assert {p.position_m for p in far[k:k + 3]} == {far[k].position_m}  # one position, three channels
        assert tuple(p.channel_hz for p in far[k:k + 3]) == CHANNELS
    assert {p.channel_hz for p in placements if p.step in ("near", "nearfar")} == {922.25e6}
    assert "channel 902.750 MHz" in placements[0].describe()
    single = make_plan(dataclasses.replace(PLAN, channels_hz=(), frequency_hz=None))
    assert {p.channel_hz for p in single} == {None} and len(single) == len(placements) - 2 - 31 * 2


def test_channels_from_a_region_or_a_list() -> None:
    fcc, near = resolve_channels("fcc", None, ARRAY)
    assert len(fcc) == 50 and fcc[0] == 902.75e6 and near == 921.75e6  # nearest to 922 MHz (the lower of two)
    listed, near = resolve_channels("925.25,915.25", 915.25, ARRAY)
    assert listed == (915.25e6, 925.25e6) and near == 915.25e6
    with pytest.raises(CalibrationError, match="not one of the --channels"):
        resolve_channels("915.25,925.25", 920.0, ARRAY)
    with pytest.raises(CalibrationError, match="neither a channel plan"):
        resolve_channels("fcc2", None, ARRAY)
    with pytest.raises(CalibrationError, match="increasing"):
        CalibrationPlan(frequency_hz=915e6, channels_hz=(925e6, 915e6))
    with pytest.raises(CalibrationError, match="not one of the calibration channels"):
        CalibrationPlan(frequency_hz=916e6, channels_hz=(915e6, 925e6))


def test_each_channel_gets_its_own_reference_and_far_model(multi: Calibration, journal_path: Path) -> None:
    assert np.array_equal(multi.channels_hz, CHANNELS) and multi.metadata.frequency_hz == 922.25e6
    own = multi.channels[2]
    assert np.array_equal(own.ccc.h0, multi.ccc.h0) and np.array_equal(own.cim_far.h, multi.cim_far.h)
    # The coupling changes over 20 MHz: the references differ well beyond their noise.
    lo, hi = multi.channels[0], multi.channels[2]
    assert np.max(np.abs(np.angle(lo.ccc.h0 / hi.ccc.h0))) > 0.05
    assert np.max(np.abs(np.angle(lo.cim_far.h / hi.cim_far.h))) > 0.05
    # Each snapshot in the journal was measured on its placement's channel.
    records = read_journal(journal_path).records
    plan = make_plan(PLAN)
    assert all(r.snapshot.channel_hz == plan[i].channel_hz for i, r in records.items())


def test_the_snapshots_channel_model_locates_it_best(multi: Calibration) -> None:
    """Far objects measured on 902.75 MHz (truth kept here): the per-channel file beats the one-channel file."""
    single = dataclasses.replace(multi, channels=())
    rng = np.random.default_rng(5)
    theta = np.deg2rad(rng.uniform(-60, 60, 40))
    snaps = ChannelLevelTce(PHYSICS, make_scene("outdoor", seed=3), channel_hz=902.75e6).snapshots(
        far_position_m(theta, rng.uniform(2, 6, 40)), 64, rng)
    errors = {}
    for name, cal in {"per_channel": multi, "single": single}.items():
        loc = Locator(ARRAY, cal)
        # The far path itself: this is about the channel's far model, not the near/far decision.
        fixes = [loc.direction(s) for s in snaps]
        errors[name] = np.mean([abs(np.rad2deg(f.theta_rad - t)) for f, t in zip(fixes, theta, strict=True)])
        flagged = ["channel_not_calibrated" in f.flags for f in fixes]
        assert all(flagged) == (name == "single") and any(flagged) == (name == "single")
    assert errors["per_channel"] < 0.7 * errors["single"]


def test_an_uncalibrated_channel_uses_the_nearest_with_a_flag(multi: Calibration) -> None:
    exact = multi.far_model(912.75e6)
    assert exact.channel_hz == 912.75e6 and exact.flags == ()
    near = multi.far_model(914.0e6)
    assert near.channel_hz == 912.75e6 and near.flags == ("channel_not_calibrated",)
    assert multi.far_model(None).flags == ("channel_unknown",)
    single = dataclasses.replace(multi, channels=())
    assert single.far_model(None).flags == () and single.far_model(922.25e6).flags == ()
    assert single.far_model(902.75e6).flags == ("channel_not_calibrated",)


def test_file_round_trip_and_integrity(multi: Calibration, tmp_path: Path) -> None:
    path = save_calibration(multi, tmp_path / "cal.npz")
    back = load_calibration(path, ARRAY)
    assert np.array_equal(back.channels_hz, CHANNELS)
    for a, b in zip(back.channels, multi.channels, strict=True):
        assert a.channel_hz == b.channel_hz
        np.testing.assert_array_equal(a.ccc.h0, b.ccc.h0)
        np.testing.assert_array_equal(a.cim_far.h, b.cim_far.h)
    one = load_calibration(save_calibration(dataclasses.replace(multi, channels=()), tmp_path / "one.npz"), ARRAY)
    assert one.channels == ()
    with np.load(path, allow_pickle=False) as npz:
        contents = {name: npz[name] for name in npz.files}
    meta = json.loads(bytes(contents.pop("meta")).decode())

    def write(m: dict, c: dict[str, np.ndarray]) -> Path:
        out = tmp_path / "bad.npz"
        np.savez(out, meta=np.frombuffer(json.dumps(m).encode(), dtype=np.uint8), **c)
        return out

    damaged = dict(contents, channels_far_h=contents["channels_far_h"] * 1.01)
    with pytest.raises(CalibrationError, match="'channels_far_h' is missing or damaged"):
        load_calibration(write(meta, damaged))
    edited = dict(meta, channels_hz=[902.75e6, 912.75e6, 922.5e6])
    with pytest.raises(CalibrationError, match="metadata is damaged or was edited"):
        load_calibration(write(edited, contents))
    from polo.calibration import fileformat

    for channels, words in (([902.75e6, 912.75e6, 923e6], "own channel is missing"),
                            ([912.75e6, 902.75e6, 922.25e6], "increasing")):
        forged = dict(meta, channels_hz=channels)
        forged["meta_sha256"] = fileformat._meta_digest(forged)
        with pytest.raises(CalibrationError, match=words):
            load_calibration(write(forged, contents))


def test_interrupted_between_channels_resumes_to_the_same_models(multi: Calibration, tmp_path: Path) -> None:
    stop = 3 + 3 * 7 + 2  # inside a far position, after its first channel

    class Interrupting:
        def __init__(self) -> None:
            self.inner, self.calls = meter(), 0

        def measure(self, position_m: np.ndarray, packets: int, rng: np.random.Generator) -> Measurement:
            return self.inner.measure(position_m, packets, rng)

        def measure_on(self, channel_hz: float, position_m: np.ndarray, packets: int,
                       rng: np.random.Generator) -> Measurement:
            self.calls += 1
            if self.calls == stop:
                raise KeyboardInterrupt
            return self.inner.measure_on(channel_hz, position_m, packets, rng)

    path = tmp_path / "cut.jsonl"
    with pytest.raises(KeyboardInterrupt):
        calibrate(path, Interrupting())
    journal, contents = Journal.resume(path, identity(), make_plan(PLAN))
    assert len(contents.records) == stop - 1
    Session(ARRAY, identity(), meter()).measure(journal, dict(contents.records))
    resumed = build_calibration(ARRAY, identity(), read_journal(path).records, created_utc="x")
    for a, b in zip(resumed.channels, multi.channels, strict=True):
        np.testing.assert_array_equal(a.ccc.h0, b.ccc.h0)
        np.testing.assert_array_equal(a.cim_far.h, b.cim_far.h)
    np.testing.assert_array_equal(resumed.cim_near.h, multi.cim_near.h)
    other = identity(dataclasses.replace(PLAN, channels_hz=CHANNELS[1:]))
    before = path.read_bytes()
    with pytest.raises(CalibrationError, match="3 channels 902.750-922.250 MHz, not 2 channels") as err:
        Journal.resume(path, other, make_plan(other.plan))
    assert "\n" not in str(err.value) and path.read_bytes() == before


def test_the_tag_moves_once_per_position(tmp_path: Path) -> None:
    moves: list[Placement] = []

    class Counting:
        def move_to(self, placement: Placement, total: int) -> None:
            moves.append(placement)

    ident = identity()
    Session(ARRAY, ident, meter(), Counting()).measure(Journal.create(tmp_path / "j.jsonl", ident), {},
                                                       steps=("ccc", "far"))
    assert len(moves) == 1 + 31  # the CCC position once, then each far direction once
    assert all(a.position_m != b.position_m for a, b in zip(moves, moves[1:], strict=False))


def test_a_one_channel_meter_is_refused_for_several_channels(tmp_path: Path) -> None:
    class OneChannel:
        def measure(self, position_m: np.ndarray, packets: int, rng: np.random.Generator) -> Measurement:
            raise AssertionError("must not be asked")

    ident = identity()
    with pytest.raises(CalibrationError, match="one reader channel only"):
        Session(ARRAY, ident, OneChannel()).measure(Journal.create(tmp_path / "j.jsonl", ident), {})

    class SignalLike:
        def snapshots(self, tag_positions_m: np.ndarray, packets: int, rng: np.random.Generator) -> list:
            raise AssertionError("must not be asked")

    with pytest.raises(CalibrationError, match="one reader channel only"):
        SnapshotMeterAdapter(SignalLike()).measure_on(915e6, np.zeros(3), 8, np.random.default_rng(0))


def test_a_reader_held_on_a_channel_is_the_hopping_readers_dwell_on_it() -> None:
    scene = make_scene("outdoor", seed=0)
    pos = far_position_m(np.deg2rad([-30.0, 10.0]), 3.0)
    held = ChannelLevelTce(PHYSICS, scene).at_channel(912.75e6)
    hop = ChannelLevelTce(PHYSICS, scene, hop=HopSchedule(np.array([912.75e6]), np.array([0]), 0.4))
    a = held.snapshots(pos, 8, np.random.default_rng(1))
    b = hop.snapshots(pos, 8, np.random.default_rng(1))
    for x, y in zip(a, b, strict=True):
        assert x.channel_hz == y.channel_hz == 912.75e6
        np.testing.assert_array_equal(x.h, y.h)
    own = ChannelLevelTce(PHYSICS, scene).snapshots(pos, 8, np.random.default_rng(1))
    assert np.max(np.abs(np.angle(a[0].h / own[0].h))) > 0.05  # another carrier, another channel
    with pytest.raises(Exception, match="hop or channel_hz"):
        ChannelLevelTce(PHYSICS, scene, hop=hop.hop, channel_hz=912.75e6)


def test_cli_plans_every_channel_and_refuses_bad_lists(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from polo.cli.main import main

    csv = tmp_path / "plan.csv"
    assert main(["calibrate", "plan", "--channels", "fcc", "--plan-only", str(csv)]) == 0
    rows = csv.read_text().splitlines()
    assert rows[0].endswith(",channel_mhz") and len(rows) == 1 + 50 + 151 * 50 + 399 + 143
    assert rows[1].endswith(",902.7500") and rows[-1].endswith(",921.7500")
    capsys.readouterr()
    assert main(["calibrate", "--channels", "915.25,920.25", "--channel-mhz", "919", "--out",
                 str(tmp_path / "c.npz")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not one of the --channels" in err and not list(tmp_path.glob("c.npz*"))


def test_near_models_per_channel_locate_near_objects_on_their_channel(tmp_path: Path) -> None:
    """The near grid on every channel: near objects on 902.75 MHz (truth kept here) are located with that
    channel's near model, better than with the file's own channel's, which the fix flags."""
    plan = dataclasses.replace(PLAN, near_on_channels=True)
    ident = identity(plan)
    journal = Journal.create(tmp_path / "j.jsonl", ident)
    Session(ARRAY, ident, meter()).measure(journal, {})
    cal = build_calibration(ARRAY, ident, read_journal(tmp_path / "j.jsonl").records, created_utc="x")
    assert all(c.cim_near is not None for c in cal.channels)
    back = load_calibration(save_calibration(cal, tmp_path / "cal.npz"), ARRAY)
    for a, b in zip(back.channels, cal.channels, strict=True):
        assert a.cim_near is not None and b.cim_near is not None
        np.testing.assert_array_equal(a.cim_near.h, b.cim_near.h)
    own_only = dataclasses.replace(cal, channels=tuple(dataclasses.replace(c, cim_near=None) for c in cal.channels))
    rng = np.random.default_rng(9)
    pts = np.column_stack([rng.uniform(0.4, 0.9, 30), rng.uniform(-0.3, 0.3, 30)])
    from polo.calibration.plan import near_position_m

    snaps = ChannelLevelTce(PHYSICS, make_scene("outdoor", seed=3), channel_hz=902.75e6).snapshots(
        near_position_m(pts[:, 0], pts[:, 1]), 16, rng)
    errors = {}
    for name, c in {"per_channel": back, "own_only": own_only}.items():
        nrp, flags = Locator(ARRAY, c).nrp_for(902.75e6)
        assert flags == (() if name == "per_channel" else ("channel_not_calibrated",))
        fixes = [nrp.estimate(s) for s in snaps]
        truth_xy = paper_to_world(pts[:, 0], pts[:, 1])
        errors[name] = np.mean([np.hypot(*(f.array_xy_m - t)) for f, t in zip(fixes, truth_xy, strict=True)])
    assert errors["per_channel"] < 0.7 * errors["own_only"]

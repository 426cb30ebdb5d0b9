"""A calibration per reader channel through the signal chain (`polo calibrate --emulated --channels`) and on the
live session (`polo calibrate --live --channels`): the signal chain held on a channel, its per-channel models
against the channel-level ones, the locator's choice, and the live meter's wait for a snapshot on the channel."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pytest

from polo.array import load_array
from polo.calibration.journal import Identity
from polo.calibration.meter import SnapshotMeterAdapter
from polo.calibration.model import Calibration
from polo.calibration.plan import CalibrationPlan, Placement, far_position_m
from polo.calibration.procedure import MemoryJournal, Session, build_calibration
from polo.errors import DeviceError
from polo.localize.locator import Locator
from polo.sdr.emulator.measure import ChannelLevelTce, MeasurementConfig
from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
from polo.sdr.emulator.scene import make_scene
from polo.sdr.emulator.signal_chain import SignalChainTce

ARRAY = load_array()
PHYSICS = ArrayPhysics.build(ARRAY, seed=UNIT_SEED)
CHANNELS = (902.75e6, 922.25e6)
# 2 CCC + 31 x 2 far + 20 near + 17 training: about 100 signal-chain snapshots (some 12 s of CPU).
PLAN = CalibrationPlan(far_theta_step_deg=5.0, near_step_m=0.25, packets=16, near_far_near_step_m=0.3,
                       near_far_far_theta_step_deg=35.0, near_far_far_distances_m=(2.0, 5.0),
                       frequency_hz=922.25e6, channels_hz=CHANNELS)
EPC = "E2000000000000000000000A"


def calibrate(meter: object, method: str) -> Calibration:
    ident = Identity.make(ARRAY, PLAN, seed=3, method=method, scene="outdoor")
    records = Session(ARRAY, ident, SnapshotMeterAdapter(meter)).measure(MemoryJournal(), {})
    return build_calibration(ARRAY, ident, records, created_utc="x")


@pytest.fixture(scope="module")
def signal() -> Calibration:
    return calibrate(SignalChainTce(PHYSICS, make_scene("outdoor", seed=0)), "emulated signal chain")


@pytest.fixture(scope="module")
def channel_level() -> Calibration:
    return calibrate(ChannelLevelTce(PHYSICS, make_scene("outdoor", seed=0)), "channel-level emulator")


def test_the_signal_chain_held_on_a_channel_sees_that_carriers_physics() -> None:
    """Each snapshot names its channel (the receiver's, on the plan's grid) and carries the coupling of that
    carrier: over the broadside snapshot (as the CCC divides), the noiseless channel-level model on the same channel
    matches it, the one on the other channel, 19.5 MHz away, does not."""
    scene = make_scene("outdoor", seed=0)
    chain, level = SignalChainTce(PHYSICS, scene), ChannelLevelTce(PHYSICS, scene, MeasurementConfig(noise=False))
    ref = far_position_m(np.deg2rad(0.0), 3.0)
    assert chain.at_channel(CHANNELS[0]) is chain.at_channel(CHANNELS[0])
    for theta_deg in (-40.0, 20.0):
        pos = far_position_m(np.deg2rad(theta_deg), 3.0)
        for f, other in zip(CHANNELS, CHANNELS[::-1], strict=True):
            held = chain.at_channel(f)
            snap = held.snapshot(pos, 32, np.random.default_rng(1))
            assert snap.valid and snap.channel_hz == f
            h = snap.h / held.snapshot(ref, 32, np.random.default_rng(2)).h
            same, cross = (spread(h * level.at_channel(g).snapshot(ref, 1, np.random.default_rng(0)).h
                                  / level.at_channel(g).snapshot(pos, 1, np.random.default_rng(0)).h)
                           for g in (f, other))
            assert same < 0.1 and cross > 2 * same


def spread(ratio: np.ndarray) -> float:
    """Largest phase of ``ratio`` (N,) about its mean: zero when two channels differ by a common gain only."""
    return float(np.max(np.abs(np.angle(ratio / np.mean(ratio)))))


def test_per_channel_models_through_the_signal_chain_agree_with_the_channel_level_ones(
        signal: Calibration, channel_level: Calibration) -> None:
    assert np.array_equal(signal.channels_hz, CHANNELS) and signal.metadata.frequency_hz == 922.25e6
    for k in range(len(CHANNELS)):
        s, same, other = signal.channels[k], channel_level.channels[k], channel_level.channels[1 - k]
        # The CCC references carry the receiver's own element response (what the CCC divides out): nearer the same
        # channel's all the same; the far models (CCC applied) are compared directly.
        assert spread(s.ccc.h0 / same.ccc.h0) < spread(s.ccc.h0 / other.ccc.h0)
        d_same = np.median(np.abs(np.angle(s.cim_far.h / same.cim_far.h)))
        d_other = np.median(np.abs(np.angle(s.cim_far.h / other.cim_far.h)))
        # Agreement within the measurement noise (16 packets at 3 m), well inside what 19.5 MHz changes.
        assert d_same < 0.07 and d_same < 0.8 * d_other


def test_the_locator_locates_signal_chain_snapshots_with_their_channels_model(signal: Calibration) -> None:
    """Far objects (truth kept here) measured through the signal chain on 902.75 MHz: the locator uses that
    channel's model, unflagged, and beats the file's own channel model on them."""
    rng = np.random.default_rng(7)
    theta = np.deg2rad(rng.uniform(-50, 50, 16))
    chain = SignalChainTce(PHYSICS, make_scene("outdoor", seed=3)).at_channel(CHANNELS[0])
    snaps = [s for s in chain.snapshots(far_position_m(theta, rng.uniform(2.5, 5.0, theta.size)), 16, rng)]
    assert all(s.valid and s.channel_hz == CHANNELS[0] for s in snaps)
    errors = {}
    for name, cal in {"per_channel": signal, "single": dataclasses.replace(signal, channels=())}.items():
        loc = Locator(ARRAY, cal)
        directions = [loc.direction(s) for s in snaps]  # the far path itself, whatever the near/far rule says
        flagged = ["channel_not_calibrated" in d.flags for d in directions]
        assert not any(flagged) if name == "per_channel" else all(flagged)
        errors[name] = float(np.mean([abs(np.rad2deg(d.theta_rad - t)) for d, t in zip(directions, theta,
                                                                                       strict=True)]))
    assert signal.far_model(CHANNELS[0]).channel_hz == CHANNELS[0]
    assert errors["per_channel"] < 2.0 and errors["per_channel"] < errors["single"]


def test_polo_calibrate_emulated_measures_every_channel_through_the_signal_chain() -> None:
    """`--emulated --channels` is no longer refused: its meter holds the signal chain on each channel."""
    from polo.cli.calibrate import _source

    args = argparse.Namespace(live=False, emulated=True, channel_level=False, operator=False, positioner=None,
                              seed=0, channel_mhz=922.25, channels="902.75,922.25", near_channels=False,
                              packets=16, training_packets=8)
    meter, _, identity = _source(ARRAY, args)
    assert identity.method == "emulated signal chain" and identity.plan.channels_hz == CHANNELS
    m = meter.measure_on(CHANNELS[0], far_position_m(np.deg2rad(0.0), 3.0), 8, np.random.default_rng(0))
    assert m.snapshot.valid and m.snapshot.channel_hz == CHANNELS[0] and m.decode_rate is not None


def test_the_live_meter_waits_for_a_snapshot_on_the_channel_asked_for() -> None:
    """The emulated live world does not hop (its reader stays on the radio's centre, the USRP 3.7 kHz off it):
    measure_on takes that channel's snapshots, matching the physics at the tag, and names a channel the reader
    never visits in a one-line error after the timeout (stream time, not wall time)."""
    from polo.session import LiveSession, SessionConfig, SessionMeter

    pos = np.array([0.3, 1.0, 0.0])
    # A short queue: every measurement skips one queue of stream (the backlog from before the tag moved).
    with LiveSession.emulated(ARRAY, "outdoor", SessionConfig(epcs=(EPC,), queue_s=0.25), seed=3,
                              tags=((EPC, tuple(pos)),), realtime=False) as s:
        meter = SessionMeter(s, timeout_s=0.5)
        centre = s.radio.center_freq_hz
        m = meter.measure_on(centre, pos, 12, np.random.default_rng(0))
        assert m.snapshot.packets == 12 and m.decode_rate == 1.0
        assert m.snapshot.channel_hz is not None and m.snapshot.channel_hz != centre  # the receiver's measured one
        n = ARRAY.count
        states = np.vstack([np.zeros(n, dtype=bool), np.eye(n, dtype=bool)])
        rx = s.emulator.physics.received(pos, s.emulator.world.scene, states)
        assert spread(m.snapshot.h / (rx[1:] - rx[0])) < 0.05
        with pytest.raises(DeviceError, match=r"no snapshot of the tag on 902\.750 MHz within 0.5 s"):
            meter.measure_on(902.75e6, pos, 12, np.random.default_rng(0))
        # A two-channel calibration on it (the tag moved by the world, as a robot would) measures the CCC on the
        # reader's channel, then stops at the channel the reader never visits, the journal keeping the first.
        plan = CalibrationPlan(packets=12, frequency_hz=centre, channels_hz=(centre, 927.25e6))
        ident = Identity.make(ARRAY, plan, seed=3, method="live", scene="live")
        journal = MemoryJournal()
        with pytest.raises(DeviceError, match=r"927\.250 MHz"):
            Session(ARRAY, ident, meter, WorldPositioner(s.emulator.world)).measure(journal, {})
        assert [(r.step, r.snapshot.channel_hz is not None and abs(r.snapshot.channel_hz - centre) < 25e3)
                for r in journal.records.values()] == [("ccc", True)]


@dataclasses.dataclass
class WorldPositioner:
    """Moves the calibration tag in the emulated live world (what a robot or a person does on hardware)."""

    world: object

    def move_to(self, placement: Placement, total: int) -> None:
        self.world.place_tag(EPC, placement.position_m)  # type: ignore[attr-defined]

"""The receiver end to end on the signal-level emulator, and every fault the issue lists, injected."""

from dataclasses import replace

import numpy as np
import pytest

from polo.array import load_array
from polo.sdr.emulator.measure import ChannelLevelTce, MeasurementConfig
from polo.sdr.emulator.physics import ArrayPhysics
from polo.sdr.emulator.radio import EmulatedSource, StreamFaults, apply_impairments
from polo.sdr.emulator.reader import TagSpec, inventory
from polo.sdr.emulator.scene import make_scene
from polo.sdr.emulator.signal import render
from polo.sdr.emulator.signal_chain import DEFAULT_EPC, SignalChainConfig, SignalChainTce, board_timeline
from polo.sdr.emulator.timeline import SwitchTimeline
from polo.sdr.receiver import Receiver, ReceiverResult

TAG_POS = (0.5, 1.4, 0.0)
OTHER_EPC = "E2000000000000000000BEEF"


@pytest.fixture(scope="module")
def physics() -> ArrayPhysics:
    return ArrayPhysics.build(load_array(), seed=0)


def _run(physics, *, duration_s=0.05, tags=None, faults=StreamFaults(), corrupt=(), reader_until=None,
         no_switching=False, carrier_gain=1.0, channel_offset_hz=0.0, epc=DEFAULT_EPC, block_s=0.25,
         seed=3, q=0, decode_rn16=False) -> tuple[ReceiverResult, int]:
    cfg = SignalChainConfig()
    cfg = replace(cfg, reader=replace(cfg.reader, q=q),
                  impairments=cfg.impairments.with_(noise_dbc=cfg.noise_dbc(), channel_offset_hz=channel_offset_hz))
    chain = SignalChainTce(physics, make_scene("outdoor"), cfg)
    rng = np.random.default_rng(seed)
    tags = (TagSpec(DEFAULT_EPC, TAG_POS, 0.02),) if tags is None else tags
    tl = board_timeline(cfg.plan, cfg.clock_ppm, cfg.board_start_s, duration_s + 1e-4, 0.0)
    if no_switching:
        tl = SwitchTimeline(tl.change_times_s[:1], tl.open[:1] & False, tl.slot_index[:1])
    sched = inventory(cfg.reader, tags, duration_s, rng, start_s=0.2e-3)
    if corrupt:
        reps = list(sched.replies)
        epcs = [i for i, r in enumerate(reps) if r.kind == "EPC"]
        for k in corrupt:
            r = reps[epcs[k]]
            bits = r.bits.copy()
            bits[40] ^= 1
            reps[epcs[k]] = replace(r, bits=bits)
        sched = replace(sched, replies=tuple(reps))
    amps = tuple(chain.levels.illumination(np.array([t.position_m for t in tags]), chain.scene)) if tags else ()
    clean = render(physics, chain.scene, tl, cfg.reader, sched, tags, cfg.signal, n_samples=int(duration_s * 4e6),
                   tag_amplitudes=amps, reference_tag=chain.reference_tag, reader_on_until_s=reader_until)
    x = apply_impairments(clean.samples * carrier_gain, cfg.impairments, rng, sample_rate_hz=4e6,
                          carrier_power=clean.carrier_power)
    src = EmulatedSource(x, sample_rate_hz=4e6, center_freq_hz=922e6, faults=faults)
    rx = Receiver(replace(chain.receiver_config, epcs=(epc,) if epc else (), packets=4, block_s=block_s,
                          decode_rn16=decode_rn16))
    sent = sum(1 for r in sched.replies if r.kind == "EPC" and r.tag == 0)
    return rx.run(src), sent


def test_clean_capture_gives_snapshots_matching_the_physics(physics) -> None:
    result, sent = _run(physics)
    st = result.status
    assert st.problems == []
    assert st.epc_replies == sent and st.crc_failures == 0 and st.used_replies == sent
    assert len(result.snapshots) == sent // 4
    truth = ChannelLevelTce(physics, make_scene("outdoor"), MeasurementConfig(noise=False, drift=False))
    want = truth.snapshot(np.array(TAG_POS), 1, np.random.default_rng(0)).h
    for snap in result.snapshots:
        assert snap.valid and snap.packets == 4
        scale = np.vdot(want, snap.h) / np.vdot(want, want)  # receiver units and carrier reference phase
        err = np.abs(snap.h / scale - want)
        assert np.all(err < 5 * snap.noise_std / abs(scale) + 0.05 * np.abs(want))


def test_overflow_marks_and_realigns(physics) -> None:
    result, sent = _run(physics, faults=StreamFaults(overflow_at=(90_000,), drop=3000))
    st = result.status
    assert st.overflows == 1 and st.blocks == 2
    assert any("overflow" in p for p in st.problems)
    # At most the reply cut by the gap is lost; every snapshot is valid.
    assert st.used_replies >= sent - 1
    assert result.snapshots and all(s.valid for s in result.snapshots)


def test_crc_failure_drops_only_that_reply(physics) -> None:
    result, sent = _run(physics, corrupt=(1, 3))
    st = result.status
    assert st.crc_failures == 2
    assert st.used_replies == st.epc_replies - 2 == sent - 2


def test_missing_tag_reported(physics) -> None:
    result, _ = _run(physics, tags=())
    assert not result.snapshots
    assert any("no tag replies" in p for p in result.status.problems)


def test_other_tag_ignored_and_collisions_survive(physics) -> None:
    tags = (TagSpec(DEFAULT_EPC, TAG_POS, 0.02), TagSpec(OTHER_EPC, (-0.8, 2.0, 0.0), -0.01))
    result, sent = _run(physics, tags=tags, q=1, duration_s=0.08)
    st = result.status
    assert st.other_epcs >= 1
    assert st.used_replies == sent
    assert all(s.epc == DEFAULT_EPC for s in result.snapshots)


def test_reader_stopping_is_reported(physics) -> None:
    result, _ = _run(physics, duration_s=0.08, reader_until=0.04, block_s=(1 << 16) / 4e6)
    st = result.status
    assert st.no_carrier_blocks >= 1
    assert any("carrier was missing" in p for p in st.problems)
    assert st.used_replies >= 4


def test_wrong_centre_frequency_is_reported(physics) -> None:
    result, _ = _run(physics, carrier_gain=1e-6)
    assert not result.snapshots
    assert any("centre frequency" in p for p in result.status.problems)


def test_no_switching_is_reported(physics) -> None:
    result, _ = _run(physics, no_switching=True)
    assert not result.snapshots
    assert any("no slot switching" in p for p in result.status.problems)


def test_reader_on_another_channel_is_followed(physics) -> None:
    result, sent = _run(physics, channel_offset_hz=1.0e6)
    assert result.status.carrier_hz == pytest.approx(1.0e6 + 3.7e3, abs=5.0)
    assert result.status.used_replies == sent


def test_late_start_and_timeouts(physics) -> None:
    result, sent = _run(physics, faults=StreamFaults(late_start=7000, timeouts_at_chunk=(3, 4)))
    st = result.status
    assert st.timeouts == 2 and st.overflows == 0
    assert st.used_replies >= sent - 1


def test_real_capture_without_array_gives_a_clear_status() -> None:
    """The real Gen2 capture (no tag array, reader and receiver locked): carrier at 0 Hz found, and the
    missing switching reported instead of snapshots."""
    import glob
    import os

    from polo.sdr.frontend import FrontEndConfig
    from polo.sdr.gen2.tag_encoding import ReplyFormat
    from polo.sdr.receiver import ReceiverConfig
    from polo.sdr.sources import SigmfSource

    here = os.path.dirname(__file__)
    path = sorted(glob.glob(os.path.join(here, "data", "gen2-capture", "*.sigmf-meta")))[0]
    src = SigmfSource(path)
    cfg = ReceiverConfig(sample_rate_hz=src.sample_rate_hz, reply=ReplyFormat(blf_hz=40e3, m=2, trext=True),
                         frontend=FrontEndConfig.for_reply(src.sample_rate_hz, 40e3))
    result = Receiver(cfg).run(src)
    assert not result.snapshots
    assert abs(result.status.carrier_hz) < 5.0
    assert any("no slot switching" in p for p in result.status.problems)


def test_rn16s_are_decoded_on_request_only(physics) -> None:
    """They carry nothing TCE uses: by default not even demodulated; on request every one is counted."""
    plain, sent = _run(physics)
    counted, _ = _run(physics, decode_rn16=True)
    assert plain.status.rn16 == 0 and counted.status.rn16 >= sent
    assert counted.status.used_replies == plain.status.used_replies == sent


def test_reader_hopping_mid_capture_is_followed(physics) -> None:
    """The reader hops 600 kHz (ETSI channel spacing) half way: the carrier followed from block to block is
    given up and found again on the new channel, and the replies there are decoded as before."""
    cfg = SignalChainConfig()
    chain = SignalChainTce(physics, make_scene("outdoor"), cfg)
    rng = np.random.default_rng(4)
    duration_s = 0.1
    tags = (TagSpec(DEFAULT_EPC, TAG_POS, 0.02),)
    tl = board_timeline(cfg.plan, cfg.clock_ppm, cfg.board_start_s, duration_s + 1e-4, 0.0)
    sched = inventory(cfg.reader, tags, duration_s, rng, start_s=0.2e-3)
    amps = tuple(chain.levels.illumination(np.array([TAG_POS]), chain.scene))
    clean = render(physics, chain.scene, tl, cfg.reader, sched, tags, cfg.signal, n_samples=int(duration_s * 4e6),
                   tag_amplitudes=amps, reference_tag=chain.reference_tag)
    half = clean.samples.size // 2
    radio = [cfg.impairments.with_(noise_dbc=cfg.noise_dbc(), channel_offset_hz=off) for off in (0.0, 6.0e5)]
    parts = [apply_impairments(clean.samples[a:b], imp, rng, sample_rate_hz=4e6, carrier_power=clean.carrier_power)
             for (a, b), imp in zip(((0, half), (half, clean.samples.size)), radio, strict=True)]
    rx = Receiver(replace(chain.receiver_config, epcs=(DEFAULT_EPC,), packets=4, block_s=0.01))
    result = rx.process(np.concatenate(parts))
    assert result.status.carrier_hz == pytest.approx(6.0e5 + 3.7e3, abs=5.0)
    sent = sum(1 for r in sched.replies if r.kind == "EPC" and r.tag == 0)
    # The replies of the block that straddles the hop (10 ms: up to three) may be lost; every other one is used.
    assert result.status.used_replies >= sent - 3

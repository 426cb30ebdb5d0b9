"""The receiver end to end on the signal-level emulator, and every fault the issue lists, injected."""

from dataclasses import replace

import numpy as np
import pytest
from scipy import signal as sps

from polo.array import load_array
from polo.health import HealthMonitor
from polo.sdr.emulator.measure import ChannelLevelTce, MeasurementConfig
from polo.sdr.emulator.physics import ArrayPhysics
from polo.sdr.emulator.radio import EmulatedSource, N210Ddc, StreamFaults, apply_impairments
from polo.sdr.emulator.reader import TagSpec, inventory
from polo.sdr.emulator.scene import make_scene
from polo.sdr.emulator.signal import render
from polo.sdr.emulator.signal_chain import DEFAULT_EPC, SignalChainConfig, SignalChainTce, board_timeline
from polo.sdr.emulator.timeline import SwitchTimeline
from polo.sdr.receiver import Receiver, ReceiverConfig, ReceiverResult
from polo.sdr.snapshot import ChannelSnapshot

TAG_POS = (0.5, 1.4, 0.0)
OTHER_EPC = "E2000000000000000000BEEF"
# The reader's carrier offset from the USRP's LO (the two are not locked), as the emulated radio sets it.
CFO_HZ = SignalChainConfig().impairments.cfo_hz


@pytest.fixture(scope="module")
def physics() -> ArrayPhysics:
    return ArrayPhysics.build(load_array(), seed=0)


def _run(physics, *, duration_s=0.05, tags=None, faults=StreamFaults(), corrupt=(), reader_until=None,
         no_switching=False, channel_offset_hz=0.0, epc=DEFAULT_EPC, block_s=0.25,
         seed=3, q=0, decode_rn16=False, learn=False, health=None) -> tuple[ReceiverResult, int]:
    """The receiver on an emulated capture of the outdoor scene; ``channel_offset_hz``: the reader's channel from
    the USRP's centre frequency, through the N210 DDC's response there (what lies outside the captured band is
    attenuated by it and folds in); ``learn``: the reply format learnt from the reader's Queries (as a live
    session does); ``health``: a list the live session's health lines go to. The result and the EPC replies the
    first tag sent."""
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
    samples = clean.samples
    if channel_offset_hz:
        taps = N210Ddc.for_rate(4e6).channel_taps(channel_offset_hz)
        samples = sps.oaconvolve(samples, taps, mode="full")[taps.size // 2 :][: samples.size]
    x = apply_impairments(samples, cfg.impairments, rng, sample_rate_hz=4e6, carrier_power=clean.carrier_power)
    src = EmulatedSource(x, sample_rate_hz=4e6, center_freq_hz=922e6, faults=faults)
    rx_cfg = replace(chain.receiver_config, epcs=(epc,) if epc else (), packets=4, block_s=block_s,
                     decode_rn16=decode_rn16)
    rx = _with_health(replace(rx_cfg, reply=None, frontend=None) if learn else rx_cfg, health)
    sent = sum(1 for r in sched.replies if r.kind == "EPC" and r.tag == 0)
    return rx.run(src), sent


def _with_health(config: ReceiverConfig, lines: list[str] | None) -> Receiver:
    """A receiver whose block reports drive a live session's health monitor, writing into ``lines``."""
    if lines is None:
        return Receiver(config)
    monitor = HealthMonitor(lines.append)
    rx = Receiver(config)
    rx.observer = lambda report: monitor.block(report, rx.status, config.sample_rate_hz)
    return rx


def _assert_the_physics(physics, snapshots: list[ChannelSnapshot]) -> None:
    """Each snapshot is the emulator's noiseless eq. 7 channel of the tag (read by the test only), up to the
    receiver's units and carrier phase, within 8 times the noise the emulator's link budget gives 4 packets
    (the signal chain adds its own: quantisation, phase noise) and 5 %. Not the receiver's own noise figure:
    slots misaligned inflate it with the error."""
    scene = make_scene("outdoor")
    truth = ChannelLevelTce(physics, scene, MeasurementConfig(noise=False, drift=False))
    want = truth.snapshot(np.array(TAG_POS), 1, np.random.default_rng(0)).h
    budget = ChannelLevelTce(physics, scene, MeasurementConfig(drift=False))
    noise_std = budget.snapshot(np.array(TAG_POS), 4, np.random.default_rng(0)).noise_std
    for snap in snapshots:
        assert snap.valid and snap.packets == 4
        scale = np.vdot(want, snap.h) / np.vdot(want, want)  # receiver units and carrier reference phase
        err = np.abs(snap.h / scale - want)
        assert np.all(err < 8 * noise_std + 0.05 * np.abs(want))


def test_clean_capture_gives_snapshots_matching_the_physics(physics) -> None:
    result, sent = _run(physics)
    st = result.status
    assert st.problems == []
    assert st.epc_replies == sent and st.crc_failures == 0 and st.used_replies == sent
    assert len(result.snapshots) == sent // 4
    _assert_the_physics(physics, list(result.snapshots))


def test_overflow_marks_realigns_and_the_channels_after_it_are_the_physics(physics) -> None:
    """3100 samples dropped: 15.5 slots, so the slot grid before the gap is half a slot off after it. The block
    is cut at the gap and the grid searched afresh: the snapshots after it are the tag's channel again."""
    drop_at, drop = 40_000, 3100
    result, sent = _run(physics, duration_s=0.08, faults=StreamFaults(overflow_at=(drop_at,), drop=drop))
    st = result.status
    assert st.overflows == 1 and st.blocks == 2
    assert any("overflow" in p for p in st.problems)
    # At most the replies cut by the gap are lost.
    assert st.used_replies >= sent - 2
    after = [s for s in result.snapshots if s.time_s * 4e6 > drop_at + drop]
    assert len(after) >= 3
    _assert_the_physics(physics, after)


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


@pytest.mark.parametrize("learn", [False, True])
def test_a_reader_outside_the_captured_band_is_reported(physics, learn: bool) -> None:
    """The USRP tuned 3 MHz off the reader (band +-2 MHz): the DDC leaves its carrier 40 dB down, folded to -1 MHz,
    under the detection threshold; in the live session's 50 ms blocks. The one line says there is no carrier
    (or, learning the link, no Query) in the band; the radio's own DC offset is not taken for the reader's
    carrier, nor a dip of its noise for the reader's commands (a board that does not switch)."""
    lines: list[str] = []
    result, _ = _run(physics, channel_offset_hz=3.0e6, duration_s=0.2, block_s=0.05, learn=learn, health=lines)
    st = result.status
    assert not result.snapshots and st.epc_replies == 0 and st.carrier_hz is None and st.blocks >= 4
    if learn:
        assert st.no_query_blocks == st.blocks
        assert st.problems == ["no Query with a good CRC-5 decoded from the reader: check it inventories (its RF "
                               "mode and session) and that its carrier is inside the captured band"]
    else:
        assert st.no_carrier_blocks == st.blocks
        assert st.problems == ["no reader carrier in the captured band: check the reader is on and the centre "
                               "frequency"]
        # While it streams, too: the first block's health line.
        assert lines == ["no reader carrier in the captured band: check the reader is on and --freq"]


def test_no_reader_for_the_health_window_is_one_health_line() -> None:
    """The radio's own noise and DC offset only (the reader off, or far outside the band) into a receiver that
    learns the link, as the live session does: once the health window has seen no Query, one line says so,
    and not that the tag is missing."""
    fs = 4e6
    impairments = SignalChainConfig().impairments
    quiet = apply_impairments(np.zeros(int(1.8 * fs), dtype=np.complex64), impairments.with_(noise_dbc=-70.0),
                              np.random.default_rng(0), sample_rate_hz=fs, carrier_power=1.0)
    lines: list[str] = []
    rx = _with_health(ReceiverConfig(sample_rate_hz=fs, reply=None, epcs=(DEFAULT_EPC,), block_s=0.05), lines)
    result = rx.run(EmulatedSource(quiet, sample_rate_hz=fs, center_freq_hz=922e6))
    assert not result.snapshots and result.status.no_query_blocks == result.status.blocks
    assert lines == ["no Query decoded from the reader for 2 s: check it inventories and that its carrier is "
                     "inside the captured band (--freq)"]


def test_no_switching_is_reported(physics) -> None:
    result, _ = _run(physics, no_switching=True)
    assert not result.snapshots
    assert any("no slot switching" in p for p in result.status.problems)


def test_reader_on_another_channel_is_followed(physics) -> None:
    result, sent = _run(physics, channel_offset_hz=1.0e6)
    assert result.status.carrier_hz == pytest.approx(1.0e6 + CFO_HZ, abs=5.0)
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
    assert result.status.carrier_hz == pytest.approx(6.0e5 + CFO_HZ, abs=5.0)
    sent = sum(1 for r in sched.replies if r.kind == "EPC" and r.tag == 0)
    # The replies of the block that straddles the hop (10 ms: up to three) may be lost; every other one is used.
    assert result.status.used_replies >= sent - 3

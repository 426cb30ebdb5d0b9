"""Signal-level emulator: reader inventory timing, collisions, levels from the budget, USRP impairments, chunks."""

import numpy as np
import pytest

from polo.array import load_array
from polo.sdr.emulator.measure import MeasurementConfig
from polo.sdr.emulator.physics import ArrayPhysics
from polo.sdr.emulator.radio import EmulatedSource, StreamFaults, UsrpImpairments, apply_impairments
from polo.sdr.emulator.reader import ReaderConfig, TagSpec, inventory
from polo.sdr.emulator.scene import make_scene
from polo.sdr.emulator.signal import SignalConfig, frame_timeline, render
from polo.sdr.emulator.signal_chain import SignalChainTce
from polo.sdr.gen2.crc import crc16_ok
from polo.sdr.gen2.pie import PieTiming, pie_segments
from polo.sdr.gen2.timing import t1_limits_s, t2_limits_s
from polo.sdr.sources import SampleSource

EPC = "E2000000000000000000000A"


def _cmd_end(cmd, cfg: ReaderConfig) -> float:
    t = cfg.timing
    timing = t if cmd.query else PieTiming(tari_s=t.tari_s, rtcal_s=t.rtcal_s, trcal_s=None)
    return cmd.start_s + float(pie_segments(cmd.bits, timing)[0].sum())


def test_inventory_follows_gen2_timing() -> None:
    cfg = ReaderConfig()
    sched = inventory(cfg, (TagSpec(EPC, (0, 2, 0)),), 0.05, np.random.default_rng(0))
    lo, hi = t1_limits_s(cfg.timing.rtcal_s, cfg.blf_hz)
    t2_lo, t2_hi = t2_limits_s(cfg.blf_hz)
    fmt = cfg.reply_format
    for reply in sched.replies:
        before = [c for c in sched.commands if c.start_s < reply.start_s][-1]
        assert lo <= reply.start_s - _cmd_end(before, cfg) <= hi
        after = [c for c in sched.commands if c.start_s > reply.start_s]
        if after:
            gap = after[0].start_s - (reply.start_s + fmt.reply_s(reply.bits.size))
            assert t2_lo <= gap <= t2_hi or reply.kind == "EPC"
        if reply.kind == "EPC":
            assert crc16_ok(reply.bits)
    assert sched.epc_replies(0) >= 8


def test_several_tags_collide_and_are_read() -> None:
    cfg = ReaderConfig(q=1)
    tags = tuple(TagSpec(f"E20000000000000000000{k:03X}", (k * 0.3, 2, 0)) for k in range(3))
    sched = inventory(cfg, tags, 0.3, np.random.default_rng(1))
    rn16_times = [r.start_s for r in sched.replies if r.kind == "RN16"]
    collisions = len(rn16_times) - len(set(rn16_times))
    assert collisions > 0
    assert all(sched.epc_replies(k) > 0 for k in range(3))


def test_levels_follow_the_link_budget() -> None:
    physics = ArrayPhysics.build(load_array(), seed=0)
    scene = make_scene("outdoor").without_drift()
    cfg = ReaderConfig()
    tag = TagSpec(EPC, (0.0, 1.0, 0.0))
    tl = frame_timeline(11, 0.01, marker=True)
    sched = inventory(cfg, (tag,), 0.01, np.random.default_rng(2))
    chain = SignalChainTce(physics, scene)
    amp = tuple(chain.levels.illumination(np.array([tag.position_m]), scene))
    cap = render(physics, scene, tl, cfg, sched, (tag,), SignalConfig(), n_samples=40_000, tag_amplitudes=amp,
                 reference_tag=chain.reference_tag)
    budget = MeasurementConfig()
    assert 10 * np.log10(cap.carrier_power / cap.reference_tag_power) == pytest.approx(
        budget.cw_at_receiver_dbm - budget.reference_tag_dbm, abs=0.01)
    # The tag at the reference point modulates +-|tag| around the carrier.
    notag = render(physics, scene, tl, cfg, sched, (), SignalConfig(), n_samples=40_000, tag_amplitudes=(),
                   reference_tag=chain.reference_tag)
    mod = np.abs(cap.samples - notag.samples)
    assert np.median(mod[mod > 0]) == pytest.approx(np.sqrt(cap.reference_tag_power), rel=0.2)


def test_impairments_quantise_and_set_noise() -> None:
    rng = np.random.default_rng(3)
    clean = np.full(1 << 16, 0.5 + 0j)
    imp = UsrpImpairments(cfo_hz=0.0, linewidth_hz=0.0, dc_dbc=-300.0, iq_gain_db=0.0, iq_phase_deg=0.0,
                          noise_dbc=-40.0, full_scale_dbc=10.0)
    y = apply_impairments(clean, imp, rng, sample_rate_hz=4e6)
    assert y.dtype == np.complex64
    levels = np.unique(np.round(y.real * 32768))
    assert np.allclose(levels, np.round(levels))  # sc16 grid
    assert 20 * np.log10(np.mean(np.abs(y))) == pytest.approx(-10.0, abs=0.1)
    noise = np.std(y - y.mean()) / np.mean(np.abs(y))
    assert 20 * np.log10(noise) == pytest.approx(-40.0, abs=0.5)


def test_emulated_source_chunks_and_faults() -> None:
    x = np.arange(10_000).astype(np.complex64)
    src = EmulatedSource(x, sample_rate_hz=4e6, center_freq_hz=922e6, chunk_samples=1000,
                         faults=StreamFaults(overflow_at=(2500,), drop=300, late_start=100, timeouts_at_chunk=(1,)))
    assert isinstance(src, SampleSource)
    chunks = []
    while True:
        c = src.read(4096)
        if c.end_of_stream:
            break
        chunks.append(c)
    assert chunks[0].start_sample == 100 and chunks[0].samples.size == 1000
    assert chunks[1].timeout and chunks[1].samples.size == 0
    over = [c for c in chunks if c.overflow_before]
    assert len(over) == 1 and over[0].start_sample == 2800 and over[0].dropped == 300
    for c in chunks:
        assert np.array_equal(c.samples.real, np.arange(c.start_sample, c.end_sample))
    assert sum(c.samples.size for c in chunks) == 10_000 - 100 - 300

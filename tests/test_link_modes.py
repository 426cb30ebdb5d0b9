"""Every reader RF mode of the table at the N210's even-decimation rates, through the signal chain: the replies
decode, the link is read off the reader's Queries, the TCE noise stays within twice Miller-4 250 kHz's; the
front end's half-band stages and output-rate references against their numpy references; bad link options
refused in one line.

A fuller sweep (FM0 and Miller 2/4/8 x BLF 40-640 kHz x Tari x TRext x DR x all 15 rates) is one command per
point: ``polo eval tce --mode ID --sample-rate-hz FS`` or ``polo eval tce --miller M --blf-hz B ...``.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from polo.array import load_array
from polo.calibration.procedure import far_position_m
from polo.cli.main import main
from polo.cli.rx_eval import phase_noise_rad
from polo.errors import PoloError
from polo.sdr.decimation import cascade_taps, halfband_stages
from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
from polo.sdr.emulator.reader import ReaderConfig, TagSpec, inventory
from polo.sdr.emulator.scene import make_scene
from polo.sdr.emulator.signal import SignalConfig
from polo.sdr.emulator.signal_chain import SignalChainConfig, SignalChainTce
from polo.sdr.frontend import CarrierEstimate, FrontEnd, FrontEndConfig, check_rate_carries
from polo.sdr.gen2.rf_modes import RfMode, reader_modes
from polo.sdr.gen2.tag_encoding import reply_waveforms
from polo.sdr.gen2.timing import t1_nominal_s
from polo.sdr.tce import SlotFits, TceAccumulator

# The N210's rates are 100 MHz / even decimation: 25 (4), 12.5 (8), 6.25 (16), 3.57 (28) and 3.125 MS/s (32)
# span them; 4 MS/s (100 MHz / 25) is POLO's default.
RATES_HZ = (100e6 / 4, 100e6 / 8, 100e6 / 16, 4e6, 100e6 / 28, 100e6 / 32)
# At 2 m the per-sample SNR is 6 dB under the link budget's reference (1 m): noise-limited for every mode.
DISTANCE_M = 2.0
REFERENCE = ReaderConfig()  # Miller-4, BLF 250 kHz, Tari 12.5 us


@pytest.fixture(scope="module")
def physics() -> ArrayPhysics:
    return ArrayPhysics.build(load_array(), seed=UNIT_SEED)


def reader_of(mode: RfMode, trext: bool = False) -> ReaderConfig:
    return replace(REFERENCE, m=mode.m, blf_hz=mode.blf_hz, tari_s=mode.tari_s, rtcal_tari=1.0 + mode.pie,
                   dr=mode.dr, trext=trext)


def chain_for(physics: ArrayPhysics, reader: ReaderConfig, fs: float, learn: bool = False) -> SignalChainTce:
    config = SignalChainConfig(reader=reader, signal=SignalConfig(sample_rate_hz=fs), learn_link=learn)
    return SignalChainTce(physics, make_scene("outdoor", seed=1), config)


def position() -> np.ndarray:
    return far_position_m(np.deg2rad([10.0]), DISTANCE_M)[0]


@pytest.mark.parametrize("fs", RATES_HZ, ids=lambda f: f"{f / 1e6:.3g}MSps")
@pytest.mark.parametrize("mode", [pytest.param(m, id=m.name) for m in reader_modes()])
def test_every_mode_decodes_at_every_rate(physics: ArrayPhysics, mode: RfMode, fs: float) -> None:
    """Decode success against the replies the emulated tag sent (ground truth the receiver never sees); a rate
    that cannot carry the mode's BLF is refused up front in one line instead."""
    reader = reader_of(mode)
    if fs < 2 * 2.75 * mode.blf_hz:
        with pytest.raises(PoloError, match="cannot carry BLF"):
            chain_for(physics, reader, fs)
        return
    chain = chain_for(physics, reader, fs)
    snap = chain.snapshot(position(), 8, np.random.default_rng(3))
    st = chain.last_result.status if chain.last_result else None
    assert st is not None and chain.last_sent >= 8
    assert (st.epc_replies - st.crc_failures) / chain.last_sent >= 0.99, st.problems
    assert snap.valid, snap.flags


@pytest.mark.parametrize("fs", [100e6 / 32, 100e6 / 30, 100e6 / 28, 4e6],
                         ids=("3.125MSps", "3.33MSps", "3.57MSps", "4MSps"))
def test_fm0_40khz_decodes_every_reply_at_the_slow_rates(physics: ArrayPhysics, fs: float) -> None:
    """FM0 at BLF 40 kHz (DR 8, Tari 25 us: the slowest link Gen2 allows) at the N210's slowest rates: every
    EPC reply the emulated tag sent is decoded and every snapshot is valid. Its preambles hold only 0.37-0.68 of
    the reply's high chip energy after the decoder's 4-symbol high-pass, which the preamble search's gate must
    admit (it asked 0.6 and lost a reply at 3.57 and 4 MS/s)."""
    reader = replace(REFERENCE, m=1, blf_hz=40e3, dr=8.0, tari_s=25e-6)
    chain = chain_for(physics, reader, fs)
    rng = np.random.default_rng(3)
    sent = decoded = 0
    for _ in range(6):
        snap = chain.snapshot(position(), 8, rng)
        st = chain.last_result.status if chain.last_result else None
        assert st is not None
        sent += chain.last_sent
        decoded += st.epc_replies - st.crc_failures
        assert snap.valid, snap.flags
    assert decoded == sent


@pytest.mark.parametrize("fs", (4e6, 25e6), ids=("4MSps", "25MSps"))
@pytest.mark.parametrize("trext", (False, True), ids=("no-pilot", "pilot"))
@pytest.mark.parametrize("mode", reader_modes()[1:], ids=lambda m: m.name)
def test_the_link_is_read_off_the_queries(physics: ArrayPhysics, mode: RfMode, trext: bool, fs: float) -> None:
    """Not told the reader's settings, the receiver reads M, TRext and BLF off the Queries and decodes."""
    chain = chain_for(physics, reader_of(mode, trext), fs, learn=True)
    chain.snapshot(position(), 4, np.random.default_rng(4))
    st = chain.last_result.status if chain.last_result else None
    assert st is not None and st.reply_format is not None
    assert st.reply_format["m"] == mode.m and st.reply_format["trext"] == trext
    assert float(str(st.reply_format["blf_hz"])) == pytest.approx(mode.blf_hz, rel=0.05)
    assert (st.epc_replies - st.crc_failures) / chain.last_sent >= 0.99


def _phase_noise(physics: ArrayPhysics, reader: ReaderConfig) -> float:
    """Phase noise over 8 snapshots at 4 MS/s, each of as many packets as give the reference's reply air time
    (8 packets of Miller-4 250 kHz): the per-element noise falls with the slots a reply covers."""
    chain = chain_for(physics, reader, 4e6)
    packets = math.ceil(8 * REFERENCE.reply_format.reply_s(128) / reader.reply_format.reply_s(128))
    rng = np.random.default_rng(5)
    h = []
    for _ in range(8):
        snap = chain.snapshot(position(), packets, rng)
        assert snap.valid, snap.flags
        h.append(snap.h)
    return phase_noise_rad(np.stack(h))


@pytest.fixture(scope="module")
def reference_noise_rad(physics: ArrayPhysics) -> float:
    return _phase_noise(physics, REFERENCE)


@pytest.mark.parametrize("mode", reader_modes(), ids=lambda m: m.name)
def test_tce_noise_per_mode_within_twice_miller4(physics: ArrayPhysics, reference_noise_rad: float,
                                                 mode: RfMode) -> None:
    assert _phase_noise(physics, reader_of(mode)) <= 2.0 * reference_noise_rad


def test_the_readers_rounds_drift_over_the_board_frame_as_gen2_makes_them() -> None:
    """FM0 640 kHz, one tag at Q = 0: no jitter is added to the reader's rounds, yet they are not periodic, for
    Gen2's own reasons: an ACK lasts (RTcal - 2 Tari) longer per 1 of the RN16 it echoes (PIE), and the tag
    answers T1 = MAX(RTcal, 10 Tpri) after it on its own BLF. Over one snapshot's rounds (85) the EPC replies'
    starts modulo the board's 13-slot frame then leave no gap a reply (4 slots) could not close."""
    mode = reader_modes()[0]
    reader = reader_of(mode)
    tag = TagSpec("E2000000000000000000000A", (0.0, 2.0, 0.0), blf_error=0.02)
    schedule = inventory(reader, (tag,), 0.09, np.random.default_rng(7), start_s=0.2e-3)
    timing = reader.timing
    acks = [c for c in schedule.commands if c.bits.size == 18]
    epcs = [r for r in schedule.replies if r.kind == "EPC"]
    assert len(acks) == len(epcs) >= 85
    ones = np.array([int(c.bits[2:].sum()) for c in acks])
    length = np.array([c.duration_s for c in acks])
    np.testing.assert_allclose(length - length[0], (timing.rtcal_s - 2 * reader.tari_s) * (ones - ones[0]), atol=1e-12)
    assert np.ptp(ones) >= 6
    t1 = np.array([r.start_s - (c.start_s + c.duration_s) for c, r in zip(acks, epcs, strict=True)])
    np.testing.assert_allclose(t1, t1_nominal_s(timing.rtcal_s, mode.blf_hz * 1.02), atol=1e-12)
    frame_s = 13 * 50e-6 * (1 + SignalChainConfig().clock_ppm * 1e-6)
    phase = np.sort(np.mod([r.start_s for r in epcs[:85]], frame_s)) / frame_s
    gaps = np.diff(np.concatenate([phase, phase[:1] + 1.0]))
    assert gaps.max() < 3 / 13


def _short_packets(h_true: np.ndarray, starts: np.ndarray, length: int, rng: np.random.Generator,
                   noise: float) -> list[SlotFits]:
    """Replies covering ``length`` consecutive slots of the frame 0, 1..N, marker from each start: the tag's
    b per slot is h_hat(t_s) = common + h_s (h_0 = 0), plus complex noise of std ``noise``."""
    n = h_true.size
    frame = np.arange(n + 2)
    full = np.concatenate([[0.0], h_true, [h_true.sum()]]) + (3.0 - 1.0j)
    fits = []
    for start in starts:
        state = frame[np.mod(start + np.arange(length), n + 2)]
        b = full[state] + noise * (rng.standard_normal(length) + 1j * rng.standard_normal(length)) / np.sqrt(2)
        fits.append(SlotFits(state=state, b=b, var=np.full(length, noise**2), time_s=0.0))
    return fits


def test_replies_shorter_than_the_frame_are_chained_to_t0() -> None:
    """Replies of 4 slots in a frame of 13 (FM0 640 kHz): elements 5-8 are never in a packet with t_0; the
    packets' own differences, solved together, still give every h_i = h_hat(t_i) - h_hat(t_0) (the truth
    the packets were drawn from), within the noise the snapshot reports."""
    rng = np.random.default_rng(6)
    h_true = 0.05 * (rng.standard_normal(11) + 1j * rng.standard_normal(11))
    acc = TceAccumulator(11, "TAG")
    for fits in _short_packets(h_true, rng.integers(0, 13, 400), 4, rng, 1e-3):
        acc.add(fits)
    snap = acc.snapshot()
    assert snap.valid and snap.packets == 400
    z = np.abs(snap.h - h_true) / snap.noise_std
    assert np.all(z < 4.0) and np.all(snap.noise_std < 2e-4)
    # No packet ever saw t_0: nothing ties the states to it.
    blind = TceAccumulator(11, "TAG")
    for fits in _short_packets(h_true, rng.integers(1, 9, 50), 4, rng, 1e-3):
        blind.add(fits)
    assert not blind.snapshot().valid
    # Replies over whole frames: eq. 8 as before, the mean of the packets' differences.
    whole = TceAccumulator(11, "TAG")
    packets = _short_packets(h_true, rng.integers(0, 13, 5), 26, rng, 1e-3)
    for fits in packets:
        whole.add(fits)
    means = [[np.mean(f.b[f.state == s]) for s in range(12)] for f in packets]
    expect = np.mean([np.subtract(m[1:], m[0]) for m in means], axis=0)
    np.testing.assert_allclose(whole.snapshot().h, expect, rtol=0, atol=1e-12)


@pytest.mark.parametrize("fs", (25e6, 100e6 / 6, 12.5e6), ids=("25MSps", "16.7MSps", "12.5MSps"))
def test_halfband_stages_equal_the_cascade_filter(fs: float) -> None:
    """The compiled stages (correction, mixing, half-bands, then the channel filter) against numpy: the corrected,
    mixed input convolved with the cascade's input-rate taps, decimated; block ends included."""
    fe = FrontEnd(FrontEndConfig.for_reply(fs, 250e3))
    assert fe.stages == halfband_stages(fs, fe.config.decimation, fe.config.bandwidth_hz) >= 1
    rng = np.random.default_rng(0)
    n = 60001
    x = (rng.standard_normal(n) + 1j * rng.standard_normal(n)).astype(np.complex64)
    carrier = CarrierEstimate(freq_hz=1.234e6, carrier_to_noise_db=50.0, dc=0.1 + 0.05j, iq_cross=0.01,
                              iq_scale=1.02, rotating=True)
    start = 12345
    y = fe.process(x, start, carrier)
    z = FrontEnd.correct(x, carrier.dc, carrier.iq_cross, carrier.iq_scale).astype(np.complex128)
    z *= np.exp(-2j * np.pi * carrier.freq_hz / fs * (start + np.arange(n)))
    taps = fe.taps.astype(np.float64)
    ref = np.convolve(z, taps)[(taps.size - 1) // 2 :][:n][:: fe.config.decimation]
    assert y.shape == ref.shape
    assert np.max(np.abs(y - ref)) < 1e-5 * np.max(np.abs(ref))
    assert np.allclose(taps, cascade_taps(fe.stages, fe._final.astype(np.float64)), atol=1e-7)


@pytest.mark.parametrize(("fs", "blf"), [(4e6, 250e3), (25e6, 250e3), (4e6, 40e3), (100e6 / 28, 640e3),
                                         (12.5e6, 160e3)])
def test_references_at_the_output_rate_equal_the_filtered_waveforms(fs: float, blf: float) -> None:
    """filter_waveforms (from the waveforms' steps, at the output rate) against the channel filter run on the
    input-rate waveforms."""
    fe = FrontEnd(FrontEndConfig.for_reply(fs, blf))
    rng = np.random.default_rng(1)
    bits = [rng.integers(0, 2, 128) for _ in range(7)]
    waves = reply_waveforms(bits, blf_hz=[blf] * 7, m=4, trext=False, sample_rate_hz=fs,
                            time_offset_s=list(rng.uniform(0, 1 / fs, 7)))
    waves = [w[: w.size - 3 * k] for k, w in enumerate(waves)]
    for out, w in zip(fe.filter_waveforms(waves), waves, strict=True):
        ref = fe.channel_filter(w.astype(np.complex64)).real
        assert out.shape == ref.shape
        assert np.max(np.abs(out - ref)) < 2e-6


def test_the_output_rate_keeps_the_filter_short() -> None:
    """BLF 40 kHz at 4 MS/s no longer decimates to 333 kS/s (a filter as long as a slot); at least 4 samples a
    chip everywhere."""
    for fs in RATES_HZ:
        for blf in (40e3, 160e3, 250e3, 320e3, 640e3):
            if fs < 2 * 2.75 * blf:
                with pytest.raises(PoloError, match="cannot carry"):
                    check_rate_carries(fs, blf)
                continue
            cfg = FrontEndConfig.for_reply(fs, blf)
            out = cfg.output_rate_hz
            assert out >= min(fs, 2e6) and (out >= 8 * blf or cfg.decimation == 1)
            # 33 taps at 3.125 MS/s are the longest: 10.6 us, a fifth of a slot.
            assert FrontEnd(cfg).taps.size / fs <= 10.6e-6


@pytest.mark.parametrize(("argv", "words"), [
    (["--blf-hz", "640e3", "--miller", "1", "--tari-us", "12.5"], ("TRcal", "--tari-us")),
    (["--mode", "0", "--sample-rate-hz", "3.125e6"], ("cannot carry BLF 640 kHz",)),
    (["--mode", "9"], ("unknown reader RF mode 9",)),
    (["--dr", "5"], ("divide ratio",)),
    (["--tari-us", "30"], ("6.25-25 us",)),
    (["--blf-hz", "700e3"], ("40e3-640e3",)),
    (["--miller", "3"], ("--miller",)),
])
def test_bad_link_options_are_refused_in_one_line(argv: list[str], words: tuple[str, ...],
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    for command in (["bench", "rx", "--seconds", "0.01"], ["eval", "tce", "--repeats", "1"]):
        try:
            code = main([*command, *argv])
        except SystemExit as exc:
            code = int(exc.code) if isinstance(exc.code, int) else 2
        err = capsys.readouterr().err.strip().splitlines()
        # One error line, the last (argparse puts its usage above the refusals it makes itself).
        errors = [line for line in err if "error:" in line]
        assert code == 2 and errors == err[-1:], err
        assert all(w in err[-1] for w in words), err[-1]

"""Front end: carrier search (channel selection + CFO), DC and IQ-imbalance removal, filter alignment."""

import numpy as np
import pytest

from polo.sdr.emulator.radio import UsrpImpairments, apply_impairments
from polo.sdr.frontend import FrontEnd, FrontEndConfig, NoCarrierError

FS = 4e6


def _carrier_with_tone(n: int, tone_hz: float) -> np.ndarray:
    """A constant carrier plus a weak tone (stand-in for a tag) at ``tone_hz`` from the carrier."""
    t = np.arange(n) / FS
    return 1.0 + 1e-3 * np.exp(2j * np.pi * tone_hz * t)


@pytest.mark.parametrize("offset_hz", [3.7e3, -8.2e3, 1.0e6 + 2.5e3, -1.5e6])
def test_carrier_frequency_found_anywhere_in_band(offset_hz: float) -> None:
    rng = np.random.default_rng(1)
    clean = _carrier_with_tone(1 << 18, 250e3)
    imp = UsrpImpairments(cfo_hz=offset_hz, noise_dbc=-60.0)
    x = apply_impairments(clean, imp, rng, sample_rate_hz=FS)
    fe = FrontEnd(FrontEndConfig(sample_rate_hz=FS))
    est = fe.estimate_carrier(x)
    assert est.freq_hz == pytest.approx(offset_hz, abs=2.0)
    y = fe.process(x, 0, est)
    # After mixing the carrier is a constant: its phase barely moves over the block.
    block = y[1000 : 1000 + 250 * 1000].reshape(-1, 1000).mean(axis=1)
    assert np.std(np.unwrap(np.angle(block))) < 0.05


def test_dc_and_iq_imbalance_removed() -> None:
    """The carrier's IQ image (at -2 CFO) and the DC offset would be stronger than a tag: both go."""
    rng = np.random.default_rng(2)
    clean = np.ones(1 << 19, dtype=complex)
    imp = UsrpImpairments(cfo_hz=5e3, linewidth_hz=0.0, noise_dbc=-90.0, dc_dbc=-30.0, iq_gain_db=0.5,
                          iq_phase_deg=2.0, quantise=False)
    x = apply_impairments(clean, imp, rng, sample_rate_hz=FS)
    fe = FrontEnd(FrontEndConfig(sample_rate_hz=FS, bandwidth_hz=1e6))
    y = fe.process(x, 0, fe.estimate_carrier(x))
    residual = y[100:-100] - y[100:-100].mean()
    # Uncorrected, image + DC leave about -25 dBc of ripple; corrected, the floor is the noise.
    assert 20 * np.log10(np.std(residual) / abs(y.mean())) < -60


def test_no_carrier_is_a_clear_error() -> None:
    rng = np.random.default_rng(3)
    noise = (rng.standard_normal(1 << 17) + 1j * rng.standard_normal(1 << 17)).astype(np.complex64)
    with pytest.raises(NoCarrierError, match="centre frequency"):
        FrontEnd().estimate_carrier(noise)


def test_filter_and_decimation_keep_time_alignment() -> None:
    cfg = FrontEndConfig.for_reply(FS, 250e3)
    assert cfg.decimation == 2
    fe = FrontEnd(cfg)
    step = np.zeros(4000)
    step[2001:] = 1.0
    y = fe.channel_filter(step.astype(np.complex64)).real
    # Output sample j is input sample 2 j: the step's half-way point stays at input 2000.5.
    assert np.interp(0.5, y, np.arange(y.size)) * 2 == pytest.approx(2000.5, abs=1.0)
    w = fe.filter_waveform(step)
    assert np.allclose(w, y, atol=1e-6)


@pytest.mark.parametrize("hop_hz", [6.0e5, 2.5e5, -1.0e6])
def test_carrier_tracking_lets_go_of_a_hopped_carrier(hop_hz: float) -> None:
    """Followed into the next block while it stays; after a hop (a steady tone elsewhere is coherent too) or with
    the reader off, tracking gives up so the caller searches the band again."""
    rng = np.random.default_rng(4)
    fe = FrontEnd(FrontEndConfig(sample_rate_hz=FS))
    imp = UsrpImpairments(cfo_hz=3.7e3, noise_dbc=-60.0)
    first = fe.estimate_carrier(apply_impairments(_carrier_with_tone(1 << 18, 250e3), imp, rng, sample_rate_hz=FS))
    same = apply_impairments(_carrier_with_tone(1 << 18, 250e3), imp, rng, sample_rate_hz=FS)
    followed = fe.track_carrier(same, first)
    assert followed is not None and followed.freq_hz == pytest.approx(3.7e3, abs=2.0)
    hopped = apply_impairments(_carrier_with_tone(1 << 18, 250e3), imp.with_(channel_offset_hz=hop_hz), rng,
                               sample_rate_hz=FS)
    assert fe.track_carrier(hopped, first) is None
    silent = (1e-3 * (rng.standard_normal(1 << 18) + 1j * rng.standard_normal(1 << 18))).astype(np.complex64)
    assert fe.track_carrier(silent, first) is None


@pytest.mark.parametrize("cnr_db", [25.0, 40.0, 55.0])
def test_the_carrier_to_noise_ratio_is_the_one_injected(cnr_db: float) -> None:
    """``carrier_to_noise_db`` is the carrier's power over the noise's per sample: a unit carrier in complex white
    noise of variance 10^(-cnr/10), the ratio read back within 1 dB (the floor is a low quantile of the bins)."""
    rng = np.random.default_rng(5)
    n = 1 << 18
    noise = np.sqrt(10 ** (-cnr_db / 10) / 2) * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    x = (np.exp(2j * np.pi * 3.7e3 / FS * np.arange(n)) + noise).astype(np.complex64)
    est = FrontEnd(FrontEndConfig(sample_rate_hz=FS)).estimate_carrier(x)
    assert est.carrier_to_noise_db == pytest.approx(cnr_db, abs=1.0)

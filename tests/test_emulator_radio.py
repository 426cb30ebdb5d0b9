"""The emulated USRP's impairments: the compiled pass against the numpy reference it replaced."""

from __future__ import annotations

import numpy as np
import pytest

from polo.sdr.emulator.radio import ImpairedReceiver, UsrpImpairments

FS_HZ = 4e6


def reference_apply(imp: UsrpImpairments, rng: np.random.Generator, amp: float, phase: float, start: int,
                    clean: np.ndarray) -> tuple[np.ndarray, float]:
    """The impairments written as whole-array numpy steps (the same random draws, in the same order)."""
    n = clean.size
    k = start + np.arange(n)
    rot = np.exp(1j * 2 * np.pi * (imp.cfo_hz + imp.channel_offset_hz) / FS_HZ * k)
    if imp.linewidth_hz > 0:
        step_std = np.float32(np.sqrt(2 * np.pi * imp.linewidth_hz / FS_HZ))
        walk = phase + np.cumsum(rng.standard_normal(n, dtype=np.float32) * step_std, dtype=np.float64)
        phase = float(walk[-1])
        rot = rot * np.exp(1j * walk)
    y = clean.astype(complex) * rot + amp * 10 ** (imp.dc_dbc / 20) * np.exp(1j * 0.7)
    noise = rng.standard_normal((n, 2), dtype=np.float32) * np.float32(amp * 10 ** (imp.noise_dbc / 20) / np.sqrt(2))
    g, phi = 10 ** (imp.iq_gain_db / 20), np.deg2rad(imp.iq_phase_deg)
    i = y.real + noise[:, 0]
    q = g * np.cos(phi) * y.imag + g * np.sin(phi) * y.real + noise[:, 1]
    if imp.quantise:
        scale = 32767.0 * 10 ** (-imp.full_scale_dbc / 20) / amp
        i, q = (np.clip(np.rint(v * scale), -32768, 32767) / 32768.0 for v in (i, q))
    return (i + 1j * q).astype(np.complex64), phase


def _clean(n: int, seed: int) -> np.ndarray:
    """A carrier with a backscatter-like square modulation and a slow ripple."""
    t = np.arange(n)
    mod = np.where((t // 16) % 2 == 0, 0.02, -0.02)
    return (0.7 + mod * np.exp(1j * 0.3) + 0.01 * np.exp(2j * np.pi * t / 9000.0 + seed)).astype(np.complex64)


@pytest.mark.parametrize("imp", [
    UsrpImpairments(),
    UsrpImpairments(cfo_hz=-9.1e3, channel_offset_hz=1.25e6, linewidth_hz=40.0),
    UsrpImpairments(linewidth_hz=3e3),  # steps past the expansion's limit: exact rotation per sample
    UsrpImpairments(quantise=False),
], ids=["default", "offset-hop", "wide-linewidth", "unquantised"])
def test_compiled_impairments_match_the_numpy_reference_over_consecutive_blocks(imp: UsrpImpairments) -> None:
    amp = 0.7
    radio = ImpairedReceiver(imp, np.random.default_rng(5), sample_rate_hz=FS_HZ, carrier_power=amp**2)
    ref_rng = np.random.default_rng(5)
    ref_phase = float(ref_rng.uniform(0, 2 * np.pi)) if imp.linewidth_hz > 0 else 0.0
    start = 0
    for block, n in enumerate((30011, 4096, 80000)):
        clean = _clean(n, block)
        got = radio.apply(clean)
        want, ref_phase = reference_apply(imp, ref_rng, amp, ref_phase, start, clean)
        start += n
        lsb = 1 / 32768.0
        tolerance = 1.01 * lsb if imp.quantise else 2e-6
        assert np.max(np.abs(got.real - want.real)) <= tolerance
        assert np.max(np.abs(got.imag - want.imag)) <= tolerance
        if imp.quantise:
            # Rounding may differ by one step where a value sits on a half step; almost all samples agree.
            assert np.mean(got == want) > 0.999

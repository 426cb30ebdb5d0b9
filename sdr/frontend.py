"""Receiver front end: DC and IQ-imbalance removal, carrier search (channel selection + CFO), mixing, filter.

The reader and the USRP are not locked, so the reader's carrier lands at ``channel offset + CFO`` (kHz scale
CFO, up to the band edge for another channel). The carrier is by far the strongest component of the capture
(the reader's self-jamming leakage), so its frequency is the peak of a windowed FFT, refined by the phase slope
of the carrier after coarse mixing. Everything after the front end sees the carrier at 0 Hz.

The carrier is 25-60 dB above the tag, so the receiver's own small errors on it matter: the DC offset (mean
over a whole number of carrier cycles, so the rotating carrier does not leak into it) and the IQ imbalance,
whose image of the carrier would otherwise sit at -2 CFO with an amplitude larger than the tag's. The IQ
correction is blind (second-order moments: a carrier rotating over many cycles is circular, so
E[I Q] = 0 and E[I^2] = E[Q^2] once corrected); it is skipped when the carrier is too close to 0 Hz to
rotate over the block (then the imbalance is a fixed linear map of a constant and harmless).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

from polo.errors import PoloError


class NoCarrierError(PoloError):
    """No reader carrier in the captured band."""


@dataclass(frozen=True)
class FrontEndConfig:
    """Front-end settings.

    ``bandwidth_hz``: one-sided passband of the channel filter around the carrier; it must hold the tag's
    reply (FM0/Miller energy lies within about 2 BLF of the carrier). ``decimation``: output rate = input rate /
    decimation, after the filter. ``min_carrier_db``: the carrier-to-noise ratio per sample a reader's carrier
    reaches at least (its leakage into the USRP is about 50 dB over the floor; a DC offset alone, -40 dBc of
    that carrier, stays near 15 dB).
    """

    @property
    def output_rate_hz(self) -> float:
        return self.sample_rate_hz / self.decimation

    @classmethod
    def for_reply(cls, sample_rate_hz: float, blf_hz: float) -> FrontEndConfig:
        """Filter and decimation for a tag's BLF: about 4 samples per chip (1 / 2 BLF) after decimation, and a
        pass band of 2.5 BLF (the subcarrier and its data sidebands; the 3rd harmonic carries 1/9)."""
        decimation = max(1, int(sample_rate_hz // (8 * blf_hz)))
        out = sample_rate_hz / decimation
        return cls(sample_rate_hz=sample_rate_hz, decimation=decimation,
                   bandwidth_hz=min(0.4 * out, max(2.5 * blf_hz, 0.1 * out)))

    sample_rate_hz: float = 4e6
    bandwidth_hz: float = 1.0e6
    decimation: int = 1
    filter_taps: int = 33
    fft_size: int = 1 << 15
    min_carrier_db: float = 30.0
    fine_lag_samples: int = 2048
    fine_max_samples: int = 1 << 19

    def __post_init__(self) -> None:
        if self.decimation < 1:
            raise PoloError(f"decimation={self.decimation} must be at least 1")
        if not 0 < self.bandwidth_hz < self.output_rate_hz / 2:
            raise PoloError(f"bandwidth_hz={self.bandwidth_hz:g} must be inside (0, output rate / 2)")
        if self.filter_taps < 3 or self.filter_taps % 2 == 0:
            raise PoloError("filter_taps must be odd and >= 3")


@dataclass(frozen=True)
class CarrierEstimate:
    """The reader carrier in a block: frequency from the centre, level over the noise, DC offset removed."""

    freq_hz: float
    peak_over_median_db: float
    dc: complex
    iq_cross: float = 0.0
    iq_scale: float = 1.0


def _parabolic_peak(mag2: np.ndarray, k: int) -> float:
    n = mag2.size
    a, b, c = np.log(mag2[(k - 1) % n] + 1e-30), np.log(mag2[k] + 1e-30), np.log(mag2[(k + 1) % n] + 1e-30)
    den = a - 2 * b + c
    return float(0.5 * (a - c) / den) if den < 0 else 0.0


def rotator(n: int, omega: float, start: int = 0) -> np.ndarray:
    """exp(j omega (start + k)) for k < n, complex64: an outer product of short tables (no per-sample exp),
    block phases in float64 from the absolute count so long captures do not drift."""
    block = 4096
    nb = -(-n // block)
    inner = np.exp(1j * omega * np.arange(block)).astype(np.complex64)
    outer = np.exp(1j * np.mod(omega * (start + block * np.arange(nb, dtype=np.float64)), 2 * np.pi))
    return (outer.astype(np.complex64)[:, None] * inner[None, :]).ravel()[:n]


def _iq_moments(z: np.ndarray) -> tuple[float, float]:
    """(cross, scale) with Q' = scale (Q - cross I) uncorrelated with I and of I's power."""
    i = z.real.astype(np.float64)
    q = z.imag.astype(np.float64)
    a = float(i @ i)
    c = float(i @ q)
    b = float(q @ q)
    cross = c / a
    rest = b - c * c / a
    return cross, float(np.sqrt(a / rest)) if rest > 0 else 1.0


class FrontEnd:
    """DC / carrier / CFO estimation and correction, plus the channel filter; one object per capture."""

    def __init__(self, config: FrontEndConfig = FrontEndConfig()) -> None:
        self.config = config
        cutoff = config.bandwidth_hz / (config.sample_rate_hz / 2)
        self.taps = signal.firwin(config.filter_taps, cutoff).astype(np.float32)

    def estimate_carrier(self, samples: np.ndarray) -> CarrierEstimate:
        """Find the reader carrier; raises :class:`NoCarrierError` when the band holds none."""
        cfg = self.config
        x = np.asarray(samples)
        if x.size < 1024:
            raise NoCarrierError(f"only {x.size} samples: too short to find the reader carrier")
        n_fft = min(cfg.fft_size, 1 << int(np.floor(np.log2(x.size))))
        # Several FFTs averaged over the block: robust against a carrier that is off part of the time.
        n_seg = min(8, x.size // n_fft)
        step = x.size // n_seg
        seg = np.stack([x[i * step : i * step + n_fft] for i in range(n_seg)])
        seg = seg * np.hanning(n_fft).astype(np.float32)
        mag2 = np.mean(np.abs(np.fft.fft(seg, axis=1)) ** 2, axis=0)
        k = int(np.argmax(mag2))
        # Peak bin over the noise floor (the lower quintile of bins: the reader's modulation sidebands and the
        # tag fill only part of the band), less the FFT's processing gain: carrier-to-noise per sample.
        floor = max(float(np.percentile(mag2, 20)), 1e-30)
        peak_db = float(10 * np.log10(mag2[k] / floor / n_fft))
        if peak_db < cfg.min_carrier_db:
            raise NoCarrierError(
                f"no reader carrier in the captured band (carrier-to-noise {peak_db:.0f} dB per sample, need "
                f"{cfg.min_carrier_db:.0f}): check the reader is on and the centre frequency"
            )
        bin_hz = cfg.sample_rate_hz / n_fft
        kk = k if k < n_fft // 2 else k - n_fft
        coarse_hz = (kk + _parabolic_peak(mag2, k)) * bin_hz
        cycles = abs(coarse_hz) * x.size / cfg.sample_rate_hz
        if cycles >= 20:
            whole = int(round(np.floor(cycles) / abs(coarse_hz) * cfg.sample_rate_hz))
            dc = complex(np.mean(x[:whole]))
            cross, scale = _iq_moments(x[::3] - dc)
        else:
            # A carrier near 0 Hz and the DC offset are one constant: keep both (the slot levels absorb it).
            dc, cross, scale = 0j, 0.0, 1.0
        part = x[: cfg.fine_max_samples]
        fine_hz = coarse_hz + self._residual_hz(self.correct(part, dc, cross, scale), coarse_hz)
        return CarrierEstimate(freq_hz=fine_hz, peak_over_median_db=peak_db, dc=dc, iq_cross=cross, iq_scale=scale)

    @staticmethod
    def correct(x: np.ndarray, dc: complex, cross: float, scale: float) -> np.ndarray:
        """DC removed and IQ imbalance undone: Q' = scale * (Q - cross * I)."""
        z = np.asarray(x, dtype=np.complex64) - np.complex64(dc)
        if cross == 0.0 and scale == 1.0:
            return z
        q = z.imag - np.float32(cross) * z.real
        q *= np.float32(scale)
        z.imag = q
        return z

    def _residual_hz(self, x: np.ndarray, freq_hz: float) -> float:
        """Phase slope of the mixed carrier: mean lag product of short block averages (noise averages out)."""
        lag = self.config.fine_lag_samples
        n = (x.size // lag) * lag
        z = self.mix(x[:n], freq_hz, 0).reshape(-1, lag).mean(axis=1)
        prod = np.sum(z[1:] * np.conj(z[:-1]))
        return float(np.angle(prod) / (2 * np.pi * lag / self.config.sample_rate_hz))

    def mix(self, x: np.ndarray, freq_hz: float, start_sample: int) -> np.ndarray:
        """x * exp(-j 2 pi f n / fs), n counted from sample 0 of the capture (phase-continuous)."""
        w = -2 * np.pi * freq_hz / self.config.sample_rate_hz
        return np.asarray(x, dtype=np.complex64) * rotator(x.size, w, start_sample)

    def channel_filter(self, x: np.ndarray) -> np.ndarray:
        """Linear-phase low-pass around the carrier, delay compensated, decimated: output sample j is input
        sample j * decimation."""
        half = (self.taps.size - 1) // 2
        d = self.config.decimation
        y = signal.oaconvolve(x, self.taps.astype(np.complex64), mode="full")
        return np.ascontiguousarray(y[half : half + x.size : d], dtype=np.complex64)

    def filter_waveform(self, w: np.ndarray) -> np.ndarray:
        """A real reference waveform sampled at the input rate through the same filter and decimation."""
        half = (self.taps.size - 1) // 2
        y = np.convolve(w, self.taps.astype(float), mode="full")
        return y[half : half + w.size : self.config.decimation]

    def process(self, samples: np.ndarray, start_sample: int, carrier: CarrierEstimate) -> np.ndarray:
        """DC and IQ imbalance removed, carrier at 0 Hz, channel filtered and decimated (complex64)."""
        z = self.correct(samples, carrier.dc, carrier.iq_cross, carrier.iq_scale)
        return self.channel_filter(self.mix(z, carrier.freq_hz, start_sample))

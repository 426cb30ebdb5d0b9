"""Emulated USRP front end: the impairments of a real receiver, and the chunked source the pipeline reads.

Defaults, with their reasoning (each can be switched off with :meth:`UsrpImpairments.ideal`):

- ``cfo_hz`` 3.7 kHz: reader and USRP are unlocked; a reader crystal within +-10 ppm and an N210 TCXO within
  +-2.5 ppm give up to about +-11 kHz at 922 MHz; a few kHz is typical.
- ``channel_offset_hz`` 0: the reader's channel relative to the USRP's centre frequency (hopping readers
  land on any 500 kHz channel of the band).
- ``linewidth_hz`` 0.002 Hz: Wiener phase noise, the common wander of reader synthesiser and USRP LO (a few
  mrad per ms). The receiver tracks its slow part per slot; its skirt at the backscatter offsets (-140 dBc/Hz
  at 250 kHz, about the budget's white floor of -138.8) cannot be told from the tag's modulation and adds to
  the floor.
- ``noise_dbc``: complex noise power per sample relative to the carrier; the signal chain sets it from the
  budget of `polo.sdr.emulator.measure` (-(snr_db + cw_over_reference_tag_db) = -72.8 dBc by default).
- ``dc_dbc`` -40 dBc, IQ imbalance 0.2 dB / 1 degree: a calibrated UHD daughterboard's residuals.
- ``full_scale_dbc`` 10 dB: the gain puts the carrier 10 dB below the ADC's full scale (sc16 quantisation).
- ``ddc``: the N210's digital down-converter (:class:`N210Ddc`), whose passband shapes a wideband capture: a
  channel near the band edge is attenuated and its sidebands past the output Nyquist fold back (aliasing).

The N210's DDC (UHD's FPGA for the USRP2/N2x0, ``usrp2/sdr_lib/ddc_chain.v``, and the host's rate logic,
``host/lib/usrp/cores/rx_dsp_core_200.cpp``, EttusResearch/uhd), as modelled by :class:`N210Ddc`: the ADC runs
at the 100 MHz master clock; a CORDIC mixes the tuned frequency to 0 Hz; a 4-stage CIC (``cic_decim``, N = 4,
differential delay 1) decimates by R <= 128; then two fixed halfband decimators by 2, a short 7-tap one
(``small_hb_dec.v``: [A 0 B 0.5 B 0 A], A = -10690, B = 75809 over 2^18) and a 31-tap one (``hb_dec.v``: odd
taps -107, 445, -1271, 2959, -6107, 11953, -24706, 82359 from the outside in, centre 0.5, over 2^18). UHD
picks decim = round(100 MHz / rate); an even decim enables the 31-tap halfband (last stage), a decim divisible
by 4 the 7-tap one too, and the CIC takes the rest: 25 MS/s is CIC 1 (a pass-through) + both halfbands, 5 MS/s
CIC 5 + both, 10 MS/s CIC 5 + the 31-tap one, 4 MS/s (/25) the CIC alone, with its sinc^4 droop. The chain's
response is zero-phase up to its fixed delay (symmetric FIRs and the CIC), so it is modelled by its magnitude.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numba
import numpy as np

from polo.errors import PoloError

if TYPE_CHECKING:
    from polo.sdr.sources import Chunk


@dataclass(frozen=True)
class UsrpImpairments:
    cfo_hz: float = 3.7e3
    channel_offset_hz: float = 0.0
    linewidth_hz: float = 0.002
    noise_dbc: float = -72.8
    dc_dbc: float = -40.0
    iq_gain_db: float = 0.2
    iq_phase_deg: float = 1.0
    full_scale_dbc: float = 10.0
    quantise: bool = True

    @classmethod
    def ideal(cls) -> UsrpImpairments:
        return cls(cfo_hz=0.0, linewidth_hz=0.0, noise_dbc=-300.0, dc_dbc=-300.0, iq_gain_db=0.0, iq_phase_deg=0.0,
                   quantise=False)

    def with_(self, **changes: float | bool) -> UsrpImpairments:
        return replace(self, **changes)  # type: ignore[arg-type]


class ImpairedReceiver:
    """The USRP's impairments applied to a stream, block after block: the carrier offset's phase and the phase
    noise's random walk go on from one block to the next, so consecutive blocks are one continuous capture.

    ``carrier_power`` is the reference of the dBc figures (the clean carrier's power).
    """

    def __init__(self, imp: UsrpImpairments, rng: np.random.Generator, *, sample_rate_hz: float,
                 carrier_power: float) -> None:
        if carrier_power <= 0:
            raise PoloError("the emulated capture holds no carrier: place a reader in the scene")
        self.imp = imp
        self.rng = rng
        self.fs = float(sample_rate_hz)
        self.amp = float(np.sqrt(carrier_power))
        self._phase = float(rng.uniform(0, 2 * np.pi)) if imp.linewidth_hz > 0 else 0.0
        self._next = 0

    def apply(self, clean: np.ndarray) -> np.ndarray:
        """The samples the USRP delivers (complex64, sc16-quantised to [-1, 1)) for the next block of ``clean``."""
        imp, rng, n = self.imp, self.rng, clean.size
        step_std = np.sqrt(2 * np.pi * imp.linewidth_hz / self.fs) if imp.linewidth_hz > 0 else 0.0
        # The phase-noise steps are drawn before the white noise, each block, so a seed gives one capture.
        steps = (rng.standard_normal(n, dtype=np.float32) * np.float32(step_std) if step_std > 0
                 else np.zeros(n, dtype=np.float32))
        sigma = np.float32(self.amp * 10 ** (imp.noise_dbc / 20) / np.sqrt(2))
        noise = rng.standard_normal((n, 2), dtype=np.float32)
        noise *= sigma
        g = 10 ** (imp.iq_gain_db / 20)
        phi = np.deg2rad(imp.iq_phase_deg)
        scale = 32767.0 * 10 ** (-imp.full_scale_dbc / 20) / self.amp if imp.quantise else 0.0
        out, self._phase = impair(np.ascontiguousarray(clean, dtype=np.complex64), steps, self._phase,
                                  2 * np.pi * (imp.cfo_hz + imp.channel_offset_hz) / self.fs, self._next,
                                  complex(self.amp * 10 ** (imp.dc_dbc / 20) * np.exp(1j * 0.7)),
                                  g * np.cos(phi), g * np.sin(phi), noise, scale,
                                  1 if step_std > TAYLOR_STEP_MAX_RAD else PHASOR_ANCHOR)
        self._next += n
        return out


# Past this phase step the per-sample rotation is computed exactly; below it a 3rd-order expansion of
# exp(j step) errs by < step^4 / 24 = 4e-10 per sample.
TAYLOR_STEP_MAX_RAD = 0.01
# Samples between exact re-anchorings of the rotating phasor, which bound the recursion's rounding drift.
PHASOR_ANCHOR = 64


@numba.njit(cache=True, nogil=True, fastmath=True)
def impair(clean: np.ndarray, steps: np.ndarray, phase0_rad: float, omega_rad: float, start: int, dc: complex,
           q_from_q: float, q_from_i: float, noise: np.ndarray, scale: float, anchor: int) -> tuple[np.ndarray, float]:
    """One pass over a block: the carrier offset omega (rad/sample, from the absolute sample ``start``) and the
    Wiener phase (``phase0_rad`` plus the cumulative ``steps``) rotate ``clean``; then the DC offset, the Q
    branch's imbalance Q' = q_from_q Q + q_from_i I, the white ``noise`` (n, 2) and, for ``scale`` > 0, sc16
    quantisation (x scale, rounded, clipped, / 32768). The rotation is a phasor recursion re-anchored to the
    exact phase every ``anchor`` samples. Returns the samples and the Wiener phase reached."""
    n = clean.size
    out = np.empty(n, dtype=np.complex64)
    two_pi = 2.0 * np.pi
    wr, wi = np.cos(omega_rad), np.sin(omega_rad)
    walk = phase0_rad
    pr = pi = 0.0
    for k in range(n):
        e = float(steps[k])
        walk += e
        if k % anchor == 0:
            ph = np.mod(omega_rad * (start + k), two_pi) + walk
            pr, pi = np.cos(ph), np.sin(ph)
        else:
            e2 = e * e
            cr, ci = 1.0 - 0.5 * e2, e * (1.0 - e2 / 6.0)
            ar, ai = wr * cr - wi * ci, wr * ci + wi * cr
            pr, pi = pr * ar - pi * ai, pr * ai + pi * ar
        xr, xi = float(clean[k].real), float(clean[k].imag)
        yr = xr * pr - xi * pi + dc.real
        yi = xr * pi + xi * pr + dc.imag
        i_val = yr + noise[k, 0]
        q_val = q_from_q * yi + q_from_i * yr + noise[k, 1]
        if scale > 0:
            i_val = min(max(np.rint(i_val * scale), -32768.0), 32767.0) / 32768.0
            q_val = min(max(np.rint(q_val * scale), -32768.0), 32767.0) / 32768.0
        out[k] = complex(i_val, q_val)
    return out, walk


N210_MASTER_CLOCK_HZ = 100e6
CIC_STAGES = 4
CIC_MAX_RATE = 128
# Halfband taps of the N210's FPGA (module docstring), odd taps from the outside in, in units of 2^-18; the
# centre tap is 1/2.
SMALL_HB_ODD = (-10690, 75809)
LARGE_HB_ODD = (-107, 445, -1271, 2959, -6107, 11953, -24706, 82359)


def _halfband_taps(odd: tuple[int, ...]) -> np.ndarray:
    """A halfband's impulse response [.. o_1 0 o_0 0.5 o_0 0 o_1 ..], scaled to unit gain at DC."""
    half = np.zeros(2 * len(odd) - 1)  # taps at distances 1, 2, .. from the centre
    half[::2] = np.asarray(odd[::-1], dtype=float) / 2**18
    h = np.concatenate([half[::-1], [0.5], half])
    return h / h.sum()


@dataclass(frozen=True)
class N210Ddc:
    """The N210's decimation chain for one host rate (module docstring): CIC by ``cic_rate``, then the 7-tap
    halfband if ``small_hb``, then the 31-tap one if ``large_hb``."""

    cic_rate: int
    small_hb: bool
    large_hb: bool
    master_clock_hz: float = N210_MASTER_CLOCK_HZ

    @classmethod
    def for_rate(cls, sample_rate_hz: float, master_clock_hz: float = N210_MASTER_CLOCK_HZ) -> N210Ddc:
        """The chain UHD sets up for ``sample_rate_hz`` (rx_dsp_core_200's set_host_rate)."""
        decim = int(round(master_clock_hz / sample_rate_hz))
        if not 1 <= decim <= 4 * CIC_MAX_RATE or abs(master_clock_hz / decim - sample_rate_hz) > 1e-6 * sample_rate_hz:
            raise PoloError(f"{sample_rate_hz:g} S/s is not an integer decimation (1-512) of the N210's "
                            f"{master_clock_hz:g} Hz clock: use e.g. 25e6, 12.5e6, 10e6 or 5e6")
        large = decim % 2 == 0
        rest = decim // 2 if large else decim
        small = large and rest % 2 == 0
        rest = rest // 2 if small else rest
        if rest > CIC_MAX_RATE:
            raise PoloError(f"{sample_rate_hz:g} S/s needs a CIC decimation of {rest} (> {CIC_MAX_RATE}): use a "
                            "rate with an even decimation of the master clock")
        return cls(cic_rate=rest, small_hb=small, large_hb=large, master_clock_hz=master_clock_hz)

    @property
    def output_rate_hz(self) -> float:
        return self.master_clock_hz / (self.cic_rate * (2 if self.small_hb else 1) * (2 if self.large_hb else 1))

    def response(self, freq_hz: np.ndarray) -> np.ndarray:
        """The chain's zero-phase response H (real; its fixed delay left out) at baseband frequencies
        ``freq_hz`` before decimation, so beyond the output Nyquist too: what folds in there is attenuated by
        |H| there."""
        f = np.asarray(freq_hz, dtype=float)
        r = self.cic_rate
        x = np.pi * f / self.master_clock_hz
        with np.errstate(invalid="ignore", divide="ignore"):
            cic = np.where(np.abs(np.sin(x)) < 1e-12, 1.0, np.sin(r * x) / (r * np.sin(x)))
        h = cic**CIC_STAGES
        rate = self.master_clock_hz / r
        for on, odd in ((self.small_hb, SMALL_HB_ODD), (self.large_hb, LARGE_HB_ODD)):
            if on:
                taps = _halfband_taps(odd)
                k = np.arange(taps.size) - taps.size // 2
                h = h * (np.cos(2 * np.pi * f[..., None] / rate * k) @ taps)
                rate /= 2
        return h

    def usable_hz(self, max_loss_db: float = 1.0) -> float:
        """The one-sided band within which the chain loses at most ``max_loss_db`` (its usable edge)."""
        f = np.linspace(0, self.output_rate_hz / 2, 2001)
        ok = 20 * np.log10(np.maximum(np.abs(self.response(f)), 1e-30)) >= -max_loss_db
        return float(f[np.argmin(ok)] if not ok.all() else f[-1])

    def channel_taps(self, offset_hz: float, taps: int = 127) -> np.ndarray:
        """FIR taps at the output rate that apply the chain's response around a channel at ``offset_hz``: tap
        response G(nu) = H(offset + nu) for |nu| < output rate / 2 (frequency sampling, Hann window).

        Filtering a channel's own baseband with them and then moving it to ``offset_hz`` at the output rate is
        the DDC on a signal confined to one output bandwidth around its carrier: what lies past the output
        Nyquist folds over with the attenuation the chain gives it there."""
        fs = self.output_rate_hz
        n_fft = 1 << int(np.ceil(np.log2(8 * taps)))
        nu = np.fft.fftfreq(n_fft, 1 / fs)
        impulse = np.fft.fftshift(np.fft.ifft(self.response(offset_hz + nu)))
        mid = n_fft // 2
        h = impulse[mid - taps // 2 : mid + taps // 2 + 1] * np.hanning(taps + 2)[1:-1]
        return h.astype(np.complex64)


def apply_impairments(
    clean: np.ndarray,
    imp: UsrpImpairments,
    rng: np.random.Generator,
    *,
    sample_rate_hz: float,
    carrier_power: float | None = None,
) -> np.ndarray:
    """The samples the USRP delivers (complex64, sc16-quantised to [-1, 1)) for a clean baseband capture.

    ``carrier_power``: reference for the dBc figures (default: the mean power of ``clean``).
    """
    p_ref = float(np.mean(np.abs(clean) ** 2)) if carrier_power is None else carrier_power
    return ImpairedReceiver(imp, rng, sample_rate_hz=sample_rate_hz, carrier_power=p_ref).apply(clean)


@dataclass(frozen=True)
class StreamFaults:
    """Injected streaming faults: overflows (``drop`` samples lost before the chunk at each listed sample),
    a late start (the first ``late_start`` samples never delivered) and timeouts (empty reads, in chunk
    numbers)."""

    overflow_at: tuple[int, ...] = ()
    drop: int = 1000
    late_start: int = 0
    timeouts_at_chunk: tuple[int, ...] = ()


class EmulatedSource:
    """An emulated USRP stream over pre-rendered samples: the `polo.sdr.sources.SampleSource` protocol.

    ``realtime``: each chunk is delivered at the wall time its last sample would reach the host.
    ``read(n)`` delivers at most ``min(n, chunk_samples)`` samples like UHD's ``recv()`` (one packet's
    worth), with the injected faults of ``faults``: at an overflow the source skips ``drop`` samples and
    flags the next chunk; a late start begins the stream at sample ``late_start``; listed reads time out.
    """

    def __init__(
        self,
        samples: np.ndarray,
        *,
        sample_rate_hz: float,
        center_freq_hz: float,
        faults: StreamFaults = StreamFaults(),
        chunk_samples: int = 2040,
        metadata: dict[str, object] | None = None,
        realtime: bool = False,
    ) -> None:
        self._x = np.asarray(samples, dtype=np.complex64)
        self._fs = float(sample_rate_hz)
        self._fc = float(center_freq_hz)
        self._faults = faults
        self._chunk = int(chunk_samples)
        self._pos = int(faults.late_start)
        self._reads = 0
        self._pending_overflow = False
        self._overflows = sorted(o for o in faults.overflow_at if o >= self._pos)
        self._meta = dict(metadata or {})
        self._realtime = realtime
        self._wall0: float | None = None

    @property
    def sample_rate_hz(self) -> float:
        return self._fs

    @property
    def center_freq_hz(self) -> float:
        return self._fc

    @property
    def metadata(self) -> dict[str, object]:
        return {"source": "emulator", **self._meta}

    def read(self, n: int) -> Chunk:
        from polo.sdr.sources import Chunk

        self._reads += 1
        if self._reads - 1 in self._faults.timeouts_at_chunk:
            return Chunk(np.zeros(0, np.complex64), self._pos, timeout=True)
        while self._overflows and self._overflows[0] <= self._pos:
            self._overflows.pop(0)
            self._pos += self._faults.drop
            self._pending_overflow = True
        if self._pos >= self._x.size:
            return Chunk(np.zeros(0, np.complex64), self._pos, end_of_stream=True)
        end = min(self._pos + min(n, self._chunk), self._x.size)
        if self._overflows and self._overflows[0] < end:
            end = self._overflows[0]
        chunk = Chunk(self._x[self._pos : end].copy(), self._pos, overflow_before=self._pending_overflow,
                      dropped=self._faults.drop if self._pending_overflow else 0)
        self._pending_overflow = False
        self._pos = end
        if self._realtime:
            # Delivered when a radio would have it: at the wall time of its last sample.
            if self._wall0 is None:
                self._wall0 = time.monotonic() - chunk.start_sample / self._fs
            wait = self._wall0 + end / self._fs - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        return chunk

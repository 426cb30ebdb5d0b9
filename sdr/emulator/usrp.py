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
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from polo.errors import PoloError
from polo.sdr.frontend import rotator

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
        rot = rotator(n, 2 * np.pi * (imp.cfo_hz + imp.channel_offset_hz) / self.fs, start=self._next)
        if imp.linewidth_hz > 0:
            step_std = np.float32(np.sqrt(2 * np.pi * imp.linewidth_hz / self.fs))
            walk = self._phase + np.cumsum(rng.standard_normal(n, dtype=np.float32) * step_std, dtype=np.float64)
            if n:
                self._phase = float(walk[-1])
            w = np.mod(walk, 2 * np.pi).astype(np.float32)
            wander = np.empty(n, dtype=np.complex64)
            wander.real = np.cos(w)
            wander.imag = np.sin(w)
            rot *= wander
        self._next += n
        y = np.asarray(clean, dtype=np.complex64) * rot
        y += np.complex64(self.amp * 10 ** (imp.dc_dbc / 20) * np.exp(1j * 0.7))
        g = np.float32(10 ** (imp.iq_gain_db / 20))
        phi = np.deg2rad(imp.iq_phase_deg)
        sigma = np.float32(self.amp * 10 ** (imp.noise_dbc / 20) / np.sqrt(2))
        noise = rng.standard_normal((n, 2), dtype=np.float32)
        noise *= sigma
        # Receiver IQ imbalance: the Q branch has gain g and a phase error phi.
        iq = np.empty((n, 2), dtype=np.float32)
        iq[:, 0] = y.real
        iq[:, 1] = y.imag
        iq[:, 1] *= np.float32(g * np.cos(phi))
        iq[:, 1] += np.float32(g * np.sin(phi)) * iq[:, 0]
        iq += noise
        if imp.quantise:
            iq *= np.float32(32767.0 * 10 ** (-imp.full_scale_dbc / 20) / self.amp)
            np.rint(iq, out=iq)
            np.clip(iq, -32768, 32767, out=iq)
            iq *= np.float32(1 / 32768.0)
        return iq.view(np.complex64)[:, 0]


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

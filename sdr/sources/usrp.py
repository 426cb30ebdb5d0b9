"""USRP receive through the UHD Python API (Debian's python3-uhd; optional import).

Set up for an N210 that works the first time: subdev, rate, an LO-offset tune checked against the tune result
and the ``lo_locked`` sensor, antenna, gain, DC-offset correction. Whatever the device coerced (rate, centre,
gain, LO) and an odd decimation of the master clock are reported in ``warnings``, one line each.

sc16 over the wire, fc32 on the host, continuous streaming. Every receive error code is handled and counted
in ``counters``: overflow (the host buffer overflowed) and out_of_sequence (packets lost on the network) both
flag the next chunk and make its start index jump by the gap measured from the hardware time stamps; timeout
gives a short chunk flagged ``timeout``; late re-issues the stream command; the rest raise a DeviceError.
ADC clipping and the peak level are measured on every chunk for :meth:`UsrpSource.level_report`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from polo.errors import DeviceError, PoloError
from polo.sdr.sources.base import Chunk

WIRE_FORMATS = ("sc16", "sc8")
# Even decimations of the N210's 100 MHz clock use the DDC's halfband filters; odd ones run the CIC alone.
EVEN_DECIMATIONS = (20, 32, 4)
LOCK_POLLS = 50
LOCK_POLL_S = 0.02
DRAIN_TIMEOUT_S = 0.05
DRAIN_MAX_PACKETS = 10_000
CLIP_LEVEL = 0.999
LOW_PEAK_DBFS = -40.0
# Headroom over the peak for the reader carrier's level changes (power steps, people moving near the antennas).
TARGET_PEAK_DBFS = -12.0
LSB_FS = 1.0 / 32768.0
RATE_TOLERANCE = 1e-6
FREQ_TOLERANCE_HZ = 1.0
GAIN_TOLERANCE_DB = 0.05


def import_uhd() -> ModuleType:
    """The ``uhd`` module, or one DeviceError line saying how to get it."""
    try:
        import uhd  # noqa: PLC0415 - optional dependency, imported only when a USRP is used
    except ImportError as exc:
        raise DeviceError(
            "the UHD Python API is not installed: on Debian/Ubuntu `apt install python3-uhd` and create the "
            "venv with --system-site-packages (or use a recording / the emulator)"
        ) from exc
    return uhd


@dataclass(frozen=True)
class UsrpConfig:
    """Receive settings for one USRP channel.

    ``args``: UHD device address ("" = first found, "addr=192.168.10.2" for an N210). ``sample_rate_hz``: 5 MS/s
    is 100 MHz / 20, an even decimation, so the DDC's halfbands run (4 MS/s is /25: CIC only, UHD warns about
    its roll-off). ``lo_offset_hz``: the LO is tuned this far from the centre and the DSP shifts back, so the
    centre is still 0 Hz of the stream while the daughterboard's own DC offset, LO leakage and 1/f noise land
    at +1.25 MHz: clear of the tag's reply (within about 2 BLF = 500 kHz of the carrier at the receiver's
    250 kHz BLF) and still inside the 5 MS/s halfband passband, where the front end sees it as a weak fixed
    tone. ``dc_offset_auto``: off by default, as gr-rfid does on the SBX: the reader's carrier can sit near analog
    DC (another hop channel, or ``lo_offset_hz=0``), where the correction's slow high-pass tracks it and turns its
    power steps and ASK edges into transients; the front end removes the DC offset itself, per block.
    ``antenna``/``subdev`` None keep the device default (RX2, "A:0" on an N210 with one daughterboard).
    """

    args: str = ""
    sample_rate_hz: float = 5e6
    center_freq_hz: float = 922.5e6
    gain_db: float = 20.0
    antenna: str | None = None
    subdev: str | None = None
    lo_offset_hz: float = 1.25e6
    channel: int = 0
    wire_format: str = "sc16"
    timeout_s: float = 0.5
    dc_offset_auto: bool = False

    def __post_init__(self) -> None:
        _require_positive("sample rate", self.sample_rate_hz, "--rate", "5e6")
        _require_positive("centre frequency", self.center_freq_hz, "--freq", "922.5e6")
        _require_positive("receive timeout", self.timeout_s, "timeout_s", "0.5")
        if not math.isfinite(self.gain_db) or self.gain_db < 0:
            raise PoloError(f"gain {self.gain_db} dB must be a finite number >= 0: pass --gain in dB, e.g. 20")
        if not math.isfinite(self.lo_offset_hz):
            raise PoloError(f"LO offset {self.lo_offset_hz} must be finite: pass --lo-offset in Hz, e.g. 1.25e6")
        if self.channel < 0:
            raise PoloError(f"channel {self.channel} must be >= 0 (0 is the first receive channel)")
        if self.wire_format not in WIRE_FORMATS:
            raise PoloError(f"wire format {self.wire_format!r} is not one of {', '.join(WIRE_FORMATS)}")


def _require_positive(what: str, value: float, flag: str, example: str) -> None:
    if not math.isfinite(value) or value <= 0:
        raise PoloError(f"{what} {value} must be finite and positive: pass {flag}, e.g. {example}")


def decimation_warning(master_clock_hz: float, rate_hz: float) -> str | None:
    """One line when ``rate_hz`` is not an even integer decimation of the master clock, else None."""
    ratio = master_clock_hz / rate_hz
    nearest = round(ratio)
    if abs(ratio - nearest) <= 1e-6 * ratio and (nearest % 2 == 0 or nearest == 1):
        return None
    kind = f"an odd decimation (/{nearest})" if abs(ratio - nearest) <= 1e-6 * ratio else "not an integer decimation"
    better = " or ".join(eng(master_clock_hz / d) for d in EVEN_DECIMATIONS)
    return (f"the rate {eng(rate_hz)} S/s is {kind} of the {eng(master_clock_hz)} Hz master clock, so the DDC runs its "
            f"CIC without halfbands (droop, aliasing): use --rate {better}")


def level_hint(clipped: int, samples: int, peak: float, rate_hz: float) -> str | None:
    """The one-line gain advice for ``samples`` received with ``clipped`` at full scale and this peak, or None."""
    if samples == 0:
        return None
    span = f"{samples / rate_hz:.2g} s"
    if clipped:
        backoff = 6 if clipped < 0.01 * samples else 12
        return f"ADC clipping on {clipped} samples in the last {span}: lower --gain by about {backoff} dB"
    peak_dbfs = 20.0 * math.log10(max(peak, LSB_FS))
    if peak_dbfs < LOW_PEAK_DBFS:
        return (f"signal peak {peak_dbfs:.0f} dBFS in the last {span}: raise --gain by about "
                f"{TARGET_PEAK_DBFS - peak_dbfs:.0f} dB")
    return None


class LevelMeter:
    """ADC clipping and peak level of the stream, in total and since the last report.

    Full scale of fc32 from sc16 is 1.0 on I and on Q; a sample clips when either component reaches it.
    """

    def __init__(self) -> None:
        self.clipped_total = 0
        self.peak_total = 0.0
        self._clipped = 0
        self._samples = 0
        self._peak = 0.0

    def update(self, samples: np.ndarray) -> None:
        if samples.size == 0:
            return
        level = np.abs(samples.view(np.float32)).reshape(-1, 2).max(axis=1)
        clipped = int(np.count_nonzero(level >= CLIP_LEVEL))
        peak = float(level.max())
        self._clipped += clipped
        self._samples += samples.size
        self._peak = max(self._peak, peak)
        self.clipped_total += clipped
        self.peak_total = max(self.peak_total, peak)

    def report(self, rate_hz: float) -> str | None:
        """Gain advice over the samples since the previous call (see :func:`level_hint`); starts a new span."""
        hint = level_hint(self._clipped, self._samples, self._peak, rate_hz)
        self._clipped, self._samples, self._peak = 0, 0, 0.0
        return hint


class UsrpSource:
    """Continuous receive from one USRP channel, set up and checked from a :class:`UsrpConfig`.

    ``uhd`` may be injected (tests); by default the real module is imported. ``warnings`` lists what the device
    coerced; ``counters`` the receive events.
    """

    def __init__(self, config: UsrpConfig = UsrpConfig(), *, uhd: ModuleType | None = None) -> None:
        self.config = config
        self.warnings: list[str] = []
        self._uhd = uhd if uhd is not None else import_uhd()
        self._usrp = self._open()
        self._tune: dict[str, float] = {}
        self._dc_offset_auto: bool | None = None
        try:
            self._configure()
            stream_args = self._uhd.usrp.StreamArgs("fc32", config.wire_format)
            stream_args.channels = [config.channel]
            self._streamer = self._usrp.get_rx_stream(stream_args)
        except RuntimeError as exc:
            raise DeviceError(f"the USRP refused the receive settings: {_first_line(exc)}; check --subdev, --ant "
                              "and --rate against `uhd_usrp_probe`") from exc
        self._hw = self._describe_hardware()
        self._md = self._uhd.types.RXMetadata()
        self._buffer = np.zeros((1, max(int(self._streamer.get_max_num_samps()), 1)), dtype=np.complex64)
        self._streaming = False
        self._next_sample = 0
        self._t0: float | None = None
        self._overflow_pending = False
        self._pending = np.zeros(0, dtype=np.complex64)
        self._meter = LevelMeter()
        self.counters = {"overflow": 0, "out_of_sequence": 0, "timeout": 0, "late": 0, "dropped_samples": 0,
                         "clipped_samples": 0}

    def _open(self) -> Any:
        try:
            return self._uhd.usrp.MultiUSRP(self.config.args)
        except RuntimeError as exc:
            raise DeviceError(
                f"no USRP found for device args {self.config.args!r} ({_first_line(exc)}): connect and power the "
                "radio, check it with `uhd_find_devices`, or pass its address (for example addr=192.168.10.2)"
            ) from exc

    def _configure(self) -> None:
        """Subdev first (it decides which frontend the channel is), then rate, tune, antenna, gain, DC offset."""
        cfg, ch = self.config, self.config.channel
        if cfg.subdev is not None:
            self._usrp.set_rx_subdev_spec(self._uhd.usrp.SubdevSpec(cfg.subdev))
        self._usrp.set_rx_rate(cfg.sample_rate_hz, ch)
        self._check_rate()
        self._tune_to_centre()
        if cfg.antenna is not None:
            self._usrp.set_rx_antenna(cfg.antenna, ch)
        self._usrp.set_rx_gain(cfg.gain_db, ch)
        self._gain = float(self._usrp.get_rx_gain(ch))
        if abs(self._gain - cfg.gain_db) > GAIN_TOLERANCE_DB:
            self.warnings.append(f"the USRP coerced the gain {cfg.gain_db:g} -> {self._gain:g} dB (outside its range "
                                 "or between its steps)")
        self._set_dc_offset()

    def _check_rate(self) -> None:
        asked = self.config.sample_rate_hz
        self._rate = float(self._usrp.get_rx_rate(self.config.channel))
        if abs(self._rate - asked) > RATE_TOLERANCE * asked:
            self.warnings.append(f"the USRP coerced the rate {eng(asked)} -> {eng(self._rate)} S/s (the nearest "
                                 "integer decimation of its master clock)")
        warning = decimation_warning(float(self._usrp.get_master_clock_rate()), self._rate)
        if warning is not None:
            self.warnings.append(warning)

    def _tune_to_centre(self) -> None:
        """Tune the LO ``lo_offset_hz`` away and let the DSP shift back; report what the device coerced."""
        cfg, ch = self.config, self.config.channel
        request = self._uhd.types.TuneRequest(cfg.center_freq_hz, cfg.lo_offset_hz)
        result = self._usrp.set_rx_freq(request, ch)
        self._tune = {
            "target_rf_freq": float(result.target_rf_freq), "actual_rf_freq": float(result.actual_rf_freq),
            "target_dsp_freq": float(result.target_dsp_freq), "actual_dsp_freq": float(result.actual_dsp_freq),
        }
        if abs(result.actual_rf_freq - result.target_rf_freq) > FREQ_TOLERANCE_HZ:
            offset = result.actual_rf_freq - cfg.center_freq_hz
            self.warnings.append(f"the USRP tuned its LO to {eng(result.actual_rf_freq)} Hz, not "
                                 f"{eng(result.target_rf_freq)} Hz: the LO offset is {eng(offset)} Hz, not "
                                 f"{eng(cfg.lo_offset_hz)} Hz")
        self._freq = float(self._usrp.get_rx_freq(ch))
        if abs(self._freq - cfg.center_freq_hz) > FREQ_TOLERANCE_HZ:
            self.warnings.append(f"the USRP coerced the centre {eng(cfg.center_freq_hz)} -> {eng(self._freq)} Hz "
                                 "(outside the daughterboard's range?)")
        self._wait_for_lock()

    def _wait_for_lock(self) -> None:
        """The synthesizer needs a few ms after a tune; a daughterboard without the sensor is taken as locked."""
        ch = self.config.channel
        if "lo_locked" not in self._usrp.get_rx_sensor_names(ch):
            return
        for _ in range(LOCK_POLLS):
            if self._usrp.get_rx_sensor("lo_locked", ch).to_bool():
                return
            time.sleep(LOCK_POLL_S)
        raise DeviceError(f"the USRP's LO did not lock at {eng(self._tune['target_rf_freq'])} Hz within "
                          f"{LOCK_POLLS * LOCK_POLL_S:g} s: check --freq against the daughterboard's range and its "
                          "reference clock")

    def _set_dc_offset(self) -> None:
        try:
            self._usrp.set_rx_dc_offset(self.config.dc_offset_auto, self.config.channel)
        except RuntimeError as exc:
            # Some frontends have no DC-offset correction: nothing to turn off, but "on" cannot be honoured.
            if self.config.dc_offset_auto:
                self.warnings.append(f"the USRP cannot correct DC offset automatically ({_first_line(exc)})")
            return
        self._dc_offset_auto = self.config.dc_offset_auto

    def _describe_hardware(self) -> str:
        """A ``core:hw`` string: motherboard, serial, daughterboard; UHD's own summary if the info is missing."""
        try:
            info = dict(self._usrp.get_usrp_rx_info(self.config.channel))
        except (AttributeError, RuntimeError):
            return "; ".join(line.strip() for line in str(self._usrp.get_pp_string()).splitlines() if line.strip())
        return (f"{info.get('mboard_id', 'USRP')} serial {info.get('mboard_serial', '?')}, "
                f"{info.get('rx_id', '?')} {info.get('rx_subdev_name', '?')} serial {info.get('rx_serial', '?')}, "
                f"subdev {info.get('rx_subdev_spec', '?')}, antenna {info.get('rx_antenna', '?')}")

    @property
    def sample_rate_hz(self) -> float:
        return self._rate

    @property
    def center_freq_hz(self) -> float:
        return self._freq

    @property
    def metadata(self) -> dict[str, Any]:
        return {
            "source": "usrp",
            "hw": self._hw,
            "device_args": self.config.args,
            "gain_db": self._gain,
            "antenna": self.config.antenna,
            "subdev": self.config.subdev,
            "wire_format": self.config.wire_format,
            "channel": self.config.channel,
            "lo_offset_hz": self.config.lo_offset_hz,
            "dc_offset_auto": self._dc_offset_auto,
            "tune": dict(self._tune),
            "peak_dbfs": 20.0 * math.log10(max(self._meter.peak_total, LSB_FS)),
            "warnings": list(self.warnings),
            "counters": dict(self.counters),
        }

    def level_report(self) -> str | None:
        """Gain advice over the samples since the previous call: clipping seen, or a very low peak; else None."""
        return self._meter.report(self._rate)

    def start(self) -> None:
        """Start continuous streaming (once; a restart after :meth:`stop` flags the next chunk)."""
        if self._streaming:
            return
        self._issue_start()
        self._streaming = True
        # Time stamps restart the sample clock: the first packet continues from _next_sample.
        self._t0 = None
        self._overflow_pending = self._next_sample > 0

    def _issue_start(self) -> None:
        cmd = self._uhd.types.StreamCMD(self._uhd.types.StreamMode.start_cont)
        cmd.stream_now = True
        self._streamer.issue_stream_cmd(cmd)

    def stop(self) -> None:
        """Stop streaming and drain what is in flight, so a later start delivers no stale samples."""
        if not self._streaming:
            return
        self._streamer.issue_stream_cmd(self._uhd.types.StreamCMD(self._uhd.types.StreamMode.stop_cont))
        self._streaming = False
        self._pending = np.zeros(0, dtype=np.complex64)
        timeout = self._uhd.types.RXMetadataErrorCode.timeout
        for _ in range(DRAIN_MAX_PACKETS):
            self._streamer.recv(self._buffer, self._md, DRAIN_TIMEOUT_S)
            if self._md.error_code == timeout:
                return

    def close(self) -> None:
        self.stop()

    def __enter__(self) -> UsrpSource:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _sample_index(self) -> int | None:
        if not self._md.has_time_spec:
            return None
        t = float(self._md.time_spec.get_real_secs())
        if self._t0 is None:
            self._t0 = t - self._next_sample / self._rate
        return int(round((t - self._t0) * self._rate))

    def _chunk(self, samples: np.ndarray, start: int, overflow_before: bool, timeout: bool) -> Chunk:
        self._meter.update(samples)
        self.counters["clipped_samples"] = self._meter.clipped_total
        return Chunk(samples=samples, start_sample=start, overflow_before=overflow_before, timeout=timeout)

    def _count_loss(self) -> None:
        # UHD reports both as error code overflow; out_of_sequence says the network, not the host, lost them.
        self.counters["out_of_sequence" if self._md.out_of_sequence else "overflow"] += 1

    def read(self, n: int) -> Chunk:
        """Up to ``n`` samples. A chunk never spans dropped samples: a gap ends it early."""
        if not self._streaming:
            self.start()
        codes = self._uhd.types.RXMetadataErrorCode
        out = np.empty(n, dtype=np.complex64)
        start = self._next_sample
        overflow_before = self._overflow_pending
        self._overflow_pending = False
        got = min(n, self._pending.size)
        out[:got] = self._pending[:got]
        self._pending = self._pending[got:]
        timeout = False
        while got < n and self._pending.size == 0:
            count = int(self._streamer.recv(self._buffer, self._md, self.config.timeout_s))
            code = self._md.error_code
            if code == codes.overflow:
                self._count_loss()
                if got:
                    self._overflow_pending = True
                    break
                overflow_before = True
                continue
            if code == codes.timeout:
                self.counters["timeout"] += 1
                timeout = True
                break
            if code == codes.late:
                self.counters["late"] += 1
                self._issue_start()
                continue
            if code != codes.none:
                raise DeviceError(f"USRP receive failed: {self._md.strerror()}; check the connection and rate")
            index = self._sample_index()
            if index is not None and index > start + got:
                self.counters["dropped_samples"] += index - (start + got)
                if got:
                    # The gap ends this chunk; the packet opens the next one.
                    self._pending = self._buffer[0, :count].copy()
                    self._overflow_pending = True
                    self._next_sample = index
                    return self._chunk(out[:got].copy(), start, overflow_before, timeout)
                start = index
                overflow_before = True
            take = min(count, n - got)
            out[got : got + take] = self._buffer[0, :take]
            got += take
            self._pending = self._buffer[0, take:count].copy()
        self._next_sample = start + got
        return self._chunk(out[:got].copy(), start, overflow_before, timeout)


def eng(x: float) -> str:
    """``x`` in engineering notation as a user would type it on the command line: 5e6, 3.125e6, 922.5e6."""
    if x == 0 or not math.isfinite(x):
        return f"{x:g}"
    exp = 3 * math.floor(math.log10(abs(x)) / 3)
    return f"{x / 10.0**exp:.6g}e{exp}" if exp else f"{x:.6g}"


def _first_line(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__

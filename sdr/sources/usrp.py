"""USRP receive through the UHD Python API (Debian's python3-uhd; optional import).

sc16 over the wire, fc32 on the host, continuous streaming. Every receive error code is handled and
counted in ``counters``: overflow (samples dropped; the next chunk is flagged and its start index jumps
by the gap measured from the hardware time stamps), timeout (a short chunk flagged ``timeout``), late
(the stream command is issued again) and the rest (a DeviceError).
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np

from polo.errors import DeviceError
from polo.sdr.sources.base import Chunk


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


class UsrpSource:
    """Continuous receive from one USRP channel.

    ``args`` is the UHD device address ("" = first found, "addr=192.168.10.2" for an N210). ``uhd`` may
    be injected (tests); by default the real module is imported.
    """

    def __init__(
        self,
        *,
        args: str = "",
        sample_rate_hz: float = 4e6,
        center_freq_hz: float = 922.5e6,
        gain_db: float = 20.0,
        antenna: str | None = None,
        channel: int = 0,
        wire_format: str = "sc16",
        timeout_s: float = 0.5,
        uhd: ModuleType | None = None,
    ) -> None:
        self._uhd = uhd if uhd is not None else import_uhd()
        try:
            self._usrp = self._uhd.usrp.MultiUSRP(args)
        except RuntimeError as exc:
            detail = str(exc).splitlines()[0]
            raise DeviceError(
                f"no USRP found for device args {args!r} ({detail}): connect and power the radio, check it "
                "with `uhd_find_devices`, or pass its address (for example addr=192.168.10.2)"
            ) from exc
        try:
            self._usrp.set_rx_rate(sample_rate_hz, channel)
            self._usrp.set_rx_freq(self._uhd.types.TuneRequest(center_freq_hz), channel)
            self._usrp.set_rx_gain(gain_db, channel)
            if antenna is not None:
                self._usrp.set_rx_antenna(antenna, channel)
            stream_args = self._uhd.usrp.StreamArgs("fc32", wire_format)
            stream_args.channels = [channel]
            self._streamer = self._usrp.get_rx_stream(stream_args)
        except RuntimeError as exc:
            raise DeviceError(f"the USRP refused the receive settings: {str(exc).splitlines()[0]}") from exc
        self._rate = float(self._usrp.get_rx_rate(channel))
        self._freq = float(self._usrp.get_rx_freq(channel))
        self._gain = float(self._usrp.get_rx_gain(channel))
        self._channel = channel
        self._timeout_s = timeout_s
        self._md = self._uhd.types.RXMetadata()
        self._buffer = np.zeros((1, max(int(self._streamer.get_max_num_samps()), 1)), dtype=np.complex64)
        self._streaming = False
        self._next_sample = 0
        self._t0: float | None = None
        self._overflow_pending = False
        self._pending = np.zeros(0, dtype=np.complex64)
        self.counters = {"overflow": 0, "timeout": 0, "late": 0, "dropped_samples": 0}
        self._args = args
        self._wire = wire_format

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
            "device_args": self._args,
            "gain_db": self._gain,
            "wire_format": self._wire,
            "channel": self._channel,
            "counters": dict(self.counters),
        }

    def start(self) -> None:
        cmd = self._uhd.types.StreamCMD(self._uhd.types.StreamMode.start_cont)
        cmd.stream_now = True
        self._streamer.issue_stream_cmd(cmd)
        self._streaming = True

    def stop(self) -> None:
        if self._streaming:
            self._streamer.issue_stream_cmd(self._uhd.types.StreamCMD(self._uhd.types.StreamMode.stop_cont))
            self._streaming = False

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
            self._t0 = t
        return int(round((t - self._t0) * self._rate))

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
            count = int(self._streamer.recv(self._buffer, self._md, self._timeout_s))
            code = self._md.error_code
            if code == codes.overflow:
                self.counters["overflow"] += 1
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
                self.start()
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
                    return Chunk(out[:got].copy(), start, overflow_before, timeout)
                start = index
                overflow_before = True
            take = min(count, n - got)
            out[got : got + take] = self._buffer[0, :take]
            got += take
            self._pending = self._buffer[0, take:count].copy()
        self._next_sample = start + got
        return Chunk(samples=out[:got].copy(), start_sample=start, overflow_before=overflow_before, timeout=timeout)

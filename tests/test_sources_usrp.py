"""UsrpSource: the real UHD module without a radio, and receive error handling on a scripted stand-in."""

from __future__ import annotations

import importlib.util
import types
from dataclasses import dataclass, field

import numpy as np
import pytest

from polo.errors import DeviceError
from polo.sdr.sources import UsrpSource


@pytest.mark.skipif(importlib.util.find_spec("uhd") is None, reason="UHD Python API (python3-uhd) not installed")
def test_real_uhd_without_radio_is_one_clear_line() -> None:
    with pytest.raises(DeviceError) as info:
        UsrpSource(args="type=b200,serial=NONEXISTENT")
    msg = str(info.value)
    assert "no USRP found" in msg and "uhd_find_devices" in msg and "\n" not in msg


def test_missing_uhd_module(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    real_import = builtins.__import__

    def no_uhd(name: str, *args: object, **kwargs: object) -> object:
        if name == "uhd":
            raise ImportError("No module named 'uhd'")
        return real_import(name, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(builtins, "__import__", no_uhd)
    with pytest.raises(DeviceError, match="python3-uhd"):
        UsrpSource()


class Code:
    none, overflow, timeout, late, bad_packet = range(5)


@dataclass
class TimeSpec:
    secs: float

    def get_real_secs(self) -> float:
        return self.secs


@dataclass
class Metadata:
    error_code: int = Code.none
    has_time_spec: bool = False
    time_spec: TimeSpec = field(default_factory=lambda: TimeSpec(0.0))

    def strerror(self) -> str:
        return "bad packet"


class Streamer:
    """Replays a script of (error code, first sample index, packet length)."""

    def __init__(self, script: list[tuple[int, int, int]], rate: float) -> None:
        self.script, self.rate, self.commands = list(script), rate, 0

    def get_max_num_samps(self) -> int:
        return 100

    def issue_stream_cmd(self, cmd: object) -> None:
        self.commands += 1

    def recv(self, buf: np.ndarray, md: Metadata, timeout: float) -> int:
        code, index, count = self.script.pop(0) if self.script else (Code.timeout, 0, 0)
        md.error_code = code
        md.has_time_spec = code == Code.none
        md.time_spec = TimeSpec(index / self.rate)
        buf[0, :count] = np.arange(index, index + count)
        return count if code == Code.none else 0


def fake_uhd(script: list[tuple[int, int, int]]) -> tuple[types.SimpleNamespace, Streamer]:
    streamer = Streamer(script, 1e6)

    class Usrp:
        def __init__(self, args: str) -> None:
            if args == "absent":
                raise RuntimeError("LookupError: KeyError: No devices found for ----->\nEmpty Device Address")

        def set_rx_rate(self, rate: float, ch: int) -> None: ...
        def set_rx_freq(self, tune: object, ch: int) -> None: ...
        def set_rx_gain(self, gain: float, ch: int) -> None: ...
        def get_rx_rate(self, ch: int) -> float: return 1e6
        def get_rx_freq(self, ch: int) -> float: return 915e6
        def get_rx_gain(self, ch: int) -> float: return 10.0
        def get_rx_stream(self, args: object) -> Streamer: return streamer

    class StreamArgs:
        def __init__(self, cpu: str, otw: str) -> None:
            self.cpu_format, self.otw_format, self.channels = cpu, otw, [0]

    class StreamCMD:
        def __init__(self, mode: str) -> None:
            self.mode, self.stream_now = mode, False

    uhd = types.SimpleNamespace(
        usrp=types.SimpleNamespace(MultiUSRP=Usrp, StreamArgs=StreamArgs),
        types=types.SimpleNamespace(
            RXMetadata=Metadata, RXMetadataErrorCode=Code, TuneRequest=lambda f: f, StreamCMD=StreamCMD,
            StreamMode=types.SimpleNamespace(start_cont="start", stop_cont="stop"),
        ),
    )
    return uhd, streamer


def test_overflow_timeout_late_are_counted_and_flagged() -> None:
    script = [
        (Code.none, 0, 100), (Code.none, 100, 100),
        (Code.overflow, 0, 0), (Code.none, 350, 100),      # 150 samples lost
        (Code.late, 0, 0), (Code.none, 450, 100),
        (Code.timeout, 0, 0),
    ]
    uhd, streamer = fake_uhd(script)
    src = UsrpSource(uhd=uhd)
    a = src.read(250)
    assert (a.start_sample, a.samples.size, a.overflow_before) == (0, 200, False)
    assert np.array_equal(a.samples.real, np.arange(200))
    b = src.read(200)
    assert (b.start_sample, b.overflow_before, b.timeout) == (350, True, False)
    assert np.array_equal(b.samples.real, np.arange(350, 550)[:200]) and b.samples.size == 200
    c = src.read(250)
    assert c.timeout and c.samples.size == 0
    assert src.counters == {"overflow": 1, "timeout": 1, "late": 1, "dropped_samples": 150}
    assert streamer.commands >= 2  # start, and again after the late command
    src.close()


def test_partial_packet_is_kept_for_the_next_read() -> None:
    uhd, _ = fake_uhd([(Code.none, 0, 100), (Code.none, 100, 100)])
    src = UsrpSource(uhd=uhd)
    first, second = src.read(30), src.read(100)
    assert np.array_equal(first.samples.real, np.arange(30))
    assert second.start_sample == 30 and np.array_equal(second.samples.real, np.arange(30, 130))


def test_fatal_error_and_absent_device() -> None:
    uhd, _ = fake_uhd([(Code.bad_packet, 0, 0)])
    with pytest.raises(DeviceError, match="receive failed: bad packet"):
        UsrpSource(uhd=uhd).read(10)
    with pytest.raises(DeviceError, match="no USRP found for device args 'absent'"):
        UsrpSource(args="absent", uhd=uhd)

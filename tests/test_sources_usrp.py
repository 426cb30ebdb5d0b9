"""UsrpSource: the real UHD module without a radio, and setup and receive handling on a scripted device.

Where python3-uhd is installed, the device tests run twice: once with a fully scripted module and once with
the real ``uhd.types`` (TuneRequest, TuneResult, SensorValue, TimeSpec, StreamCMD, RXMetadataErrorCode) and
the real ``uhd.usrp.StreamArgs`` / ``SubdevSpec``; only the device (MultiUSRP), its streamer and the receive
metadata are scripted.
"""

from __future__ import annotations

import argparse
import importlib.util
import types
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

import polo.sdr.sources.usrp as usrp_module
from polo.cli.usrp_args import add_usrp_arguments, usrp_config_from
from polo.errors import DeviceError, PoloError
from polo.sdr.sources import UsrpSource
from polo.sdr.sources.usrp import UsrpConfig, decimation_warning, level_hint

HAVE_UHD = importlib.util.find_spec("uhd") is not None
needs_uhd = pytest.mark.skipif(not HAVE_UHD, reason="UHD Python API (python3-uhd) not installed")
BACKENDS = [pytest.param(False, id="scripted"), pytest.param(True, id="real-uhd-types", marks=needs_uhd)]

Script = list[tuple[Any, ...]]  # (error code name, first sample index, packet length[, out_of_sequence])


class Code:
    """The scripted module's error codes; scripts name codes, so they replay on the real enum too."""

    none, overflow, timeout, late, bad_packet = "none", "overflow", "timeout", "late", "bad_packet"


@dataclass
class TimeSpec:
    secs: float

    def get_real_secs(self) -> float:
        return self.secs


@dataclass
class Metadata:
    """Scripted in both modes: the real rx_metadata's properties are read-only (only a real recv fills them)."""

    error_code: Any = Code.none
    out_of_sequence: bool = False
    has_time_spec: bool = False
    time_spec: Any = field(default_factory=lambda: TimeSpec(0.0))

    def strerror(self) -> str:
        return "bad packet"


def ramp(index: int, count: int) -> np.ndarray:
    return np.arange(index, index + count).astype(np.complex64)


class Streamer:
    """Replays a script of packets; then only timeouts."""

    def __init__(self, script: Script, rate: float, uhd_types: Any) -> None:
        self.script, self.rate, self.types = list(script), rate, uhd_types
        self.commands: list[Any] = []
        self.fill: Callable[[int, int], np.ndarray] = ramp

    def get_max_num_samps(self) -> int:
        return 100

    def issue_stream_cmd(self, cmd: object) -> None:
        self.commands.append(cmd)

    def recv(self, buf: np.ndarray, md: Metadata, timeout: float) -> int:
        name, index, count, *oos = self.script.pop(0) if self.script else (Code.timeout, 0, 0)
        md.error_code = getattr(self.types.RXMetadataErrorCode, name)
        md.out_of_sequence = bool(oos and oos[0])
        md.has_time_spec = name == Code.none
        md.time_spec = self.types.TimeSpec(index / self.rate)
        if name != Code.none:
            return 0
        buf[0, :count] = self.fill(index, count)
        return count


@dataclass
class Radio:
    """What the scripted device reports back (None: exactly what was asked) and the calls it received."""

    rate: float | None = None
    freq: float | None = None
    gain: float | None = None
    actual_rf: float | None = None
    master_clock: float = 100e6
    locked: bool = True
    sensors: tuple[str, ...] = ("lo_locked",)
    dc_offset_supported: bool = True
    info: dict[str, str] = field(default_factory=lambda: {
        "mboard_id": "N210r4", "mboard_serial": "F51234", "rx_id": "SBX (0x0054)", "rx_subdev_name": "SBXv3 RX",
        "rx_serial": "E1234", "rx_subdev_spec": "A:0", "rx_antenna": "RX2"})
    calls: list[tuple[str, Any]] = field(default_factory=list)


def device_class(radio: Radio, streamer: Streamer, uhd_types: Any) -> type:
    class Device:
        def __init__(self, args: str) -> None:
            if args == "absent":
                raise RuntimeError("LookupError: KeyError: No devices found for ----->\nEmpty Device Address")
            self.asked: dict[str, Any] = {}

        def _set(self, what: str, value: Any) -> None:
            radio.calls.append((what, value))
            self.asked[what] = value

        def set_rx_subdev_spec(self, spec: Any) -> None: self._set("subdev", spec)
        def set_rx_rate(self, rate: float, ch: int) -> None: self._set("rate", rate)
        def set_rx_antenna(self, ant: str, ch: int) -> None: self._set("antenna", ant)
        def set_rx_gain(self, gain: float, ch: int) -> None: self._set("gain", gain)

        def set_rx_freq(self, request: Any, ch: int) -> Any:
            self._set("freq", request)
            result = uhd_types.TuneResult()
            result.target_rf_freq = request.rf_freq
            result.actual_rf_freq = request.rf_freq if radio.actual_rf is None else radio.actual_rf
            result.target_dsp_freq = result.actual_dsp_freq = result.actual_rf_freq - request.target_freq
            return result

        def set_rx_dc_offset(self, enable: bool, ch: int) -> None:
            if not radio.dc_offset_supported:
                raise RuntimeError("LookupError: Path not found in tree: /mboards/0/rx_frontends/A/dc_offset/enable")
            self._set("dc_offset", enable)

        def get_rx_rate(self, ch: int) -> float: return radio.rate or self.asked["rate"]
        def get_rx_freq(self, ch: int) -> float: return radio.freq or self.asked["freq"].target_freq
        def get_rx_gain(self, ch: int) -> float: return radio.gain if radio.gain is not None else self.asked["gain"]
        def get_master_clock_rate(self) -> float: return radio.master_clock
        def get_rx_sensor_names(self, ch: int) -> list[str]: return list(radio.sensors)
        def get_rx_sensor(self, name: str, ch: int) -> Any:
            return uhd_types.SensorValue(name, radio.locked, "locked", "unlocked")
        def get_usrp_rx_info(self, ch: int) -> dict[str, str]: return radio.info
        def get_rx_stream(self, args: Any) -> Streamer:
            radio.calls.append(("stream", (args.otw_format, list(args.channels))))
            return streamer

    return Device


@dataclass
class TuneRequest:
    target_freq: float
    lo_off: float = 0.0

    @property
    def rf_freq(self) -> float:
        return self.target_freq + self.lo_off


@dataclass
class TuneResult:
    target_rf_freq: float = 0.0
    actual_rf_freq: float = 0.0
    target_dsp_freq: float = 0.0
    actual_dsp_freq: float = 0.0


@dataclass
class SensorValue:
    name: str
    value: bool
    true_text: str
    false_text: str

    def to_bool(self) -> bool:
        return self.value


class StreamArgs:
    def __init__(self, cpu: str, otw: str) -> None:
        self.cpu_format, self.otw_format, self.channels = cpu, otw, [0]


@dataclass
class SubdevSpec:
    spec: str

    def to_string(self) -> str:
        return self.spec


class StreamCMD:
    def __init__(self, mode: str) -> None:
        self.mode, self.stream_now = mode, False


def scripted_types() -> types.SimpleNamespace:
    return types.SimpleNamespace(
        RXMetadata=Metadata, RXMetadataErrorCode=Code, TuneRequest=TuneRequest, TuneResult=TuneResult,
        SensorValue=SensorValue, TimeSpec=TimeSpec, StreamCMD=StreamCMD,
        StreamMode=types.SimpleNamespace(start_cont="start", stop_cont="stop"),
    )


def make_uhd(script: Script, radio: Radio | None = None, *, real: bool = False
             ) -> tuple[types.SimpleNamespace, Streamer, Radio]:
    """A ``uhd`` stand-in: the real module's types when ``real``, scripted ones otherwise; a scripted device."""
    radio = radio if radio is not None else Radio()
    if real:
        import uhd

        uhd_types = types.SimpleNamespace(**{**vars(uhd.types), "RXMetadata": Metadata})
        usrp_ns = {"StreamArgs": uhd.usrp.StreamArgs, "SubdevSpec": uhd.usrp.SubdevSpec}
    else:
        uhd_types = scripted_types()
        usrp_ns = {"StreamArgs": StreamArgs, "SubdevSpec": SubdevSpec}
    streamer = Streamer(script, radio.rate or UsrpConfig().sample_rate_hz, uhd_types)
    usrp = types.SimpleNamespace(MultiUSRP=device_class(radio, streamer, uhd_types), **usrp_ns)
    return types.SimpleNamespace(usrp=usrp, types=uhd_types), streamer, radio


def fake_uhd(script: Script) -> tuple[types.SimpleNamespace, Streamer]:
    """The fully scripted module (no python3-uhd needed), for the CLI tests."""
    uhd, streamer, _ = make_uhd(script)
    return uhd, streamer


def test_real_uhd_without_radio_is_one_clear_line() -> None:
    if not HAVE_UHD:
        pytest.skip("UHD Python API (python3-uhd) not installed")
    with pytest.raises(DeviceError) as info:
        UsrpSource(UsrpConfig(args="type=b200,serial=NONEXISTENT"))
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


def test_defaults_are_an_even_decimation_with_lo_offset_and_no_auto_dc() -> None:
    cfg = UsrpConfig()
    assert (cfg.sample_rate_hz, cfg.lo_offset_hz, cfg.dc_offset_auto, cfg.wire_format) == (5e6, 1.25e6, False, "sc16")
    assert decimation_warning(100e6, cfg.sample_rate_hz) is None


@pytest.mark.parametrize("bad", [{"sample_rate_hz": float("nan")}, {"sample_rate_hz": 0.0},
                                 {"center_freq_hz": -1.0}, {"gain_db": float("inf")}, {"gain_db": -3.0},
                                 {"lo_offset_hz": float("nan")}, {"wire_format": "fc32"}, {"channel": -1},
                                 {"timeout_s": 0.0}])
def test_bad_settings_are_one_line(bad: dict[str, Any]) -> None:
    with pytest.raises(PoloError) as info:
        UsrpConfig(**bad)
    assert "\n" not in str(info.value)


def test_odd_and_non_integer_decimations_are_named() -> None:
    odd = decimation_warning(100e6, 4e6)
    assert odd is not None and "odd decimation (/25)" in odd and "5e6 or 3.125e6 or 25e6" in odd
    assert "not an integer decimation" in (decimation_warning(100e6, 3.3e6) or "")
    assert decimation_warning(100e6, 3.125e6) is None and decimation_warning(100e6, 25e6) is None


@pytest.mark.parametrize("real", BACKENDS)
def test_setup_order_tune_request_and_dc_offset_off(real: bool) -> None:
    uhd, _, radio = make_uhd([], real=real)
    src = UsrpSource(UsrpConfig(subdev="A:0", antenna="RX2", wire_format="sc8"), uhd=uhd)
    assert [what for what, _ in radio.calls] == ["subdev", "rate", "freq", "antenna", "gain", "dc_offset", "stream"]
    calls = dict(radio.calls)
    assert calls["subdev"].to_string() == "A:0"
    request = calls["freq"]
    assert (request.target_freq, request.rf_freq) == (922.5e6, 922.5e6 + 1.25e6)
    assert calls["dc_offset"] is False and calls["stream"] == ("sc8", [0])
    assert src.warnings == []
    assert (src.sample_rate_hz, src.center_freq_hz) == (5e6, 922.5e6)


@pytest.mark.parametrize("real", BACKENDS)
def test_coerced_rate_freq_gain_and_lo_are_reported(real: bool) -> None:
    radio = Radio(rate=100e6 / 33, freq=922.4e6, gain=31.5, actual_rf=922.5e6)
    uhd, _, _ = make_uhd([], radio, real=real)
    src = UsrpSource(UsrpConfig(sample_rate_hz=3e6, gain_db=40.0), uhd=uhd)
    text = "\n".join(src.warnings)
    assert len(src.warnings) == 5 and all("\n" not in w for w in src.warnings)
    assert "coerced the rate 3e6 -> 3.0303e6" in text and "odd decimation (/33)" in text
    assert "coerced the centre" in text and "coerced the gain 40 -> 31.5 dB" in text
    assert "the LO offset is 0 Hz, not 1.25e6 Hz" in text
    assert src.metadata["warnings"] == src.warnings and src.sample_rate_hz == 100e6 / 33


@pytest.mark.parametrize("real", BACKENDS)
def test_odd_decimation_alone_is_warned(real: bool) -> None:
    uhd, _, _ = make_uhd([], real=real)
    src = UsrpSource(UsrpConfig(sample_rate_hz=4e6), uhd=uhd)
    assert len(src.warnings) == 1 and "odd decimation (/25)" in src.warnings[0]


@pytest.mark.parametrize("real", BACKENDS)
def test_lo_that_never_locks_is_one_line(real: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(usrp_module, "LOCK_POLL_S", 0.0)
    uhd, _, _ = make_uhd([], Radio(locked=False), real=real)
    with pytest.raises(DeviceError) as info:
        UsrpSource(uhd=uhd)
    assert "LO did not lock at 923.75e6 Hz" in str(info.value) and "\n" not in str(info.value)
    uhd, _, _ = make_uhd([], Radio(locked=False, sensors=()), real=real)
    UsrpSource(uhd=uhd)  # no lo_locked sensor (e.g. BasicRX): nothing to wait for


@pytest.mark.parametrize("real", BACKENDS)
def test_dc_offset_on_a_frontend_without_it(real: bool) -> None:
    uhd, _, _ = make_uhd([], Radio(dc_offset_supported=False), real=real)
    assert UsrpSource(uhd=uhd).warnings == []
    src = UsrpSource(UsrpConfig(dc_offset_auto=True), uhd=uhd)
    assert src.metadata["dc_offset_auto"] is None and "cannot correct DC offset" in src.warnings[0]


@pytest.mark.parametrize("real", BACKENDS)
def test_metadata_describes_hardware_and_tune(real: bool) -> None:
    uhd, _, _ = make_uhd([], real=real)
    meta = UsrpSource(UsrpConfig(args="addr=192.168.10.2"), uhd=uhd).metadata
    assert meta["hw"] == "N210r4 serial F51234, SBX (0x0054) SBXv3 RX serial E1234, subdev A:0, antenna RX2"
    assert meta["tune"]["actual_rf_freq"] == 923.75e6 and meta["tune"]["actual_dsp_freq"] == 1.25e6
    assert (meta["device_args"], meta["lo_offset_hz"], meta["dc_offset_auto"]) == ("addr=192.168.10.2", 1.25e6, False)
    assert set(meta["counters"]) == {"overflow", "out_of_sequence", "timeout", "late", "dropped_samples",
                                     "clipped_samples"}


@pytest.mark.parametrize("real", BACKENDS)
def test_overflow_out_of_sequence_timeout_late_are_counted_and_flagged(real: bool) -> None:
    script = [
        (Code.none, 0, 100), (Code.none, 100, 100),
        (Code.overflow, 0, 0), (Code.none, 350, 100),      # 150 samples lost in the host
        (Code.late, 0, 0), (Code.none, 450, 100),
        (Code.overflow, 0, 0, True), (Code.none, 600, 100),  # 50 lost on the network
        (Code.timeout, 0, 0),
    ]
    uhd, streamer, _ = make_uhd(script, Radio(rate=1e6), real=real)
    src = UsrpSource(uhd=uhd)
    a = src.read(250)
    assert (a.start_sample, a.samples.size, a.overflow_before) == (0, 200, False)
    assert np.array_equal(a.samples.real, np.arange(200))
    b = src.read(200)
    assert (b.start_sample, b.overflow_before, b.timeout) == (350, True, False)
    assert np.array_equal(b.samples.real, np.arange(350, 550)[:200]) and b.samples.size == 200
    c = src.read(250)
    assert (c.start_sample, c.overflow_before, c.samples.size) == (600, True, 100) and c.timeout
    counters = dict(src.counters, clipped_samples=0)
    assert counters == {"overflow": 1, "out_of_sequence": 1, "timeout": 1, "late": 1, "dropped_samples": 200,
                        "clipped_samples": 0}
    assert len(streamer.commands) == 2  # start, and again after the late command
    src.close()


@pytest.mark.parametrize("real", BACKENDS)
def test_partial_packet_is_kept_for_the_next_read(real: bool) -> None:
    uhd, _, _ = make_uhd([(Code.none, 0, 100), (Code.none, 100, 100)], real=real)
    src = UsrpSource(uhd=uhd)
    first, second = src.read(30), src.read(100)
    assert np.array_equal(first.samples.real, np.arange(30))
    assert second.start_sample == 30 and np.array_equal(second.samples.real, np.arange(30, 130))


@pytest.mark.parametrize("real", BACKENDS)
def test_fatal_error_and_absent_device(real: bool) -> None:
    uhd, _, _ = make_uhd([(Code.bad_packet, 0, 0)], real=real)
    with pytest.raises(DeviceError, match="receive failed: bad packet"):
        UsrpSource(uhd=uhd).read(10)
    with pytest.raises(DeviceError, match="no USRP found for device args 'absent'"):
        UsrpSource(UsrpConfig(args="absent"), uhd=uhd)


@pytest.mark.parametrize("real", BACKENDS)
def test_stream_starts_once(real: bool) -> None:
    uhd, streamer, _ = make_uhd([(Code.none, 0, 100)] * 3, real=real)
    with UsrpSource(uhd=uhd) as src:
        src.start()
        src.read(50)
        src.read(50)
        assert len(streamer.commands) == 1 and streamer.commands[0].stream_now


@pytest.mark.parametrize("real", BACKENDS)
def test_stop_drains_so_a_restart_has_no_stale_samples(real: bool) -> None:
    script = [(Code.none, 0, 100), (Code.none, 100, 100), (Code.none, 200, 100), (Code.none, 300, 100)]
    uhd, streamer, _ = make_uhd(script, Radio(rate=1e6), real=real)
    src = UsrpSource(uhd=uhd)
    src.read(150)
    src.stop()
    assert streamer.script == [] and len(streamer.commands) == 2  # start, stop; in-flight packets drained
    streamer.script = [(Code.none, 90_000, 100)]  # the clock ran on while stopped
    chunk = src.read(100)
    assert len(streamer.commands) == 3
    assert (chunk.start_sample, chunk.overflow_before) == (150, True)  # a discontinuity, not dropped samples
    assert np.array_equal(chunk.samples.real, np.arange(90_000, 90_100)) and src.counters["dropped_samples"] == 0
    src.stop()
    src.stop()
    assert len(streamer.commands) == 4


@pytest.mark.parametrize("real", BACKENDS)
def test_clipping_is_counted_and_gives_a_gain_hint(real: bool) -> None:
    uhd, streamer, _ = make_uhd([(Code.none, i * 100, 100) for i in range(20)], Radio(rate=1e6), real=real)
    src = UsrpSource(uhd=uhd)

    def clipping(index: int, count: int) -> np.ndarray:
        x = np.full(count, 0.5 + 0.5j, dtype=np.complex64)
        x[::10] = 0.2 - 1.0j  # sc16 full scale on Q
        return x

    streamer.fill = clipping
    src.read(1000)
    assert src.counters["clipped_samples"] == 100
    hint = src.level_report()
    assert hint == "ADC clipping on 100 samples in the last 0.001 s: lower --gain by about 12 dB"
    assert src.level_report() is None  # nothing new since
    streamer.fill = lambda index, count: np.full(count, 0.001, dtype=np.complex64)
    src.read(1000)
    assert src.level_report() == "signal peak -60 dBFS in the last 0.001 s: raise --gain by about 48 dB"
    assert src.counters["clipped_samples"] == 100 and src.metadata["peak_dbfs"] == 0.0


def test_level_hint_is_quiet_at_a_good_level() -> None:
    assert level_hint(0, 1000, 0.3, 1e6) is None and level_hint(0, 0, 0.0, 1e6) is None
    assert "lower --gain by about 6 dB" in (level_hint(1, 1000, 1.0, 1e6) or "")


def test_cli_flags_build_the_config() -> None:
    parser = argparse.ArgumentParser()
    add_usrp_arguments(parser)
    assert usrp_config_from(parser.parse_args([]), UsrpConfig().center_freq_hz) == UsrpConfig()
    args = parser.parse_args(["--args", "addr=192.168.10.2", "--freq", "915e6", "--rate", "3.125e6", "--gain", "12",
                              "--ant", "TX/RX", "--subdev", "A:0", "--lo-offset=-2e6", "--wire-format", "sc8"])
    assert usrp_config_from(args, 922e6) == UsrpConfig(args="addr=192.168.10.2", center_freq_hz=915e6,
                                                sample_rate_hz=3.125e6, gain_db=12.0, antenna="TX/RX",
                                                subdev="A:0", lo_offset_hz=-2e6, wire_format="sc8")
    assert "even decimation" in parser.format_help()

"""`polo run --port ... --args ...`, the hardware path, end to end: the same command with UHD's Python API
replaced by a scripted device whose receive stream is the emulated world, and the board a LaunchPad-like
pseudo-terminal (the firmware's core). Everything between them is the code that runs on real hardware:
UsrpSource, the radio thread, the live session, the streaming receiver, the locator."""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_sources_usrp import Code, Metadata, Radio, make_uhd

import polo.sdr.sources.usrp as usrp_module
from polo.array import load_array
from polo.calibration.fileformat import save_calibration
from polo.cli.main import main
from polo.evaluation import prepare
from polo.link import constants as c
from polo.sdr.emulator.board import BoardClock, EmulatedBoard
from polo.sdr.emulator.live import EmulatedRadio, EmulatedWorld
from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
from polo.sdr.emulator.scene import make_scene
from polo.sdr.emulator.signal_chain import SignalChainConfig

ARRAY = load_array()
EPC = "E2000000000000000000000A"


class WorldStreamer:
    """A UHD receive streamer whose packets are the emulated radio's samples, time-stamped like an N210's."""

    def __init__(self, radio: EmulatedRadio, uhd_types: Any) -> None:
        self.radio, self.types, self.next, self.commands = radio, uhd_types, 0, []

    def get_max_num_samps(self) -> int:
        return 2000

    def issue_stream_cmd(self, cmd: object) -> None:
        self.commands.append(cmd)

    def recv(self, buf: np.ndarray, md: Metadata, timeout: float) -> int:
        chunk = self.radio.read(buf.shape[1])
        md.error_code = getattr(self.types.RXMetadataErrorCode, Code.none)
        md.out_of_sequence = False
        md.has_time_spec = True
        md.time_spec = self.types.TimeSpec(chunk.start_sample / self.radio.sample_rate_hz)
        buf[0, : chunk.samples.size] = chunk.samples
        return int(chunk.samples.size)


def test_polo_run_on_the_hardware_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    cal = tmp_path / "cal.npz"
    save_calibration(prepare(ARRAY, "outdoor", 0).calibration, cal)
    world = EmulatedWorld(make_scene("outdoor", seed=4))
    world.place_tag(EPC, (-0.9, 2.6, 0.0))
    chain = SignalChainConfig()
    with EmulatedBoard(BoardClock(ppm=chain.clock_ppm), pace_baud=0, driven=True) as board:
        radio = EmulatedRadio(ArrayPhysics.build(ARRAY, seed=UNIT_SEED), world, board, np.random.default_rng(4),
                              chain, realtime=False)
        uhd, _, device = make_uhd([], Radio())
        streamer = WorldStreamer(radio, uhd.types)
        uhd.usrp.MultiUSRP = _with_streamer(uhd.usrp.MultiUSRP, streamer)
        monkeypatch.setattr(usrp_module, "UsrpSource", functools.partial(usrp_module.UsrpSource, uhd=uhd))
        code = main(["run", "--port", board.port, "--args", "addr=192.168.10.2", "--rate", "4e6", "--freq", "922e6",
                     "--calibration", str(cal), "--epc", EPC, "--fixes", "12"])
        assert board.mode == c.Mode.STOPPED
    assert code == 0
    fixes = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(fixes) == 12 and all(f["epc"] == EPC and f["mode"] == "far" for f in fixes)
    truth = np.rad2deg(np.arctan2(-0.9, 2.6))
    # Outdoors the bearing is limited by the pipeline, not by a room's multipath (the localizers' own tests): a
    # hardware path that mis-times, drops or mixes up elements shows here as degrees, not tenths.
    assert np.median([abs(f["theta_deg"] - truth) for f in fixes]) < 0.5
    # The radio was set up as an N210 wants it, and the board left stopped.
    assert ("dc_offset", False) in device.calls and any(w == "freq" for w, _ in device.calls)
    assert [getattr(c, "mode", None) for c in streamer.commands][-1] == "stop"


def _with_streamer(device_cls: type, streamer: WorldStreamer) -> type:
    class Device(device_cls):  # type: ignore[misc, valid-type]
        def get_rx_stream(self, args: Any) -> WorldStreamer:
            super().get_rx_stream(args)
            return streamer

    return Device

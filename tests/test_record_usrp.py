"""`polo record --source usrp` against a scripted UHD: a radio that stops streaming ends the recording clearly."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest
from test_sources_usrp import Code, fake_uhd

import polo.sdr.sources as sources
from polo.cli.main import main


def test_a_radio_that_stops_streaming_is_reported(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    uhd, _ = fake_uhd([(Code.none, 0, 100), (Code.none, 100, 100)])  # then only timeouts
    monkeypatch.setattr(sources, "UsrpSource", functools.partial(sources.UsrpSource, uhd=uhd))
    code = main(["record", "--source", "usrp", "--out", str(tmp_path / "cap"), "--duration-s", "1"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "stopped delivering samples after 200" in err[-1]

"""Regression on a real over-the-air Gen2 capture (tests/data/README.md): `polo decode` and its decoders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from polo.cli.decode import decode_recording
from polo.cli.main import main
from polo.sdr.gen2.timing import t1_limits_s

CAPTURE = Path(__file__).parent / "data" / "gen2-capture" / "buettner-miller2-rn16.sigmf-meta"


@pytest.fixture(scope="module", params=[None, 4e6], ids=["800kSps", "4MSps"])
def decoded(request: pytest.FixtureRequest) -> dict:
    return decode_recording(str(CAPTURE), resample_hz=request.param)


def test_five_queries_with_good_crc5(decoded: dict) -> None:
    queries = [c for c in decoded["commands"] if c["type"] == "Query"]
    assert len(queries) == 5 == len(decoded["commands"])
    for q in queries:
        assert (q["crc_ok"], q["dr"], q["m"], q["trext"], q["q"]) == (True, 8, 2, True, 0)
        assert q["blf_hz"] == pytest.approx(40e3, rel=0.01)
        assert q["tari_us"] == pytest.approx(24.0, abs=0.5)


def test_rn16_after_each_query_at_t1(decoded: dict) -> None:
    replies = decoded["replies"]
    assert [r["kind"] for r in replies] == ["RN16"] * 5
    q = decoded["commands"][0]
    lo, hi = t1_limits_s(q["rtcal_us"] * 1e-6, q["blf_hz"])
    for r in replies:
        assert r["demodulators_agree"] is True
        assert r["crc_ok"] is None
        assert lo * 1e6 <= r["t1_us"] <= hi * 1e6
        assert r["t1_us"] == pytest.approx(250.0, abs=5.0)  # nominal T1 = max(RTcal, 10 Tpri) = 250 us
        assert r["quality"] > 0.95
        assert r["blf_hz"] == pytest.approx(40e3, rel=0.04)  # Gen2 FrT at DR = 8, TRcal = 200 us


def test_both_rates_decode_identical_rn16s() -> None:
    slow = decode_recording(str(CAPTURE))
    fast = decode_recording(str(CAPTURE), resample_hz=4e6)
    hexes = [r["hex"] for r in slow["replies"]]
    assert hexes == [r["hex"] for r in fast["replies"]]
    assert len(set(hexes)) == 5  # fresh random RN16 per Query
    starts = np.array([r["start"] for r in slow["replies"]]) * 5
    assert np.allclose(starts, [r["start"] for r in fast["replies"]], atol=10)


def test_cli_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["decode", str(CAPTURE), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"commands", "replies"} <= out.keys()
    assert out["replies"][0]["hex"] == "FD74"
    assert out["commands"][0]["type"] == "Query"


def test_cli_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["decode", str(tmp_path / "nothing.sigmf-meta")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not found" in err

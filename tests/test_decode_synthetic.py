"""`polo decode` on a synthetic recording: Query, RN16, ACK, EPC reply with Gen2 timing, CFO and noise."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from polo.cli.decode import decode_recording
from polo.sdr.gen2.commands import Ack, Command, Query, QueryRep
from polo.sdr.gen2.crc import bits_to_int, crc16, hex_to_bits, int_to_bits
from polo.sdr.gen2.pie import PieTiming, command_envelope
from polo.sdr.gen2.tag_encoding import reply_waveform
from polo.sdr.gen2.timing import t1_nominal_s
from polo.sdr.sources import SigmfWriter

FS = 4e6
EPC = "E28011606000020A1B2C3D4E"


def build(path: Path, m: int, blf: float, dr: float, cfo_hz: float, repeats: int = 1) -> int:
    rng = np.random.default_rng(m)
    timing = PieTiming(tari_s=12.5e-6, rtcal_s=31.25e-6, trcal_s=dr / blf)
    query = Query(dr=dr, m=m, trext=False, q=0)
    epc = hex_to_bits(EPC)
    body = np.concatenate([int_to_bits((epc.size // 16) << 11, 16), epc])
    epc_reply = np.concatenate([body, int_to_bits(crc16(body), 16)])
    rn16 = rng.integers(0, 2, 16).astype(np.uint8)
    env, tag = [np.ones(2000)], [np.zeros(2000)]

    def command(cmd: Command) -> None:
        e = command_envelope(cmd, timing=timing, sample_rate_hz=FS, depth=0.9)
        env.append(e)
        tag.append(np.zeros(e.size))

    def reply(bits: np.ndarray) -> None:
        gap = int(t1_nominal_s(timing.rtcal_s, blf) * FS)
        w = reply_waveform(bits, blf_hz=blf * 1.03, m=m, trext=False, sample_rate_hz=FS)
        env.append(np.ones(gap + w.size + 400))
        tag.append(np.concatenate([np.zeros(gap), w, np.zeros(400)]))

    for _ in range(repeats):
        command(query)
        reply(rn16)
        command(Ack(bits_to_int(rn16)))
        reply(epc_reply)
        command(QueryRep(0))
        env.append(np.ones(3000))
        tag.append(np.zeros(3000))
    e, t = np.concatenate(env), np.concatenate(tag)
    n = np.arange(e.size)
    cw = 0.8 * np.exp(1j * (0.3 + 2 * np.pi * cfo_hz * n / FS))
    x = cw * e + 0.03 * (0.6 - 0.8j) * t * np.exp(2j * np.pi * cfo_hz * n / FS)
    x += 0.004 * (rng.standard_normal(e.size) + 1j * rng.standard_normal(e.size))
    with SigmfWriter(path, sample_rate_hz=FS, center_freq_hz=922e6) as w:
        w.write(x)
    return bits_to_int(rn16)


@pytest.mark.parametrize("m,blf,dr", [(1, 320e3, 64 / 3), (4, 250e3, 64 / 3), (8, 160e3, 8.0)])
def test_decode_inventory(tmp_path: Path, m: int, blf: float, dr: float) -> None:
    rn16 = build(tmp_path / "inv", m, blf, dr, cfo_hz=1500.0)
    out = decode_recording(str(tmp_path / "inv"))
    assert [c["type"] for c in out["commands"]] == ["Query", "ACK", "QueryRep"]
    assert out["commands"][0]["crc_ok"] is True and out["commands"][0]["m"] == m
    assert out["commands"][1]["rn16"] == rn16
    kinds = [r["kind"] for r in out["replies"]]
    assert kinds == ["RN16", "EPC"]
    assert int(out["replies"][0]["hex"], 16) == rn16
    assert out["replies"][1]["crc_ok"] is True and out["replies"][1]["epc"] == EPC
    assert all(r["demodulators_agree"] for r in out["replies"])
    for r in out["replies"]:
        assert r["t1_us"] == pytest.approx(t1_nominal_s(31.25e-6, blf) * 1e6, abs=1.0)
        assert r["blf_hz"] == pytest.approx(blf * 1.03, rel=0.005)


def test_bench_decode_json(capsys: pytest.CaptureFixture[str]) -> None:
    from polo.cli.main import main

    assert main(["bench", "decode", "--json", "--seconds", "0.1", "--repeat", "1", "--snr-db", "10"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"msps", "seconds_per_signal_second", "decode_success", "reads"} <= out.keys()
    assert out["reads"] >= 10 and out["decode_success"] == 1.0


def test_no_query_needs_a_format(tmp_path: Path) -> None:
    from polo.errors import PoloError

    rng = np.random.default_rng(1)
    x = (1 + 0.01 * rng.standard_normal(20_000)).astype(np.complex64)
    with SigmfWriter(tmp_path / "cw", sample_rate_hz=FS, center_freq_hz=922e6) as w:
        w.write(x)
    with pytest.raises(PoloError, match="--blf-hz"):
        decode_recording(str(tmp_path / "cw"))
    out = decode_recording(str(tmp_path / "cw"), blf_hz=250e3, m=4)
    assert out["commands"] == [] and out["replies"] == [] and out["reply_format"]["m"] == 4


def test_chunked_decode_matches_whole(tmp_path: Path) -> None:
    """A recording decoded in small overlapping chunks gives the same commands and replies, once each."""
    build(tmp_path / "inv", 4, 250e3, 64 / 3, cfo_hz=800.0, repeats=8)
    whole = decode_recording(str(tmp_path / "inv"))
    assert len(whole["replies"]) == 16 and len(whole["commands"]) == 24
    for chunk in (15_000, 23_456):
        part = decode_recording(str(tmp_path / "inv"), chunk_samples=chunk)
        # levels (so edges, to a fraction of a sample) come from each chunk's own envelope
        assert np.allclose([c["start"] for c in part["commands"]], [c["start"] for c in whole["commands"]], atol=1)
        assert [c["bits"] for c in part["commands"]] == [c["bits"] for c in whole["commands"]]
        assert [(r["start"], r["hex"]) for r in part["replies"]] == [(r["start"], r["hex"]) for r in whole["replies"]]

"""polo record / replay round trip, a truncated recording refused, and the eval tce / bench rx commands."""

import json
import math
import os

import pytest

from polo.cli.main import main


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> str:
    path = str(tmp_path_factory.mktemp("rec") / "cap")
    assert main(["record", "--out", path, "--duration-s", "0.08", "--scene", "outdoor", "--range-m", "2"]) == 0
    return path


def test_record_metadata_describes_the_capture(recording: str) -> None:
    with open(recording + ".sigmf-meta") as fh:
        meta = json.load(fh)
    g = meta["global"]
    assert g["core:sample_rate"] == 4e6
    assert meta["captures"][0]["core:frequency"] == pytest.approx(922e6)
    assert len(g["polo:array_sha256"]) == 64
    assert g["polo:switch_config"]["count"] == 11 and g["polo:switch_config"]["marker"] is True
    assert g["polo:reply_format"] == {"blf_hz": 250e3, "m": 4, "trext": False}
    assert "polo:gain_db" in g


def test_replay_gives_snapshots(recording: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", recording, "--packets", "4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["problems"] == []
    assert len(out["snapshots"]) >= 3
    assert all(s["valid"] and len(s["h"]) == 11 for s in out["snapshots"])
    assert out["status"]["decode_success"] == 1.0


def test_truncated_recording_is_refused_in_one_line(recording: str, tmp_path, capsys) -> None:
    cut = str(tmp_path / "cut")
    for ext in (".sigmf-meta", ".sigmf-data"):
        with open(recording + ext, "rb") as src, open(cut + ext, "wb") as dst:
            data = src.read()
            dst.write(data if ext == ".sigmf-meta" else data[: len(data) * 2 // 3 // 8 * 8])
    assert os.path.getsize(cut + ".sigmf-data") < os.path.getsize(recording + ".sigmf-data")
    assert main(["replay", cut, "--packets", "4", "--json"]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert captured.out == "" and len(err) == 1 and "shorter than its metadata declares" in err[0]


def test_missing_recording_is_one_line_error(tmp_path, capsys) -> None:
    assert main(["replay", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not found" in err[0]


def test_eval_tce_and_bench_rx_keys(capsys) -> None:
    assert main(["eval", "tce", "--repeats", "2", "--directions-deg", "0", "--distance-m", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("phase_noise_rad", "angular_noise_deg", "decode_success", "n", "snr_db"):
        assert key in out
    assert out["n"] == 2 and out["decode_success"] > 0.9
    # Speed is `polo bench`'s to measure, not a test's: here what the report holds and how its parts agree, no
    # speed (a loaded machine stretches every wall-clock figure).
    assert main(["bench", "rx", "--seconds", "0.05", "--repeats", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["samples"] == 200_000 and out["used_replies"] > 0 and out["decode_success"] == 1.0
    speed_keys = ("msps", "realtime_factor", "capture_realtime_factor", "wall_s", "cpu_s", "cpu_s_per_s",
                  "cpu_realtime_factor", "capture_cpu_realtime_factor")
    assert all(math.isfinite(out[key]) for key in speed_keys) and out["repeats"] == 2
    stages = out["stage_ms_per_s"]
    assert {"carrier", "front_end", "reader_mask", "slot_alignment", "dc_iq", "decoder_input", "decoder",
            "tce"} <= set(stages)
    # The stages are disjoint parts of the run the wall time was taken over (the fastest), on the same clock.
    assert sum(stages.values()) <= 1e3 * out["wall_s"] / 0.05
    # The least CPU time of the runs is at most the fastest run's.
    assert out["cpu_s_per_s"] * 0.05 <= out["cpu_s"] * (1 + 1e-9)
    assert main(["bench", "rx", "--seconds", "0.05", "--sample-rate-hz", "25e6", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["sample_rate_hz"] == 25e6 and out["samples"] == 1_250_000
    assert out["used_replies"] > 0 and out["decode_success"] == 1.0


def test_decode_of_a_polo_recording_in_a_room_with_people(tmp_path, capsys) -> None:
    """A recording with the board switching, in the room (people walking move the carrier): polo decode goes
    through the receiver's front end, every RN16 is the one the reader ACKed (the reader's own decode), every
    EPC reply has a good CRC, both demodulators agree; polo replay gives snapshots from the whole capture."""
    path = str(tmp_path / "room")
    assert main(["record", "--out", path, "--duration-s", "0.2", "--scene", "room", "--seed", "3"]) == 0
    capsys.readouterr()
    assert main(["decode", path + ".sigmf-meta", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["front_end"] == "receiver"
    acks = [c for c in out["commands"] if c["type"] == "ACK"]
    rn16 = [r for r in out["replies"] if r["kind"] == "RN16"]
    epc = [r for r in out["replies"] if r["kind"] == "EPC"]
    assert len(acks) >= 40 and len(rn16) == len(acks) and len(epc) == len(acks)
    for ack in acks:
        before = [r for r in rn16 if r["start"] < ack["start"]]
        assert int(before[-1]["hex"], 16) == ack["rn16"]
    assert all(r["crc_ok"] for r in epc)
    assert all(r["demodulators_agree"] for r in out["replies"])
    assert main(["replay", path, "--json"]) == 0
    replay = json.loads(capsys.readouterr().out)
    assert len(replay["snapshots"]) >= len(epc) // 8 - 1 and all(s["valid"] for s in replay["snapshots"])

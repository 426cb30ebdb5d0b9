"""SigmfSource / SigmfWriter: round trip, chunking, overflow marks, truncated and corrupt recordings."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from polo.errors import RecordingError
from polo.sdr.sources import SampleSource, SigmfSource, SigmfWriter

CAPTURE = Path(__file__).parent / "data" / "gen2-capture" / "buettner-miller2-rn16.sigmf-meta"


def write(tmp_path: Path, n: int = 10_000) -> tuple[Path, np.ndarray]:
    rng = np.random.default_rng(0)
    x = (rng.standard_normal(n) + 1j * rng.standard_normal(n)).astype(np.complex64)
    base = tmp_path / "rec"
    with SigmfWriter(base, sample_rate_hz=4e6, center_freq_hz=922.5e6, extra_global={"polo:gain_db": 20.0}) as w:
        w.write(x[:4000])
        w.write(x[4000:], overflow_before=True)
    return base, x


def test_round_trip_chunks_and_overflow(tmp_path: Path) -> None:
    base, x = write(tmp_path)
    src = SigmfSource(base.with_suffix(".sigmf-meta"))
    assert isinstance(src, SampleSource)
    assert (src.sample_rate_hz, src.center_freq_hz, src.sample_count) == (4e6, 922.5e6, x.size)
    assert src.problems == [] and src.metadata["polo:gain_db"] == 20.0
    chunks = []
    while True:
        c = src.read(3000)
        chunks.append(c)
        if c.end_of_stream:
            break
    assert [c.start_sample for c in chunks] == [0, 3000, 4000, 7000]
    assert [c.overflow_before for c in chunks] == [False, False, True, False]
    assert np.array_equal(np.concatenate([c.samples for c in chunks]), x)
    assert src.read(10).samples.size == 0


def test_truncated_recording_is_refused_in_one_line(tmp_path: Path) -> None:
    base, _ = write(tmp_path)
    data = base.with_suffix(".sigmf-data")
    whole = data.read_bytes()
    data.write_bytes(whole[: 8 * 2500 + 3])
    with pytest.raises(RecordingError, match=r"not a whole number of cf32_le samples \(8 bytes each\)"):
        SigmfSource(base)
    data.write_bytes(whole[: 8 * 2500])
    with pytest.raises(RecordingError, match=r"shorter than its metadata declares \(2500 samples, polo:sample_count "
                                             r"10000\)"):
        SigmfSource(base)


def test_data_longer_than_declared_is_refused(tmp_path: Path) -> None:
    base, _ = write(tmp_path)
    with open(base.with_suffix(".sigmf-data"), "ab") as fh:
        fh.write(np.zeros(500, np.complex64).tobytes())
    with pytest.raises(RecordingError, match=r"longer than its metadata declares \(10500 samples"):
        SigmfSource(base)


def test_a_capture_beyond_the_data_is_a_shorter_file(tmp_path: Path) -> None:
    base, _ = write(tmp_path)
    meta_path = base.with_suffix(".sigmf-meta")
    meta = json.loads(meta_path.read_text())
    del meta["global"]["polo:sample_count"]    # a foreign recording: only its positions say how long it is
    meta["captures"].append({"core:sample_start": 12_000, "core:global_index": 12_000})
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(RecordingError, match="a capture at sample 12000, 10000 samples present"):
        SigmfSource(base)


def test_corrupt_data_is_flagged(tmp_path: Path) -> None:
    base, _ = write(tmp_path)
    data = base.with_suffix(".sigmf-data")
    raw = bytearray(data.read_bytes())
    raw[100] ^= 0xFF
    data.write_bytes(bytes(raw))
    assert SigmfSource(base).problems == ["corrupt or truncated: the data's SHA-512 does not match the metadata"]


def test_bad_metadata_and_missing_files(tmp_path: Path) -> None:
    base, _ = write(tmp_path)
    meta = base.with_suffix(".sigmf-meta")
    with pytest.raises(RecordingError, match="not found"):
        SigmfSource(tmp_path / "missing.sigmf-meta")
    meta.write_text('{"global": ')
    with pytest.raises(RecordingError, match="not valid SigMF"):
        SigmfSource(meta)
    bad_type = {"global": {"core:datatype": "ru8", "core:version": "1.0.0"}, "captures": [], "annotations": []}
    meta.write_text(json.dumps(bad_type))
    with pytest.raises(RecordingError, match="datatype"):
        SigmfSource(meta)
    base.with_suffix(".sigmf-data").unlink()
    with pytest.raises(RecordingError, match="beside"):
        SigmfSource(meta)


def test_ci16_recording(tmp_path: Path) -> None:
    raw = np.array([16384, -16384, 0, 32767], dtype="<i2")
    (tmp_path / "c.sigmf-data").write_bytes(raw.tobytes())
    meta = {"global": {"core:datatype": "ci16_le", "core:sample_rate": 1e6, "core:version": "1.0.0"},
            "captures": [{"core:sample_start": 0, "core:frequency": 915e6}], "annotations": []}
    (tmp_path / "c.sigmf-meta").write_text(json.dumps(meta))
    x = SigmfSource(tmp_path / "c.sigmf-meta").read_all()
    assert np.allclose(x, [0.5 - 0.5j, 0 + 32767 / 32768 * 1j])


def test_real_capture_metadata() -> None:
    src = SigmfSource(CAPTURE)
    assert src.sample_rate_hz == 800e3 and src.sample_count == 30_001 and src.problems == []
    assert "GPL-3.0" in src.metadata["core:license"]


def test_writer_leaves_nothing_on_error(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError):
        with SigmfWriter(tmp_path / "bad", sample_rate_hz=1e6, center_freq_hz=915e6) as w:
            w.write(np.zeros(10, np.complex64))
            raise RuntimeError("radio unplugged")
    assert list(tmp_path.iterdir()) == []


def reader_signal(sample_rate_hz: float, *, tari_s: float = 12.5e-6, seconds: float = 0.01,
                  seed: int = 0) -> np.ndarray:
    """A reader's carrier (a 3 kHz offset) with a PIE command every millisecond and a little noise, as an SDR
    at ``sample_rate_hz`` would record it: the truth the content checks never see."""
    from polo.sdr.gen2.pie import pie_envelope

    rng = np.random.default_rng(seed)
    n = int(seconds * sample_rate_hz)
    env = np.ones(n)
    period = int(1e-3 * sample_rate_hz)
    for at in range(period // 4, n - period, period):
        cmd = pie_envelope(rng.integers(0, 2, 22), tari_s=tari_s, rtcal_s=2.75 * tari_s, trcal_s=None,
                           sample_rate_hz=sample_rate_hz)
        env[at : at + cmd.size] = cmd
    t = np.arange(n) / sample_rate_hz
    noise = 1e-3 * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    return (0.3 * env * np.exp(2j * np.pi * 3e3 * t) + noise).astype(np.complex64)


def _declare(base: Path, **fields: object) -> None:
    meta_path = base.with_suffix(".sigmf-meta")
    meta = json.loads(meta_path.read_text())
    meta["global"].update(fields)
    meta_path.write_text(json.dumps(meta))


@pytest.mark.parametrize("declared", ["ci16_le", "ci8", "cf64_le"])
def test_a_datatype_the_content_contradicts_is_refused(tmp_path: Path, declared: str) -> None:
    base = tmp_path / "r"
    with SigmfWriter(base, sample_rate_hz=4e6, center_freq_hz=922e6) as w:
        w.write(reader_signal(4e6))
    _declare(base, **{"core:datatype": declared})
    with pytest.raises(RecordingError, match=f"read as {declared} the data changes .* than read as cf32_le"):
        SigmfSource(base)


def test_integers_declared_as_floats_are_refused(tmp_path: Path) -> None:
    x = reader_signal(2e6)
    raw = np.empty(2 * x.size, "<i2")
    raw[0::2], raw[1::2] = np.round(x.real * 30000), np.round(x.imag * 30000)
    (tmp_path / "i.sigmf-data").write_bytes(raw.tobytes())
    meta = {"global": {"core:datatype": "ci16_le", "core:sample_rate": 2e6, "core:version": "1.0.0"},
            "captures": [{"core:sample_start": 0, "core:frequency": 915e6}], "annotations": []}
    (tmp_path / "i.sigmf-meta").write_text(json.dumps(meta))
    assert SigmfSource(tmp_path / "i").sample_count == x.size       # read as what it is
    meta["global"]["core:datatype"] = "cf32_le"
    (tmp_path / "i.sigmf-meta").write_text(json.dumps(meta))
    with pytest.raises(RecordingError, match="read as cf32_le the data holds values that are not finite"):
        SigmfSource(tmp_path / "i")


@pytest.mark.parametrize(("true_hz", "declared_hz"), [(4e6, 2e6), (4e6, 12e6), (2e6, 2.3e6), (6e6, 5.5e6)])
def test_a_rate_the_reader_commands_contradict_is_refused(tmp_path: Path, true_hz: float, declared_hz: float) -> None:
    base = tmp_path / "r"
    with SigmfWriter(base, sample_rate_hz=declared_hz, center_freq_hz=922e6) as w:
        w.write(reader_signal(true_hz))
    with pytest.raises(RecordingError, match="commands say the sample rate is") as err:
        SigmfSource(base)
    said = float(str(err.value).split("sample rate is ")[1].split(" MS/s")[0]) * 1e6
    assert said == pytest.approx(true_hz, rel=0.01)


@pytest.mark.parametrize(("true_hz", "declared_hz", "tari_s"),
                         [(4e6, 4e6, 6.25e-6), (4e6, 4e6, 25e-6), (2e6, 2.06e6, 12.5e-6), (25e6, 25e6, 12.5e-6)])
def test_a_rate_within_gen2_tolerance_is_accepted(tmp_path: Path, true_hz: float, declared_hz: float,
                                                  tari_s: float) -> None:
    base = tmp_path / "r"
    with SigmfWriter(base, sample_rate_hz=declared_hz, center_freq_hz=922e6) as w:
        w.write(reader_signal(true_hz, tari_s=tari_s, seconds=0.005))
    assert SigmfSource(base).problems == []


def test_a_killed_recording_leaves_its_part_for_the_user(tmp_path: Path) -> None:
    base = tmp_path / "run"
    writer = SigmfWriter(base, sample_rate_hz=4e6, center_freq_hz=922e6)
    writer.write(np.ones(1000, np.complex64))
    with pytest.raises(RecordingError, match="another recording is writing"):
        SigmfWriter(base, sample_rate_hz=4e6, center_freq_hz=922e6)
    writer.discard()
    killed = ("import os, signal, numpy as np\n"
              "from polo.sdr.sources import SigmfWriter\n"
              f"w = SigmfWriter({str(base)!r}, sample_rate_hz=4e6, center_freq_hz=922e6)\n"
              "w.write(np.ones(1000, np.complex64)); w._fh.flush()\n"
              "os.kill(os.getpid(), signal.SIGKILL)\n")
    assert subprocess.run([sys.executable, "-c", killed], check=False).returncode == -signal.SIGKILL
    part = tmp_path / "run.sigmf-data.part"
    kept = part.read_bytes()
    with pytest.raises(RecordingError, match="holds 1000 samples of a recording that was killed"):
        SigmfWriter(base, sample_rate_hz=4e6, center_freq_hz=922e6)
    assert part.read_bytes() == kept and not (tmp_path / "run.sigmf-meta").exists()
    part.unlink()
    with SigmfWriter(base, sample_rate_hz=4e6, center_freq_hz=922e6) as w:
        w.write(np.ones(10, np.complex64))
    assert SigmfSource(base).sample_count == 10


def test_metadata_left_by_a_recording_killed_while_closing_is_named(tmp_path: Path) -> None:
    base, _ = write(tmp_path)
    (tmp_path / "rec.sigmf-meta").rename(tmp_path / "rec.sigmf-meta.part")
    with pytest.raises(RecordingError, match="rename it to rec.sigmf-meta"):
        SigmfWriter(base, sample_rate_hz=4e6, center_freq_hz=922e6)

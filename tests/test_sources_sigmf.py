"""SigmfSource / SigmfWriter: round trip, chunking, overflow marks, truncated and corrupt recordings."""

from __future__ import annotations

import json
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


def test_truncated_recording_is_reported_and_read(tmp_path: Path) -> None:
    base, x = write(tmp_path)
    data = base.with_suffix(".sigmf-data")
    data.write_bytes(data.read_bytes()[: 8 * 2500 + 3])
    src = SigmfSource(base)
    assert src.sample_count == 2500
    assert any("partial last sample" in p for p in src.problems)
    assert any("2500 of 10000" in p for p in src.problems)
    assert any("SHA-512" in p for p in src.problems)
    assert np.array_equal(src.read_all(), x[:2500])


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

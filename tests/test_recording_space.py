"""Recordings that would not fit, and names that must not collide: refused first, or stopped with the data kept."""

import json
import os
import shutil
from collections import namedtuple

import numpy as np
import pytest

from polo.cli.main import main
from polo.errors import RecordingError
from polo.sdr.sources import SigmfSource, SigmfWriter, recording_paths, sigmf_io

Usage = namedtuple("Usage", "total used free")


def test_numbered_names_are_distinct_recordings(tmp_path) -> None:
    one, two = (recording_paths(tmp_path / f"run.{k}") for k in (1, 2))
    assert one != two and one[0].name == "run.1.sigmf-meta"
    assert recording_paths(tmp_path / "run.sigmf-data") == recording_paths(tmp_path / "run")


def test_a_recording_its_disk_cannot_hold_is_refused_before_it_starts(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(shutil, "disk_usage", lambda _: Usage(10**9, 0, 10**6))
    with pytest.raises(RecordingError, match="free some space"):
        SigmfWriter(tmp_path / "r", sample_rate_hz=1e6, center_freq_hz=915e6, expected_samples=10**6)
    assert list(tmp_path.iterdir()) == []


def test_a_disk_that_fills_up_stops_the_recording_and_keeps_it(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(sigmf_io, "_DISK_CHECK_BYTES", 8 * 1000)
    free = iter([10**9, 10**9, 10**3])
    monkeypatch.setattr(shutil, "disk_usage", lambda _: Usage(10**9, 0, next(free)))
    chunk = (np.arange(1000) * (1 + 1j)).astype(np.complex64)
    with pytest.raises(sigmf_io.DiskFullError, match="keeps its first 2000 samples"):
        with SigmfWriter(tmp_path / "r", sample_rate_hz=1e6, center_freq_hz=915e6) as writer:
            for _ in range(5):
                writer.write(chunk)
    kept = SigmfSource(tmp_path / "r")
    assert kept.sample_count == 2000 and not kept.problems
    np.testing.assert_array_equal(kept.read_all(), np.tile(chunk, 2))


def test_an_emulated_recording_longer_than_memory_allows_points_to_the_streaming_path(tmp_path, capsys) -> None:
    assert main(["record", "--out", str(tmp_path / "r"), "--duration-s", "1e9"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "polo run --emulated" in err
    assert list(tmp_path.iterdir()) == []


@pytest.fixture()
def good(tmp_path) -> str:
    path = str(tmp_path / "good")
    with SigmfWriter(path, sample_rate_hz=1e6, center_freq_hz=915e6) as writer:
        writer.write(np.ones(100, np.complex64))
    return path


@pytest.mark.parametrize("spoil, message", [
    (lambda meta, data: data.write_bytes(b""), "is empty: the recording holds no samples"),
    (lambda meta, data: (meta.unlink(), meta.mkdir()), "metadata .* is a folder, not a file"),
    (lambda meta, data: (data.unlink(), data.mkdir()), "data .* is a folder, not a file"),
    (lambda meta, data: (meta.unlink(), os.mkfifo(meta)), "not a regular file"),
    (lambda meta, data: data.unlink(), "data .* not found: it must sit beside"),
], ids=["empty-data", "meta-folder", "data-folder", "meta-fifo", "no-data"])
def test_each_wrong_kind_of_file_gets_its_own_message(good, spoil, message) -> None:
    spoil(*recording_paths(good))
    with pytest.raises(RecordingError, match=message):
        SigmfSource(good)


def test_a_killed_recording_at_the_path_is_refused_before_the_rendering(tmp_path, capsys) -> None:
    part = tmp_path / "r.sigmf-data.part"
    part.write_bytes(np.ones(300, np.complex64).tobytes())
    assert main(["record", "--out", str(tmp_path / "r"), "--duration-s", "0.01"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds 300 samples of a recording that was killed" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.sigmf-data.part"]
    assert part.read_bytes() == np.ones(300, np.complex64).tobytes()


def test_ctrl_c_before_the_first_sample_leaves_an_older_recording(good) -> None:
    before = {p: open(p, "rb").read() for p in (good + ".sigmf-meta", good + ".sigmf-data")}
    with pytest.raises(KeyboardInterrupt):
        with SigmfWriter(good, sample_rate_hz=1e6, center_freq_hz=915e6):
            raise KeyboardInterrupt
    assert {p: open(p, "rb").read() for p in before} == before
    assert sorted(os.listdir(os.path.dirname(good))) == ["good.sigmf-data", "good.sigmf-meta"]


def test_ctrl_c_between_a_chunks_write_and_its_count_keeps_a_valid_recording(tmp_path) -> None:
    """Ctrl-C can land after a chunk's bytes reached the file and before the writer counted them (seen in `polo
    run --record`): the kept recording is cut to what was counted, its hash and annotations agree."""
    chunk = (np.arange(1000) * (1 + 1j)).astype(np.complex64)
    with pytest.raises(KeyboardInterrupt):
        with SigmfWriter(tmp_path / "r", sample_rate_hz=1e6, center_freq_hz=915e6) as writer:
            writer.write(chunk)
            writer.annotate(500, 10, "tag EPC")
            writer._fh.write(chunk[:300].tobytes() + b"\x01\x02")     # the uncounted part of the next chunk
            writer.annotate(1200, 10, "tag EPC")                      # about samples that are not kept
            raise KeyboardInterrupt
    kept = SigmfSource(tmp_path / "r")
    assert kept.sample_count == 1000 and kept.problems == []
    np.testing.assert_array_equal(kept.read_all(), chunk)
    assert [a["core:sample_start"] for a in json.loads((tmp_path / "r.sigmf-meta").read_text())["annotations"]] == [500]

"""kill -9 leftovers and half-written outputs: what an interrupted write leaves is found and said (and removed
once stale), and a figure replaces an old one only whole."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from polo.cli.common import plot_folder
from polo.errors import PoloError
from polo.output import STALE_AFTER_S, check_output_path, clean_interrupted_writes, interrupted_writes


def _killed_while_writing(path: Path, data: bytes) -> None:
    """A process killed (SIGKILL) inside `write_atomically`, after its temporary is written, before the rename."""
    script = ("import os, signal\n"
              "from polo.calibration import fileformat\n"
              "os.replace = lambda *a: os.kill(os.getpid(), signal.SIGKILL)\n"
              f"fileformat.write_atomically({str(path)!r}, {data!r})\n")
    assert subprocess.run([sys.executable, "-c", script], check=False).returncode == -signal.SIGKILL


def test_a_killed_calibration_write_is_found_and_said(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cal.npz"
    out.write_bytes(b"the finished calibration")
    _killed_while_writing(out, b"half of a new one")
    [tmp] = interrupted_writes(out)
    assert tmp.name.startswith(".cal.npz.") and tmp.suffix == ".tmp"
    assert check_output_path(out) == out
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and tmp.name in err[0] and "interrupted write of cal.npz" in err[0]
    assert tmp.exists(), "a fresh temporary may be another run's write in progress: it is left"
    assert out.read_bytes() == b"the finished calibration"


def test_a_stale_temporary_is_removed_and_the_finished_file_kept(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cal.npz"
    out.write_bytes(b"the finished calibration")
    _killed_while_writing(out, b"half of a new one")
    [tmp] = interrupted_writes(out)
    later = tmp.stat().st_mtime + STALE_AFTER_S + 1.0
    assert clean_interrupted_writes(out, now_s=later) == [tmp]
    assert not tmp.exists() and out.read_bytes() == b"the finished calibration"
    assert "removed it" in capsys.readouterr().err
    assert interrupted_writes(out) == []


def test_other_files_beside_the_output_are_not_temporaries(tmp_path: Path) -> None:
    out = tmp_path / "cal.npz"
    for name in ("cal.npz.bak", ".other.npz.1234.tmp", "cal.tmp", ".cal.npz"):
        (tmp_path / name).write_bytes(b"x")
    assert interrupted_writes(out) == []


def test_an_output_that_is_a_device_is_refused(tmp_path: Path) -> None:
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(PoloError, match="not a regular file"):
        check_output_path(fifo)


def test_a_figure_replaces_an_old_one_only_whole(tmp_path: Path) -> None:
    import numpy as np

    from polo.plots import error_cdf, pyplot, save_figure

    path = tmp_path / "cdf.png"
    path.write_bytes(b"an older figure")
    error_cdf(path, {"ours": np.array([1.0, 2.0, 3.0])}, "error (deg)", "far")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    old = path.read_bytes()
    fig, _ = pyplot().subplots()

    def interrupted(*_args: object, **_kwargs: object) -> None:
        raise KeyboardInterrupt

    fig.savefig = interrupted
    with pytest.raises(KeyboardInterrupt):
        save_figure(fig, path)
    assert path.read_bytes() == old and sorted(p.name for p in tmp_path.iterdir()) == ["cdf.png"]


def test_a_figure_takes_the_format_its_name_asks_for(tmp_path: Path) -> None:
    from polo.plots import pyplot, save_figure

    fig, ax = pyplot().subplots()
    ax.plot([0, 1], [1, 0])
    assert save_figure(fig, tmp_path / "f.svg").read_text().lstrip().startswith("<?xml")


def test_a_plot_folder_is_checked_before_the_work(tmp_path: Path) -> None:
    (tmp_path / "taken").write_text("a file")
    with pytest.raises(argparse.ArgumentTypeError, match="is a file, not a folder"):
        plot_folder(str(tmp_path / "taken"))
    with pytest.raises(argparse.ArgumentTypeError, match="is a file, so folder"):
        plot_folder(str(tmp_path / "taken" / "figs"))
    assert plot_folder(str(tmp_path / "new" / "figs")) == str(tmp_path / "new" / "figs")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"], "nothing is made before the work"
    from polo.plots import pyplot, save_figure

    fig, _ = pyplot().subplots()
    assert save_figure(fig, tmp_path / "new" / "figs" / "f.png").is_file()


def test_what_a_killed_run_streamed_is_not_overwritten(tmp_path: Path) -> None:
    partial = tmp_path / "run.mcap.partial"
    partial.write_bytes(b"messages of a killed run")
    with pytest.raises(PoloError, match="mcap recover"):
        check_output_path(tmp_path / "run.mcap")
    assert partial.read_bytes() == b"messages of a killed run"


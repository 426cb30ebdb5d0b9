"""``polo calibrate`` as a user runs it: the guided flow, steps, resume, plan CSV, check, plot, one-line errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from polo.cli.main import main


def test_steps_resume_check_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cal = tmp_path / "cal.npz"
    opts = ["--out", str(cal), "--packets", "8", "--channel-level"]
    assert main(["calibrate", "plan", "--plan-only", str(tmp_path / "plan.csv")]) == 0
    assert (tmp_path / "plan.csv").read_text().count("\n") == 695
    assert main(["calibrate", "far", *opts]) == 2
    assert "measure the CCC reference first" in capsys.readouterr().err
    assert not (tmp_path / "cal.npz.journal.jsonl").exists()
    assert main(["calibrate", "ccc", *opts]) == 0
    assert main(["calibrate", "far", *opts]) == 0
    assert main(["calibrate", "finish", *opts]) == 2
    assert "incomplete" in capsys.readouterr().err
    assert main(["calibrate", *opts, "--resume"]) == 0
    err = capsys.readouterr().err
    assert "152 of 694 placements already measured" in err and "summary: 694 placements" in err
    assert main(["calibrate", "check", str(cal), "--points", "3", "--json"]) == 0
    assert '"near_mean_phase_residual_deg"' in capsys.readouterr().out
    assert main(["calibrate", "plot", str(cal), "--out", str(tmp_path / "fig")]) == 0
    assert sorted(p.name for p in (tmp_path / "fig").iterdir()) == ["equivalent_spacing.png", "phase_deviation.png"]


def test_journal_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cal = tmp_path / "cal.npz"
    journal = tmp_path / "cal.npz.journal.jsonl"
    opts = ["--out", str(cal), "--packets", "8", "--channel-level"]
    assert main(["calibrate", "ccc", *opts]) == 0
    capsys.readouterr()
    assert main(["calibrate", *opts]) == 2  # an unfinished journal is not overwritten
    assert "--resume" in capsys.readouterr().err
    assert main(["calibrate", *opts, "--resume", "--array", "strong-coupling"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "was made with array" in err
    journal.write_bytes(journal.read_bytes().replace(b'"kind": "placement"', b'"kind": "placement', 1))
    damaged = journal.read_bytes()
    assert main(["calibrate", *opts, "--resume"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "damaged at line 2" in err
    assert journal.read_bytes() == damaged
    assert main(["calibrate", "--live", "--out", str(tmp_path / "live.npz")]) == 2
    assert "--live needs the board's serial port" in capsys.readouterr().err

"""The ``polo`` command as a user runs it: JSON interfaces, one-line errors, calibration files, demo."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from polo.cli.main import main

POLO = [sys.executable, "-m", "polo.cli.main"]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*POLO, *args], capture_output=True, text=True, timeout=600)


def test_eval_far_json_has_the_interface_keys() -> None:
    out = run("eval", "far", "--scene", "room", "--points", "8", "--seed", "3", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    for key in ("n", "mean_error_deg", "p90_error_deg", "max_error_deg", "arraytrack_mean_error_deg",
                "arraytrack_max_error_deg", "angular_noise_deg", "angular_crb_deg"):
        assert key in report, key
    assert report["n"] == 8


def test_eval_near_json_and_plots(tmp_path: Path) -> None:
    out = run("eval", "near", "--scene", "outdoor", "--points", "6", "--seed", "2", "--json", "--plot", str(tmp_path))
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    for key in ("n", "mean_error_m", "p90_error_m", "rfly_mean_error_m", "near_far_accuracy"):
        assert key in report, key
    assert {p.name for p in tmp_path.iterdir()} == {"near_error_cdf.png", "similarity_map.png"}


def test_calibration_file_round_trip_through_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cal = tmp_path / "cal.npz"
    assert main(["calibrate", "--out", str(cal), "--packets", "16"]) == 0
    assert main(["eval", "far", "--scene", "outdoor", "--points", "4", "--calibration", str(cal), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["n"] == 4
    # The same file refused for another array, in one line, exit code 2.
    assert main(["eval", "far", "--points", "4", "--calibration", str(cal), "--array", "strong-coupling"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "made for array" in err[0]


@pytest.mark.parametrize(
    "args, message",
    [
        (["eval", "far", "--array", "/nonexistent.toml"], "not found"),
        (["eval", "far", "--scene", "moon"], "unknown scene"),
        (["eval", "near", "--calibration", "/nonexistent.npz"], "polo calibrate"),
    ],
)
def test_user_errors_are_one_line(args: list[str], message: str) -> None:
    out = run(*args)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in out.stderr


def test_corrupt_calibration_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    out = run("eval", "far", "--calibration", str(bad))
    assert out.returncode == 2 and "corrupt or truncated" in out.stderr


def test_other_array_definition_works_end_to_end(tmp_path: Path) -> None:
    from polo import hw

    text = hw.array_path("default").read_text()
    text = text.replace("count = 11", "count = 8").replace("spacing_m = 0.08", "spacing_m = 0.09")
    text = text.replace('name = "polo-11x8cm"', 'name = "eight"')
    path = tmp_path / "eight.toml"
    path.write_text(text)
    out = run("eval", "far", "--scene", "outdoor", "--points", "6", "--array", str(path), "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["array"] == "eight" and report["mean_error_deg"] < 10.0


def test_demo_locates_and_approaches_the_object() -> None:
    """The demo's live fixes are within a few degrees of the truth it prints beside them, and the approach ends
    with the array centre within 10 cm of the object (the errors are computed here from the printed truth)."""
    out = run("demo", "--fixes", "4")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    head = next(ln for ln in lines if ln.startswith("object "))
    truth_deg = float(head.split(":")[1].split("deg")[0])
    fixes = [ln.split() for ln in lines[: lines.index(next(ln for ln in lines if ln.startswith("approach:")))]
             if ln.split()[:1] in (["1"], ["2"], ["3"], ["4"])]
    assert len(fixes) == 4 and all(f[2] == "far" for f in fixes)
    # One object in one room: its error is that room's multipath bias at that spot (2.6-3.0 deg with 50 ms blocks,
    # under 3 with 15 ms), not noise; the room's far error is 4.1 deg mean over 10 rooms x 40 objects.
    assert all(abs(float(f[3]) - truth_deg) < 5.0 for f in fixes)
    final = lines[-1]
    assert final.startswith("reached:") and float(final.split()[3]) < 10.0

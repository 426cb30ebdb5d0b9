"""`polo run --ros2 --bag` and `polo replay --bag` / `polo replay FILE.mcap` on the emulator: the JSON Lines stay
what they were, the bag holds the same fixes, a bad bag path is refused before the run starts.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

pytest.importorskip("mcap_ros2")

from polo.cli.main import main  # noqa: E402


def test_unwritable_bag_is_refused_before_the_run_starts(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--emulated", "room", "--fast", "--duration-s", "0.5",
                 "--bag", str(tmp_path / "no" / "run.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"polo: error: folder {tmp_path / 'no'} does not exist; create it or choose another path"]


def test_run_and_replay_bags_hold_the_json_lines(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from polo.array import load_array
    from polo.calibration.fileformat import save_calibration
    from polo.evaluation import prepare
    from polo.ros2.bag import read_bag

    cal = tmp_path / "cal.npz"
    save_calibration(prepare(load_array(), "outdoor", 0).calibration, cal)
    record, live_bag, replay_bag = tmp_path / "live", tmp_path / "live.mcap", tmp_path / "replay.mcap"
    domain = str(20 + (os.getpid() * 7 + 11) % 200)
    assert main(["run", "--emulated", "room", "--fast", "--duration-s", "0.6", "--calibration", str(cal),
                 "--record", str(record), "--bag", str(live_bag), "--mount", "0.2,0,0.4,-90",
                 "--ros2", "--ros2-interface", "127.0.0.1", "--ros2-domain", domain]) == 0
    live = capsys.readouterr().out.splitlines()
    assert len(live) >= 5
    contents = read_bag(live_bag)
    assert contents.fixes == [json.loads(line) for line in live]
    assert contents.mount is not None and contents.mount["child"] == "polo_array"

    assert main(["replay", str(record), "--calibration", str(cal), "--bag", str(replay_bag)]) == 0
    assert capsys.readouterr().out.splitlines() == live
    assert read_bag(replay_bag).fixes == contents.fixes
    assert main(["replay", str(live_bag)]) == 0
    assert capsys.readouterr().out.splitlines() == live

"""The bring-up CLI (polo board ..., polo flash, polo bench link)."""

from __future__ import annotations

import json
import shutil

from polo.cli.main import main


def test_board_status_json_on_the_emulated_board(capsys):
    assert main(["board", "status", "--port", "emulated", "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["mode"] == "running" and status["config"]["slot_us"] == 50


def test_board_version_and_configure(capsys):
    assert main(["board", "version", "--port", "emulated"]) == 0
    assert "protocol v1" in capsys.readouterr().out
    assert main(["board", "configure", "--port", "emulated", "--slot-us", "60", "--order", "2,1,3",
                 "--count", "3"]) == 0
    assert "3 elements, 60 us" in capsys.readouterr().out
    assert main(["board", "configure", "--port", "emulated", "--guard-us", "12", "--marker", "--save"]) == 0
    assert "11 elements, 50 us slots, frame 650 us" in capsys.readouterr().out


def test_board_errors_are_one_line(capsys):
    assert main(["board", "hold", "3", "--port", "/dev/ttyPOLO-missing"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "cannot open serial port" in err
    assert main(["board", "configure", "--port", "emulated", "--slot-us", "5", "--count", "3"]) == 2
    assert "slot 5 us" in capsys.readouterr().err


def test_flash_without_a_launchpad_says_so_in_one_line(capsys):
    assert shutil.which("mspdebug"), "bootstrap installs mspdebug"
    assert main(["flash"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no LaunchPad found" in err


def test_flash_with_a_missing_elf(capsys, tmp_path):
    assert main(["flash", "--elf", str(tmp_path / "nope.elf")]) == 2
    assert "no such ELF" in capsys.readouterr().err


def test_bench_link_json(capsys):
    assert main(["bench", "link", "--json", "--count", "3"]) == 0
    result = json.loads(capsys.readouterr().out)
    # A paced link cannot answer faster than its bytes take on the wire at 9600 baud, whatever the machine's load.
    assert result["paced_9600"]["status_round_trip_ms_median"] >= result["wire_time_ms_status"] > 0
    assert result["paced_9600"]["retries"] == 0


def test_bench_firmware_json(capsys):
    assert main(["bench", "firmware", "--json", "--steps", "100000"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["flash_bytes"] <= 4096 and result["ram_bytes"] <= 128
    assert abs(result["fitted_slot_cycles"] - 800) < 0.05 and result["edge_jitter_cycles_max"] <= 8


def test_flash_with_platformio_missing_is_a_clear_error(capsys, monkeypatch):
    import polo.cli.flash as flash

    monkeypatch.setattr(flash.shutil, "which", lambda name: None)
    assert main(["flash", "--tool", "pio"]) == 2
    assert "PlatformIO is not installed" in capsys.readouterr().err

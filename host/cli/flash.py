"""``polo flash``: build the firmware if needed and flash a LaunchPad (mspdebug rf2500 or PlatformIO)."""

from __future__ import annotations

import argparse
import shutil
import subprocess
from pathlib import Path

from polo.cli.main import CommandTree
from polo.errors import DeviceError, PoloError
from polo.link._firmware import firmware_build

NO_BOARD_MARKERS = ("unable to find a device", "no devices found", "could not find", "no device")


def flash_with_mspdebug(elf: Path, driver: str = "rf2500", timeout_s: float = 120.0) -> str:
    """Program ``elf`` with ``mspdebug DRIVER "prog ELF"``; returns mspdebug's output."""
    exe = shutil.which("mspdebug")
    if exe is None:
        raise DeviceError("mspdebug is not installed: apt-get install mspdebug (or use --tool pio)")
    try:
        proc = subprocess.run([exe, driver, f"prog {elf}"], capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise DeviceError(f"mspdebug {driver} did not finish in {timeout_s:.0f} s: unplug and replug the LaunchPad")
    output = proc.stdout + proc.stderr
    if proc.returncode != 0:
        lowered = output.lower()
        if any(marker in lowered for marker in NO_BOARD_MARKERS):
            raise DeviceError(
                f"no LaunchPad found (mspdebug {driver}: no USB device 0451:f432): plug in the MSP-EXP430G2"
                " and check the USB cable and permissions (udev rule)"
            )
        last = [line for line in output.strip().splitlines() if line.strip()][-1:] or ["no output"]
        raise DeviceError(f"mspdebug {driver} failed: {last[0]}")
    return output


def flash_with_platformio(firmware_dir: Path) -> None:
    exe = shutil.which("pio") or shutil.which("platformio")
    if exe is None:
        raise DeviceError("PlatformIO is not installed: pip install 'polo-locator[flash]' (or use --tool mspdebug)")
    proc = subprocess.run([exe, "run", "-d", str(firmware_dir), "-t", "upload"], capture_output=True, text=True)
    if proc.returncode != 0:
        output = (proc.stdout + proc.stderr).strip().splitlines()
        raise DeviceError(f"PlatformIO upload failed: {output[-1] if output else 'no output'}")


def _flash(args: argparse.Namespace) -> int:
    build = firmware_build()
    if args.tool == "pio":
        flash_with_platformio(build.SOURCE_DIR)
        print("flash: PlatformIO upload done")
        return 0
    if args.elf is not None:
        elf = Path(args.elf)
        if not elf.is_file():
            raise PoloError(f"{elf}: no such ELF file; omit --elf to build the firmware")
    else:
        image = build.cross_build()
        print(f"flash: built {image.elf_path} ({image.summary()})")
        elf = image.elf_path
    flash_with_mspdebug(elf, args.driver)
    print(f"flash: programmed {elf} with mspdebug {args.driver}")
    return 0


def register(tree: CommandTree) -> None:
    parser = tree.top.add_parser("flash", help="build and flash the firmware onto a LaunchPad")
    parser.add_argument("--tool", choices=("mspdebug", "pio"), default="mspdebug",
                        help="mspdebug (offline zig build, default) or PlatformIO's build and upload")
    parser.add_argument("--driver", default="rf2500", help="mspdebug driver (rf2500 = LaunchPad eZ-FET lite)")
    parser.add_argument("--elf", default=None, help="flash this ELF instead of building")
    parser.set_defaults(handler=_flash)

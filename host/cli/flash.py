"""``polo flash``: build the firmware if needed and flash a LaunchPad (mspdebug rf2500 or PlatformIO);
``polo bench firmware``: flash/RAM use and the slot timing of the real ELF in mspdebug's simulator."""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
from pathlib import Path
from typing import TYPE_CHECKING

from polo.cli.common import positive_int
from polo.cli.main import CommandTree
from polo.errors import DeviceError, PoloError
from polo.firmware import build as firmware_build
from polo.firmware import sim as firmware_sim

if TYPE_CHECKING:
    from polo.firmware.sim import SimTrace

NO_BOARD_MARKERS = ("unable to find a device", "no devices found", "could not find", "no device")


def flash_with_mspdebug(elf: Path, driver: str = "rf2500", timeout_s: float = 120.0) -> str:
    """Program ``elf`` with ``mspdebug DRIVER "prog ELF"``; returns mspdebug's output."""
    exe = shutil.which("mspdebug")
    if exe is None:
        raise DeviceError("mspdebug is not installed: apt-get install mspdebug (or use --tool pio)")
    try:
        proc = subprocess.run([exe, driver, f"prog {elf}"], capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise DeviceError(
            f"mspdebug {driver} did not finish in {timeout_s:.0f} s: unplug and replug the LaunchPad"
        ) from None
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
    build = firmware_build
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


def slot_timing(trace: SimTrace, slot_cycles: int) -> dict:
    """Slot edges of a trace against the ideal grid of ``slot_cycles`` (MCLK cycles)."""
    import numpy as np

    edges, _, _ = trace.slot_edges()
    k = np.arange(len(edges))
    residual = edges - (edges[0] + slot_cycles * k)
    jitter = residual - np.median(residual)
    return {
        "slot_edges": int(len(edges)),
        "mean_slot_cycles": float((edges[-1] - edges[0]) / (len(edges) - 1)),
        "fitted_slot_cycles": float(np.polyfit(k, edges.astype(float), 1)[0]),
        "edge_jitter_cycles_max": float(np.max(np.abs(jitter))),
    }


def _bench_firmware(args: argparse.Namespace) -> int:
    from polo.link import constants as c

    image = firmware_build.cross_build()
    trace = firmware_sim.run(image.elf_path, steps=args.steps)
    result = {
        "flash_bytes": image.flash_bytes,
        "ram_bytes": image.ram_bytes,
        "ideal_slot_cycles": c.DEFAULT_SLOT_US * c.TICKS_PER_US,
        **slot_timing(trace, c.DEFAULT_SLOT_US * c.TICKS_PER_US),
    }
    print(json.dumps(result) if args.json else "\n".join(f"{k}: {v}" for k, v in result.items()))
    return 0


def register(tree: CommandTree) -> None:
    parser = tree.top.add_parser("flash", help="build and flash the firmware onto a LaunchPad")
    parser.add_argument("--tool", choices=("mspdebug", "pio"), default="mspdebug",
                        help="mspdebug (offline zig build, default) or PlatformIO's build and upload")
    parser.add_argument("--driver", default="rf2500",
                        help="mspdebug driver (rf2500: the MSP-EXP430G2 LaunchPad's on-board debugger, USB 0451:f432)")
    parser.add_argument("--elf", default=None, help="flash this ELF instead of building")
    parser.set_defaults(handler=_flash)

    bench = tree.bench.add_parser("firmware", help="flash/RAM use and slot timing of the ELF in mspdebug sim")
    bench.add_argument("--json", action="store_true", help="one JSON object on stdout")
    bench.add_argument("--steps", type=positive_int, default=400_000, help="simulated instructions")
    bench.set_defaults(handler=_bench_firmware)

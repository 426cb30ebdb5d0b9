"""Builds of the firmware: the MSP430 ELF (offline, zig cc + Debian msp430mcu), the portable core as a
host shared library (for the emulated board) and the native fuzz driver.

Outputs go to a cache keyed by the hash of the sources and the command, so an installed wheel
compiles once on first use. ``python -m polo.firmware.build`` cross-builds and prints flash/RAM use.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import struct
import subprocess
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from polo.errors import PoloError

SOURCE_DIR = Path(__file__).resolve().parent
CORE_SOURCES = ("core/polo_codec.c", "core/polo_seq.c", "core/polo_proto.c")
CORE_HEADERS = ("core/polo_core.h", "core/polo_codec.h", "core/polo_hal.h", "core/polo_protocol.h",
                "core/polo_pinmap.h")
MSP430_SOURCES = ("msp430/hal_msp430.c", "msp430/startup.c")
LINKER_SCRIPT = "msp430/link.ld"
HOST_SOURCES = ("host/polo_host.c",)
FUZZ_SOURCES = ("host/fuzz.c",)
MSP430_INCLUDE = Path("/usr/msp430/include")
MSP430_LDSCRIPTS = Path("/usr/msp430/lib/ldscripts/msp430g2553")
FLASH_TOTAL_BYTES = 16 * 1024
RAM_TOTAL_BYTES = 512
WARNINGS = ("-Wall", "-Wextra", "-Werror")


class FirmwareBuildError(PoloError):
    """A firmware build cannot run or failed."""


@dataclass(frozen=True)
class FirmwareImage:
    """The cross-built ELF and its memory use (flash = .text + .rodata + .data + vectors)."""

    elf_path: Path
    flash_bytes: int
    ram_bytes: int

    def summary(self) -> str:
        return (
            f"flash {self.flash_bytes} B of {FLASH_TOTAL_BYTES} B, RAM {self.ram_bytes} B of {RAM_TOTAL_BYTES} B"
            " (.data + .bss; the stack takes the rest)"
        )


def cache_dir() -> Path:
    """``$POLO_CACHE_DIR``, else ``$XDG_CACHE_HOME/polo``, else ``~/.cache/polo``."""
    if os.environ.get("POLO_CACHE_DIR"):
        return Path(os.environ["POLO_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "polo"


def _digest(files: tuple[str, ...], command: list[str]) -> str:
    h = hashlib.sha256()
    for name in files:
        h.update(name.encode() + b"\0" + (SOURCE_DIR / name).read_bytes() + b"\0")
    h.update("\0".join(command).encode())
    return h.hexdigest()[:16]


def _cached(kind: str, files: tuple[str, ...], command: list[str], output_name: str,
            run: Callable[[Path], None]) -> Path:
    """Path of the cached output; builds it into a temp dir and moves it in atomically when missing."""
    target_dir = cache_dir() / kind / _digest(files, command)
    target = target_dir / output_name
    if target.exists():
        return target
    target_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target_dir) as tmp:
        built = Path(tmp) / output_name
        run(built)
        os.replace(built, target)
    return target


def _run(command: list[str], cwd: Path | None, what: str) -> None:
    try:
        proc = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=300)
    except FileNotFoundError:
        raise FirmwareBuildError(f"{what}: '{command[0]}' not found; install it (see firmware/README.md)") from None
    if proc.returncode != 0:
        detail = (proc.stderr or proc.stdout).strip().splitlines()
        raise FirmwareBuildError(f"{what} failed: {detail[0] if detail else 'no output'} (see firmware/README.md)")


def check_generated() -> None:
    """The committed headers must match hw/ (they are generated from it): refuse a stale pin map."""
    from polo.hw import codegen

    definition = codegen.load()
    expected = {
        "core/polo_protocol.h": codegen.protocol_header(definition),
        "core/polo_pinmap.h": codegen.pinmap_header(definition),
    }
    for name, text in expected.items():
        if (SOURCE_DIR / name).read_text() != text:
            raise FirmwareBuildError(f"firmware/{name} is stale against hw/: run python hw/codegen.py")


def host_compiler() -> str:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise FirmwareBuildError("no C compiler for the emulated board: install gcc (apt-get install gcc)")
    return cc


def host_library() -> Path:
    """The portable core + host HAL as a shared library for ctypes (built once per source hash)."""
    cc = host_compiler()
    files = CORE_SOURCES + CORE_HEADERS + HOST_SOURCES
    flags = ["-std=c99", "-O2", "-fPIC", "-shared", *WARNINGS, f"-I{SOURCE_DIR / 'core'}"]

    def run(out: Path) -> None:
        _run([cc, *flags, *(str(SOURCE_DIR / f) for f in CORE_SOURCES + HOST_SOURCES), "-o", str(out)],
             None, "host build of the firmware core")

    return _cached("host", files, [cc, *flags], "libpolo_core.so", run)


def fuzz_binary() -> Path:
    """The native fuzz driver, with AddressSanitizer and UndefinedBehaviorSanitizer."""
    cc = host_compiler()
    files = CORE_SOURCES + CORE_HEADERS + HOST_SOURCES + FUZZ_SOURCES
    flags = ["-std=c99", "-O1", "-g", "-fsanitize=address,undefined", "-fno-sanitize-recover=all", *WARNINGS,
             f"-I{SOURCE_DIR / 'core'}"]

    def run(out: Path) -> None:
        sources = (str(SOURCE_DIR / f) for f in CORE_SOURCES + HOST_SOURCES + FUZZ_SOURCES)
        _run([cc, *flags, *sources, "-o", str(out)], None, "fuzz driver build")

    return _cached("fuzz", files, [cc, *flags], "polo_fuzz", run)


def _zig() -> list[str]:
    try:
        import ziglang  # noqa: F401
    except ImportError:
        raise FirmwareBuildError(
            "the offline MSP430 build needs ziglang: pip install 'polo-locator[dev]' (or build with PlatformIO)"
        ) from None
    return [sys.executable, "-m", "ziglang", "cc"]


def cross_build() -> FirmwareImage:
    """The MSP430G2553 ELF (with symbols, for mspdebug), from the committed, checked sources."""
    check_generated()
    if not (MSP430_INCLUDE / "msp430g2553.h").exists():
        raise FirmwareBuildError("no MSP430 device headers: apt-get install msp430mcu")
    zig = _zig()
    flags = ["-target", "msp430-freestanding-none", f"-I{MSP430_INCLUDE}", f"-I{SOURCE_DIR / 'core'}", "-Os", "-g",
             "-std=c99", "-nostdlib", "-ffreestanding", "-fno-unwind-tables", "-fno-asynchronous-unwind-tables",
             *WARNINGS]
    files = CORE_SOURCES + CORE_HEADERS + MSP430_SOURCES + (LINKER_SCRIPT,)

    def run(out: Path) -> None:
        sources = [str(SOURCE_DIR / f) for f in CORE_SOURCES + MSP430_SOURCES]
        # lld resolves the script's `INCLUDE periph.x` (register symbols) from the working directory.
        _run([*zig, *flags, *sources, "-T", str(SOURCE_DIR / LINKER_SCRIPT), "-o", str(out)], MSP430_LDSCRIPTS,
             "MSP430 cross build")

    elf = _cached("msp430", files, [*zig[1:], *flags], "polo.elf", run)
    flash, ram = elf_memory_use(elf)
    return FirmwareImage(elf_path=elf, flash_bytes=flash, ram_bytes=ram)


def _sections(path: Path) -> list[tuple[str, int, int, int]]:
    """(name, type, flags, size) of every section of a little-endian ELF32 file."""
    data = path.read_bytes()
    if data[:4] != b"\x7fELF" or data[4] != 1:
        raise FirmwareBuildError(f"{path}: not an ELF32 file")
    shoff, = struct.unpack_from("<I", data, 0x20)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x2E)
    headers = [struct.unpack_from("<IIIIIIIIII", data, shoff + i * shentsize) for i in range(shnum)]
    strtab_off = headers[shstrndx][4]

    def name(offset: int) -> str:
        end = data.index(b"\0", strtab_off + offset)
        return data[strtab_off + offset:end].decode()

    return [(name(h[0]), h[1], h[2], h[5]) for h in headers]


def elf_memory_use(path: Path) -> tuple[int, int]:
    """(flash bytes, RAM bytes) of the ELF: allocated sections by where they live."""
    sht_nobits, shf_alloc, shf_write = 8, 0x2, 0x1
    flash = ram = 0
    for name, kind, flags, size in _sections(path):
        if not flags & shf_alloc:
            continue
        if name == ".data":
            flash += size
            ram += size
        elif kind == sht_nobits or flags & shf_write:
            ram += size
        else:
            flash += size
    return flash, ram


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Cross-build the MSP430G2553 firmware offline (zig cc).")
    parser.parse_args(argv)
    try:
        image = cross_build()
    except PoloError as exc:
        print(f"firmware: error: {exc}", file=sys.stderr)
        return 2
    print(image.elf_path)
    print(image.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Runs the cross-built ELF in ``mspdebug sim`` (simulated CPU, GPIO P1/P2, Timer_A, IO tracer) and
parses the trace: every port write and UART transmit with its MCLK cycle count.

The simulator has no USCI: received bytes go through the firmware's seam ``polo_seam_rx``
(``mw polo_seam_rx 0x01 BYTE``), and transmits are seen as writes to UCA0TXBUF once the harness
presets UCA0TXIFG in IFG2.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from polo.errors import PoloError

P1OUT, P2OUT, UCA0TXBUF, IFG2 = 0x21, 0x29, 0x67, 0x03
UCA0TXIFG = 0x02
_EVENT = re.compile(r"^\s*(\d+): write\.b => 0x([0-9a-f]{4}) 0x([0-9a-f]{2})\s*$")
_DEVICES = [
    "simio add gpio p1",
    "simio add gpio p2",
    "simio config p2 base 0x28",
    "simio add timer t0",
    "simio config t0 irq0 9",  # CCR0 -> TIMER0_A0 vector (0xFFF2, index 9)
]


class SimulatorError(PoloError):
    """mspdebug's simulator is missing or failed."""


@dataclass(frozen=True)
class SimTrace:
    """Byte writes seen by the tracer: cycle (MCLK), address, value; shape (K,) each."""

    cycle: np.ndarray
    address: np.ndarray
    value: np.ndarray

    def port_edges(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cycle of every write to P1OUT or P2OUT and both ports' levels right after it."""
        mask = (self.address == P1OUT) | (self.address == P2OUT)
        cycles = self.cycle[mask]
        p1 = np.zeros(len(cycles), dtype=np.uint8)
        p2 = np.zeros(len(cycles), dtype=np.uint8)
        last = {P1OUT: 0, P2OUT: 0}
        for k, (addr, val) in enumerate(zip(self.address[mask], self.value[mask], strict=True)):
            last[int(addr)] = int(val)
            p1[k], p2[k] = last[P1OUT], last[P2OUT]
        return cycles, p1, p2

    def slot_edges(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One row per ISR edge: cycle of its P2OUT write and both ports' levels after its P1OUT write.

        ports_init() writes P1OUT then P2OUT once; after that the slot ISR writes P2OUT then P1OUT.
        """
        cycles, p1, p2 = self.port_edges()
        ports = self.address[(self.address == P1OUT) | (self.address == P2OUT)]
        pair_end = np.flatnonzero(ports[2:] == P1OUT) + 2
        return cycles[pair_end - 1], p1[pair_end], p2[pair_end]

    def transmitted(self) -> bytes:
        return bytes(int(v) for v in self.value[self.address == UCA0TXBUF])


def run(elf: Path, steps: int, *, rx: bytes = b"", warmup_steps: int = 3000, steps_per_byte: int = 300,
        tracer_events: int = 200_000, timeout_s: float = 120.0) -> SimTrace:
    """Reset, run ``warmup_steps`` instructions, feed ``rx`` through the seam, then ``steps`` more."""
    exe = shutil.which("mspdebug")
    if exe is None:
        raise SimulatorError("mspdebug is not installed: apt-get install mspdebug")
    commands = [*_DEVICES, f"simio add tracer tr {tracer_events}", f"prog {elf}", f"step {warmup_steps}"]
    if rx:
        commands.append(f"mw {IFG2:#06x} {UCA0TXIFG:#04x}")
        for byte in rx:
            commands += [f"mw polo_seam_rx 0x01 {byte:#04x}", f"step {steps_per_byte}"]
    commands += [f"step {steps}", "simio info tr"]
    try:
        proc = subprocess.run([exe, "sim", *commands], capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise SimulatorError(f"mspdebug sim did not finish in {timeout_s:.0f} s") from None
    if proc.returncode != 0:
        raise SimulatorError(f"mspdebug sim failed: {(proc.stderr or proc.stdout).strip().splitlines()[-1:]}")
    rows = [m.groups() for m in map(_EVENT.match, proc.stdout.splitlines()) if m]
    data = np.array([(int(c), int(a, 16), int(v, 16)) for c, a, v in rows], dtype=np.int64).reshape(-1, 3)
    return SimTrace(cycle=data[:, 0], address=data[:, 1], value=data[:, 2])

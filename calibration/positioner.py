"""Who puts the tag at the next position: a person at the terminal, a user's command driving a turntable or a
motorised stage, or nobody (the emulator is told the position).

The ``--positioner CMD`` contract (:class:`CommandPositioner`): for every placement, ``CMD`` is run with the
placement appended as arguments ``STEP INDEX X_M Y_M Z_M`` (world frame: x along the array, y broadside,
metres) and in the environment as ``POLO_STEP``, ``POLO_INDEX``, ``POLO_X_M``, ``POLO_Y_M``, ``POLO_Z_M``,
plus ``POLO_THETA_DEG`` and ``POLO_DISTANCE_M`` (far placements) or ``POLO_NEAR_X_M`` and ``POLO_NEAR_Y_M``
(near placements, the paper's frame of Fig. 11b). It must return once the tag is at rest there, with exit
status 0; any other status, or running longer than the timeout, stops the calibration with the journal intact.
A rig that rotates the array instead of moving the tag reads ``POLO_THETA_DEG`` and turns the array by its
negative.
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from typing import Protocol, TextIO

from polo.calibration.plan import Placement
from polo.errors import CalibrationError, DeviceError


class Positioner(Protocol):
    """Puts the tag at a placement and returns when it is there."""

    def move_to(self, placement: Placement, total: int) -> None:
        ...


class AutomaticPositioner:
    """The emulator: the meter is told the position, nothing has to move."""

    def move_to(self, placement: Placement, total: int) -> None:
        return None


class OperatorPositioner:
    """A person places the tag; one prompt per placement, Enter when done (streams injectable for tests)."""

    def __init__(self, stdin: TextIO | None = None, stdout: TextIO | None = None) -> None:
        self.stdin = stdin or sys.stdin
        self.stdout = stdout or sys.stderr

    def move_to(self, placement: Placement, total: int) -> None:
        what = {"ccc": "CCC reference", "far": "far arc", "near": "near grid",
                "nearfar": f"near/far training ({placement.role})"}[placement.step]
        self.stdout.write(f"[{placement.index + 1}/{total}] {what}: place the tag at {placement.describe()}; "
                          "Enter when done\n")
        self.stdout.flush()
        if not self.stdin.readline():
            raise CalibrationError(f"no answer from the operator at placement {placement.index + 1}; the journal "
                                   "keeps what was measured, continue with --resume")


class CommandPositioner:
    """Runs the user's ``--positioner CMD`` hook for every placement (contract in the module docstring)."""

    def __init__(self, command: str, timeout_s: float = 120.0) -> None:
        self.argv = shlex.split(command)
        if not self.argv:
            raise CalibrationError("--positioner needs a command")
        self.timeout_s = timeout_s

    def move_to(self, placement: Placement, total: int) -> None:
        x, y, z = (f"{v:.4f}" for v in placement.position_m)
        env = dict(os.environ, POLO_STEP=placement.step, POLO_INDEX=str(placement.index), POLO_X_M=x, POLO_Y_M=y,
                   POLO_Z_M=z, POLO_TOTAL=str(total))
        if placement.theta_deg is not None:
            env.update(POLO_THETA_DEG=f"{placement.theta_deg:.3f}", POLO_DISTANCE_M=f"{placement.distance_m:.4f}")
        else:
            env.update(POLO_NEAR_X_M=f"{placement.near_x_m:.4f}", POLO_NEAR_Y_M=f"{placement.near_y_m:.4f}")
        argv = [*self.argv, placement.step, str(placement.index), x, y, z]
        name = self.argv[0]
        try:
            done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=self.timeout_s, check=False)
        except FileNotFoundError:
            raise DeviceError(f"positioner command '{name}' not found; check --positioner") from None
        except PermissionError:
            raise DeviceError(f"positioner command '{name}' is not executable; check --positioner") from None
        except subprocess.TimeoutExpired:
            raise DeviceError(f"positioner '{name}' did not finish placement {placement.index + 1} within "
                              f"{self.timeout_s:g} s; check the rig, then continue with --resume") from None
        if done.returncode != 0:
            tail = (done.stderr or done.stdout).strip().splitlines()
            said = f": {tail[-1]}" if tail else ""
            raise DeviceError(f"positioner '{name}' failed at placement {placement.index + 1} (exit status "
                              f"{done.returncode}{said}); check the rig, then continue with --resume")

"""Pieces shared by the command modules: JSON output, array and calibration options, argument types (output
paths and status lines are `polo.output`'s)."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from polo.array import ArrayDefinition, load_array
from polo.calibration.fileformat import load_calibration
from polo.calibration.model import Calibration
from polo.errors import PoloError
from polo.output import check_output_folder


@contextmanager
def deferred_interrupt() -> Iterator[threading.Event]:
    """Ctrl-C as a request to stop: SIGINT sets the event the work polls, so it stops between two steps with
    nothing in hand lost (a KeyboardInterrupt can land between taking an item off a queue and keeping it), and the
    interrupt is raised when the block ends (exit 130 as before). A second Ctrl-C interrupts at once."""
    requested = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield requested
        return

    def request(_signum: int, _frame: object) -> None:
        if requested.is_set():
            raise KeyboardInterrupt
        requested.set()

    previous = signal.signal(signal.SIGINT, request)
    try:
        yield requested
    finally:
        signal.signal(signal.SIGINT, previous)
    if requested.is_set():
        raise KeyboardInterrupt


def emit_json(obj: dict) -> None:
    """The one JSON object a ``--json`` command prints on stdout."""
    json.dump(obj, sys.stdout, indent=2, sort_keys=False)
    sys.stdout.write("\n")
    sys.stdout.flush()


def emit_report(report: dict, as_json: bool, keys: list[str] | None = None) -> None:
    """A command's result: the JSON object with ``--json``, else a ``key: value`` table (of ``keys``)."""
    if as_json:
        emit_json(report)
        return
    for key in keys if keys is not None else list(report):
        value = report[key]
        print(f"{key:>28}: {value:.4g}" if isinstance(value, float) else f"{key:>28}: {value}")


def array_from(args: argparse.Namespace) -> ArrayDefinition:
    return load_array(args.array)


def calibration_from(args: argparse.Namespace, array: ArrayDefinition) -> Calibration | None:
    path = getattr(args, "calibration", None)
    return None if path is None else load_calibration(path, array)


def add_calibration_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--calibration", metavar="FILE", default=None,
                        help="calibration file (default: calibrate on the emulated outdoor scene first)")


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a whole number") from None


def positive_int(text: str) -> int:
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be at least 1")
    return value


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"'{text}' is not a finite number; give e.g. 1.5")
    return value


def finite_float(text: str) -> float:
    """An argparse type: any finite number (NaN and infinity refused)."""
    return _float(text)


def positive_float(text: str) -> float:
    """An argparse type: a finite number above zero (durations, rates, distances)."""
    value = _float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text} must be above zero")
    return value


def non_negative_float(text: str) -> float:
    """An argparse type: a finite number of zero or more."""
    value = _float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text} must not be negative")
    return value


# The shortest capture a duration may ask for: below it not one reader command fits (a Query alone is ~1 ms).
MIN_DURATION_S = 1e-3


def duration_s(text: str) -> float:
    """An argparse type: a finite duration in seconds, at least :data:`MIN_DURATION_S`."""
    value = _float(text)
    if value < MIN_DURATION_S:
        raise argparse.ArgumentTypeError(f"{text} s is too short; give at least {MIN_DURATION_S:g} s")
    return value


def non_negative_int(text: str) -> int:
    """An argparse type: a whole number of zero or more (seeds, states, guards)."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} must not be negative")
    return value


def element_order(text: str) -> str:
    """An argparse type: comma-separated element numbers (1, 2, ...), e.g. ``1,3,2``; returned as given."""
    parts = [p.strip() for p in text.split(",")]
    if not all(p.isdigit() and int(p) >= 1 for p in parts):
        raise argparse.ArgumentTypeError(f"'{text}' must be comma-separated element numbers from 1, e.g. 1,3,2")
    return text


def finite_floats(text: str) -> str:
    """An argparse type: comma-separated finite numbers (e.g. ``-50,0,50`` or an ``X,Y`` pair); returned as
    given, for the command to split."""
    for part in filter(str.strip, text.split(",")):
        try:
            _float(part)
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(f"'{text}' holds {part.strip()!r}: give comma-separated finite numbers, "
                                             "e.g. 1.1,3.4") from None
    return text


def plot_folder(text: str) -> str:
    """An argparse type: a folder for figures (``--plot DIR``), checked before any work, so a file in its place
    or a folder that cannot be made or written is refused at once, not after the computation."""
    try:
        check_output_folder(text)
    except PoloError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text

"""Pieces shared by the command modules: JSON output, progress lines, array and calibration options."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from polo.array import ArrayDefinition, load_array
from polo.calibration.fileformat import load_calibration
from polo.calibration.model import Calibration
from polo.errors import PoloError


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


def progress(message: str) -> None:
    """Progress goes to stderr so stdout stays machine-readable."""
    print(f"polo: {message}", file=sys.stderr, flush=True)


def array_from(args: argparse.Namespace) -> ArrayDefinition:
    return load_array(args.array)


def calibration_from(args: argparse.Namespace, array: ArrayDefinition) -> Calibration | None:
    path = getattr(args, "calibration", None)
    return None if path is None else load_calibration(path, array)


def add_calibration_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--calibration", metavar="FILE", default=None,
                        help="calibration file (default: calibrate on the emulated outdoor scene first)")


def check_output_path(path: str) -> Path:
    """Refuse an output path that cannot be written, before any long work starts."""
    out = Path(path)
    if out.is_dir():
        raise PoloError(f"{out} is a folder; give a file name inside it, e.g. {out / 'out.npz'}")
    if not out.parent.is_dir():
        raise PoloError(f"folder {out.parent} does not exist; create it or choose another path")
    if not os.access(out.parent, os.W_OK):
        raise PoloError(f"folder {out.parent} is not writable; choose another path")
    return out


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be at least 1")
    return value

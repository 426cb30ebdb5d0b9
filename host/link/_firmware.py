"""Locates :mod:`polo.firmware.build` (the C sources ship as package ``polo.firmware``)."""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path
from types import ModuleType


def firmware_build() -> ModuleType:
    """The firmware build module; falls back to the checkout's ``firmware/`` for an editable install
    made before ``polo.firmware`` was mapped in pyproject.toml."""
    try:
        return importlib.import_module("polo.firmware.build")
    except ModuleNotFoundError:
        path = Path(__file__).resolve().parents[2] / "firmware" / "build.py"
        spec = importlib.util.spec_from_file_location("polo.firmware.build", path)
        if spec is None or spec.loader is None:
            raise
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module
        spec.loader.exec_module(module)
        return module

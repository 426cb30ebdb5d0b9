"""Locates the modules of package ``polo.firmware`` (the firmware's sources and build scripts)."""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path
from types import ModuleType


def firmware_module(name: str) -> ModuleType:
    """``polo.firmware.<name>``; falls back to the checkout's ``firmware/<name>.py`` for an editable
    install made before ``polo.firmware`` was mapped in pyproject.toml."""
    full = f"polo.firmware.{name}"
    try:
        return importlib.import_module(full)
    except ModuleNotFoundError:
        if full in sys.modules:
            return sys.modules[full]
        path = Path(__file__).resolve().parents[2] / "firmware" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(full, path)
        if spec is None or spec.loader is None:
            raise
        module = importlib.util.module_from_spec(spec)
        sys.modules[full] = module
        spec.loader.exec_module(module)
        return module


def firmware_build() -> ModuleType:
    """:mod:`polo.firmware.build`: cross build, host library, fuzz driver."""
    return firmware_module("build")

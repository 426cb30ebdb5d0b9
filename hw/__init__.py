"""The hardware as data: array definitions (``arrays/*.toml``), the board's pin map and protocol.

This package only locates the files; :mod:`polo.array` parses array definitions.
"""

from importlib import resources
from pathlib import Path

__all__ = ["DEFAULT_ARRAY", "STRONG_COUPLING_ARRAY", "array_path", "data_path", "shipped_arrays"]

DEFAULT_ARRAY = "default"
STRONG_COUPLING_ARRAY = "strong-coupling"


def array_path(name: str) -> Path:
    """Path of a shipped array definition, by name (``default``, ``strong-coupling``)."""
    return Path(str(resources.files(__name__).joinpath("arrays", f"{name}.toml")))


def shipped_arrays() -> list[str]:
    """Names of the array definitions shipped with the package."""
    folder = resources.files(__name__).joinpath("arrays")
    return sorted(p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml"))


def data_path(name: str) -> Path:
    """Path of a shipped data table in this package (``regions.toml``, ``reader_modes.toml``)."""
    return Path(str(resources.files(__name__).joinpath(name)))

"""The tag array definition: one parsed, validated view of a ``hw/arrays/*.toml`` file.

Frame (documented once, here and in the TOML): metres; the array along x, centred at the origin,
element 1 at the most negative x; broadside +y; dipoles parallel to z; theta from broadside, positive
towards +x. The paper's near-range frame (POLO Fig. 11b) is ``x_paper = y``, ``y_paper = x``.
"""

from __future__ import annotations

import hashlib
import tomllib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from polo import hw
from polo.errors import ArrayDefinitionError

SPEED_OF_LIGHT_M_S = 299_792_458.0
SCHEMA_VERSION = 1


@dataclass(frozen=True)
class ArrayDefinition:
    """A tag array and its receiver antenna, as read from an array definition file."""

    name: str
    description: str
    frequency_hz: float
    count: int
    spacing_m: float
    dipole_length_m: float
    wire_radius_m: float
    segments: int
    length_spread_rel: float
    support_wire_length_m: float
    shorted_ohm: complex
    open_ohm: complex
    receiver_position_m: tuple[float, float, float]
    source_text: str

    @property
    def wavelength_m(self) -> float:
        return SPEED_OF_LIGHT_M_S / self.frequency_hz

    @property
    def wavenumber_rad_m(self) -> float:
        return 2.0 * np.pi / self.wavelength_m

    @cached_property
    def element_x_m(self) -> np.ndarray:
        """x of each element's feed, shape (N,), increasing with the element index."""
        return (np.arange(self.count) - (self.count - 1) / 2.0) * self.spacing_m

    @cached_property
    def element_positions_m(self) -> np.ndarray:
        """Element feed points, shape (N, 3)."""
        pos = np.zeros((self.count, 3))
        pos[:, 0] = self.element_x_m
        return pos

    @cached_property
    def sha256(self) -> str:
        """Hash of the definition's text: calibrations and recordings are tied to it."""
        return hashlib.sha256(self.source_text.encode()).hexdigest()

    def ideal_channel(self, points_m: np.ndarray) -> np.ndarray:
        """Coupling-free spherical-wave phasors exp(-j k L_OT) from points to every element.

        ``points_m`` has shape (..., 2) (x, y in the array frame, z = 0) or (..., 3); returns (..., N).
        This is the paper's h_f (eq. 1) up to amplitude, in the e^{-jkr} convention used throughout.
        """
        pts = np.asarray(points_m, dtype=float)
        if pts.shape[-1] == 2:
            pts = np.concatenate([pts, np.zeros(pts.shape[:-1] + (1,))], axis=-1)
        diff = pts[..., None, :] - self.element_positions_m
        return np.exp(-1j * self.wavenumber_rad_m * np.linalg.norm(diff, axis=-1))


def paper_to_world(x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
    """The paper's near-range frame (x away from the array, y along it) to the array frame, shape (..., 2)."""
    return np.stack([np.asarray(y_m, dtype=float), np.asarray(x_m, dtype=float)], axis=-1)


def _require(table: dict, key: str, where: str, path: Path) -> object:
    if key not in table:
        raise ArrayDefinitionError(f"{path}: missing '{key}' in [{where}]; see hw/arrays/default.toml")
    return table[key]


def _complex_pair(value: object, key: str, path: Path) -> complex:
    if not (isinstance(value, list) and len(value) == 2 and all(isinstance(v, int | float) for v in value)):
        raise ArrayDefinitionError(f"{path}: '{key}' must be [real, imag] in ohm")
    return complex(float(value[0]), float(value[1]))


def parse_array(text: str, path: Path) -> ArrayDefinition:
    """Parse and validate an array definition's TOML text."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ArrayDefinitionError(f"{path}: not valid TOML ({exc}); fix the file or pass another --array") from None
    if doc.get("schema") != SCHEMA_VERSION:
        raise ArrayDefinitionError(f"{path}: schema {doc.get('schema')!r} is not {SCHEMA_VERSION}")
    carrier = doc.get("carrier", {})
    el = doc.get("elements", {})
    loads = doc.get("loads", {})
    rx = doc.get("receiver", {})
    try:
        definition = ArrayDefinition(
            name=str(doc.get("name", path.stem)),
            description=str(doc.get("description", "")),
            frequency_hz=float(_require(carrier, "frequency_hz", "carrier", path)),  # type: ignore[arg-type]
            count=int(_require(el, "count", "elements", path)),  # type: ignore[call-overload]
            spacing_m=float(_require(el, "spacing_m", "elements", path)),  # type: ignore[arg-type]
            dipole_length_m=float(_require(el, "dipole_length_m", "elements", path)),  # type: ignore[arg-type]
            wire_radius_m=float(el.get("wire_radius_m", 0.0005)),
            segments=int(el.get("segments", 11)),
            length_spread_rel=float(el.get("length_spread_rel", 0.0)),
            support_wire_length_m=float(el.get("support_wire_length_m", 0.0)),
            shorted_ohm=_complex_pair(_require(loads, "shorted_ohm", "loads", path), "shorted_ohm", path),
            open_ohm=_complex_pair(_require(loads, "open_ohm", "loads", path), "open_ohm", path),
            receiver_position_m=tuple(float(v) for v in _require(rx, "position_m", "receiver", path)),  # type: ignore[arg-type, attr-defined]
            source_text=text,
        )
    except (TypeError, ValueError) as exc:
        raise ArrayDefinitionError(f"{path}: a value has the wrong type ({exc})") from None
    _validate(definition, path)
    return definition


def _validate(d: ArrayDefinition, path: Path) -> None:
    checks = [
        (3 <= d.count <= 32, "elements.count must be 3..32"),
        (0.01 <= d.spacing_m <= 0.5, "elements.spacing_m must be 0.01..0.5 m"),
        (1e8 <= d.frequency_hz <= 6e9, "carrier.frequency_hz must be 100 MHz..6 GHz"),
        (0.01 <= d.dipole_length_m <= 1.0, "elements.dipole_length_m must be 0.01..1 m"),
        (0 < d.wire_radius_m < d.dipole_length_m / 10, "elements.wire_radius_m must be small against the length"),
        (3 <= d.segments <= 51 and d.segments % 2 == 1, "elements.segments must be odd, 3..51"),
        (0 <= d.length_spread_rel < 0.2, "elements.length_spread_rel must be 0..0.2"),
        (len(d.receiver_position_m) == 3, "receiver.position_m must be [x, y, z]"),
    ]
    for ok, message in checks:
        if not ok:
            raise ArrayDefinitionError(f"{path}: {message}")
    if d.spacing_m > d.wavelength_m / 2:
        raise ArrayDefinitionError(
            f"{path}: spacing {d.spacing_m} m exceeds lambda/2 = {d.wavelength_m / 2:.3f} m: directions would alias"
        )


def load_array(path: str | Path | None = None) -> ArrayDefinition:
    """Load an array definition; ``None`` gives the shipped default, a bare name a shipped variant."""
    if path is None:
        path = hw.array_path(hw.DEFAULT_ARRAY)
    elif isinstance(path, str) and path in hw.shipped_arrays():
        path = hw.array_path(path)
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ArrayDefinitionError(
            f"array definition {path} not found; pass a TOML file or one of: {', '.join(hw.shipped_arrays())}"
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ArrayDefinitionError(f"cannot read array definition {path}: {exc}") from None
    return parse_array(text, path)

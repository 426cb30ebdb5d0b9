"""The tag array definition: one parsed, validated view of a ``hw/arrays/*.toml`` file.

Frame (documented once, here and in the TOML): metres; the array along x, centred at the origin,
element 1 at the most negative x; broadside +y; dipoles parallel to z; theta from broadside, positive
towards +x. The paper's near-range frame (POLO Fig. 11b) is ``x_paper = y``, ``y_paper = x``.
"""

from __future__ import annotations

import difflib
import hashlib
import math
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

    def ideal_channel(self, points_m: np.ndarray, frequency_hz: float | None = None) -> np.ndarray:
        """Coupling-free spherical-wave phasors exp(-j k L_OT) from points to every element, on carrier
        ``frequency_hz`` (None: the array's own), k = 2 pi f / c.

        ``points_m`` has shape (..., 2) (x, y in the array frame, z = 0) or (..., 3); returns (..., N).
        This is the paper's h_f (eq. 1) up to amplitude, in the e^{-jkr} convention used throughout. Across
        the FCC band the carrier moves k by up to 2 % against 922 MHz (0.4 rad of 2 k L at 1 m).
        """
        pts = np.asarray(points_m, dtype=float)
        if pts.shape[-1] == 2:
            pts = np.concatenate([pts, np.zeros(pts.shape[:-1] + (1,))], axis=-1)
        diff = pts[..., None, :] - self.element_positions_m
        k = self.wavenumber_rad_m
        if frequency_hz is not None and frequency_hz != self.frequency_hz:
            k *= float(frequency_hz) / self.frequency_hz
        return np.exp(-1j * k * np.linalg.norm(diff, axis=-1))


def paper_to_world(x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
    """The paper's near-range frame (x away from the array, y along it) to the array frame, shape (..., 2)."""
    return np.stack([np.asarray(y_m, dtype=float), np.asarray(x_m, dtype=float)], axis=-1)


# The schema: every table and key a definition may hold (unknown or misspelt keys are errors), the required ones.
_SCHEMA: dict[str, dict[str, bool]] = {
    "carrier": {"frequency_hz": True},
    "elements": {"count": True, "spacing_m": True, "dipole_length_m": True, "wire_radius_m": False,
                 "segments": False, "length_spread_rel": False},
    "loads": {"shorted_ohm": True, "open_ohm": True},
    "receiver": {"position_m": True},
}
_TOP_KEYS = ("schema", "name", "description", *_SCHEMA)
# Closest a receiver antenna may sit to an element's wire: nearer, the NEC model of the two wires breaks down.
MIN_RECEIVER_CLEARANCE_M = 0.01


def _suggest(key: str, allowed: list[str]) -> str:
    close = difflib.get_close_matches(key, allowed, n=1)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _check_keys(doc: dict, path: Path) -> None:
    for key in doc:
        if key not in _TOP_KEYS:
            raise ArrayDefinitionError(f"{path}: unknown key '{key}'{_suggest(key, list(_TOP_KEYS))}; allowed at the "
                                       f"top: {', '.join(_TOP_KEYS)}")
    for table, keys in _SCHEMA.items():
        value = doc.get(table, {})
        if not isinstance(value, dict):
            raise ArrayDefinitionError(f"{path}: '{table}' must be a table [{table}]; see hw/arrays/default.toml")
        for key in value:
            if key not in keys:
                raise ArrayDefinitionError(
                    f"{path}: unknown key '{table}.{key}'{_suggest(key, list(keys))}; allowed in [{table}]: "
                    f"{', '.join(keys)}"
                )
        for key, required in keys.items():
            if required and key not in value:
                raise ArrayDefinitionError(f"{path}: missing '{key}' in [{table}]; see hw/arrays/default.toml")


def _number(value: object, key: str, path: Path) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ArrayDefinitionError(f"{path}: '{key}' = {value!r} is not a number; write it as e.g. 0.08")
    if not math.isfinite(value):
        raise ArrayDefinitionError(f"{path}: '{key}' is {value}; give a finite number")
    return float(value)


def _whole(value: object, key: str, path: Path) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ArrayDefinitionError(f"{path}: '{key}' = {value!r} is not a whole number; write it as e.g. 11")
    return value


def _text(value: object, key: str, path: Path) -> str:
    if not isinstance(value, str):
        raise ArrayDefinitionError(f"{path}: '{key}' = {value!r} is not text; write it in quotes")
    return value


def _complex_pair(value: object, key: str, path: Path) -> complex:
    if not (isinstance(value, list) and len(value) == 2):
        raise ArrayDefinitionError(f"{path}: '{key}' must be [real, imag] in ohm")
    re_, im = (_number(v, key, path) for v in value)
    return complex(re_, im)


def parse_array(text: str, path: Path) -> ArrayDefinition:
    """Parse and validate an array definition's TOML text."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        reason = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        raise ArrayDefinitionError(f"{path}: not valid TOML ({reason}); fix the file or pass another --array") from None
    if doc.get("schema") != SCHEMA_VERSION or isinstance(doc.get("schema"), bool):
        raise ArrayDefinitionError(f"{path}: schema {doc.get('schema')!r} is not {SCHEMA_VERSION}; "
                                   f"write 'schema = {SCHEMA_VERSION}' as in hw/arrays/default.toml")
    _check_keys(doc, path)
    carrier = doc.get("carrier", {})
    el = doc.get("elements", {})
    loads = doc.get("loads", {})
    rx = doc.get("receiver", {})
    position = rx["position_m"]
    if not (isinstance(position, list) and len(position) == 3):
        raise ArrayDefinitionError(f"{path}: receiver.position_m must be [x, y, z] in metres")
    definition = ArrayDefinition(
        name=_text(doc.get("name", path.stem), "name", path),
        description=_text(doc.get("description", ""), "description", path),
        frequency_hz=_number(carrier["frequency_hz"], "carrier.frequency_hz", path),
        count=_whole(el["count"], "elements.count", path),
        spacing_m=_number(el["spacing_m"], "elements.spacing_m", path),
        dipole_length_m=_number(el["dipole_length_m"], "elements.dipole_length_m", path),
        wire_radius_m=_number(el.get("wire_radius_m", 0.0005), "elements.wire_radius_m", path),
        segments=_whole(el.get("segments", 11), "elements.segments", path),
        length_spread_rel=_number(el.get("length_spread_rel", 0.0), "elements.length_spread_rel", path),
        shorted_ohm=_complex_pair(loads["shorted_ohm"], "loads.shorted_ohm", path),
        open_ohm=_complex_pair(loads["open_ohm"], "loads.open_ohm", path),
        receiver_position_m=tuple(_number(v, "receiver.position_m", path) for v in position),  # type: ignore[arg-type]
        source_text=text,
    )
    _validate(definition, path)
    return definition


def _receiver_clearance_m(d: ArrayDefinition) -> float:
    """Distance from the receiver antenna's feed to the nearest element wire (each along z, centred at z = 0)."""
    x, y, z = d.receiver_position_m
    dz = max(0.0, abs(z) - d.dipole_length_m / 2)
    return float(min(math.hypot(x - xe, y, dz) for xe in d.element_x_m))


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
        (all(abs(v) <= 1000 for v in d.receiver_position_m), "receiver.position_m must lie within 1 km"),
        (all(abs(z) <= 1e6 for z in (d.shorted_ohm, d.open_ohm)), "loads must be within 1 Mohm"),
        (d.shorted_ohm.real >= 0 and d.open_ohm.real >= 0, "loads must have a non-negative resistance (real part)"),
    ]
    for ok, message in checks:
        if not ok:
            raise ArrayDefinitionError(f"{path}: {message}; fix the file or pass another --array")
    if d.spacing_m > d.wavelength_m / 2:
        raise ArrayDefinitionError(
            f"{path}: spacing {d.spacing_m} m exceeds lambda/2 = {d.wavelength_m / 2:.3f} m: directions would alias"
        )
    clearance = _receiver_clearance_m(d)
    if clearance < max(MIN_RECEIVER_CLEARANCE_M, 10 * d.wire_radius_m):
        raise ArrayDefinitionError(
            f"{path}: receiver.position_m {list(d.receiver_position_m)} is {100 * clearance:.1f} cm from an element's "
            f"wire; move it at least {100 * max(MIN_RECEIVER_CLEARANCE_M, 10 * d.wire_radius_m):g} cm away"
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

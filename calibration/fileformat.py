"""The calibration file: a versioned, self-describing NumPy ``.npz`` (no pickle), written atomically.

Layout: one ``meta`` entry (UTF-8 JSON: format name and version, the calibration's metadata, near/far rule,
distances, the calibrated channels, and a SHA-256 of every array) and one entry per array. Loading checks the
format, every checksum and, when asked, that the file belongs to the array in use.

A calibration over several reader channels (version 4) lists them in ``channels_hz`` and stores each one's CCC
reference and far model in ``channels_ccc_h0`` (C, N) and ``channels_far_h`` (C, L, N), on the one far grid;
the file's own channel (``metadata.frequency_hz``) is among them and its row equals ``ccc_h0`` and ``far_h``.
With ``channels_near`` true, ``channels_near_h`` (C, Gx, Gy, N) holds each channel's near model too.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import re
import tempfile
import zipfile
import zlib
from pathlib import Path

import numpy as np

from polo.array import ArrayDefinition
from polo.calibration.model import (
    Calibration,
    CalibrationMetadata,
    CccReference,
    ChannelModel,
    CimFar,
    CimNear,
    FitGammaRule,
    NearFarRule,
    SwitchConfiguration,
)
from polo.errors import CalibrationError
from polo.link.config import SlotConfigError

FORMAT_NAME = "polo-calibration"
# Version 2: the board's switch configuration and the firmware protocol hash in the metadata, and a
# geometry-free (plane-wave) far model. Version 1 files are refused: their far model holds the 3 m wavefront.
# Version 3: the integrity hash covers the metadata too (``meta_sha256``). Version 2 files are still read: every
# array must carry its digest and every value is range-checked, but their metadata has no hash of its own.
# Version 4: a CCC reference and far model per reader channel (``channels_hz`` in the metadata, the two channel
# entries only when there are channels). Versions 2 and 3 are read as one-channel calibrations.
# Version 5: the near/far rule holds its trained score (``near_far.score``: weights, bias, unsure band, fit paths;
# null for a calibration assembled without one), and the unused fit threshold (``fit_paths``/``fit_log_ratio``) is
# gone. Versions 2-4 are read without a score: the locator trains it from the file's models, with a notice (the
# score is a deterministic function of them, so the measurements stay valid; `polo calibrate finish` rewrites).
FORMAT_VERSION = 5
READABLE_VERSIONS = (2, 3, 4, 5)
ARRAY_NAMES = ("ccc_h0", "far_theta_rad", "far_h", "near_x_m", "near_y_m", "near_h", "near_valid")
CHANNEL_ARRAY_NAMES = ("channels_ccc_h0", "channels_far_h")
CHANNEL_NEAR_NAME = "channels_near_h"
_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK\x03\x04"


def _arrays(cal: Calibration) -> dict[str, np.ndarray]:
    out = {
        "ccc_h0": cal.ccc.h0.astype(np.complex128),
        "far_theta_rad": cal.cim_far.theta_rad.astype(np.float64),
        "far_h": cal.cim_far.h.astype(np.complex128),
        "near_x_m": cal.cim_near.x_m.astype(np.float64),
        "near_y_m": cal.cim_near.y_m.astype(np.float64),
        "near_h": cal.cim_near.h.astype(np.complex128),
        "near_valid": cal.cim_near.valid.astype(np.bool_),
    }
    if cal.channels:
        grids = [c.cim_far.theta_rad for c in cal.channels]
        if not all(np.array_equal(g, cal.cim_far.theta_rad) for g in grids):
            raise CalibrationError("every channel's far model must be on the same direction grid")
        out["channels_ccc_h0"] = np.stack([c.ccc.h0 for c in cal.channels]).astype(np.complex128)
        out["channels_far_h"] = np.stack([c.cim_far.h for c in cal.channels]).astype(np.complex128)
        near = [c.cim_near for c in cal.channels]
        if any(n is not None for n in near):
            if not all(n is not None and n.h.shape == cal.cim_near.h.shape for n in near):
                raise CalibrationError("either every channel has a near model on the file's grid or none has")
            out[CHANNEL_NEAR_NAME] = np.stack([n.h for n in near if n is not None]).astype(np.complex128)
    return out


def _metadata_json(md: CalibrationMetadata) -> dict:
    d = dataclasses.asdict(md)
    d["switch"]["order"] = list(md.switch.order)
    return d


def _digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def _meta_digest(meta: dict) -> str:
    """SHA-256 of the metadata itself (every entry but this digest), canonical JSON: editing a threshold, a
    distance or the arrays' digests, or removing an entry, changes it."""
    body = {k: v for k, v in meta.items() if k != "meta_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def save_calibration(cal: Calibration, path: str | Path) -> Path:
    """Write ``cal`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    arrays = _arrays(cal)
    meta = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "metadata": _metadata_json(cal.metadata),
        "ccc_distance_m": cal.ccc.distance_m,
        # JSON has no infinity: a plane-wave far model is written as null.
        "far_distance_m": cal.cim_far.distance_m if np.isfinite(cal.cim_far.distance_m) else None,
        "near_far": dataclasses.asdict(cal.near_far),
        "channels_hz": [float(c.channel_hz) for c in cal.channels],
        "channels_near": CHANNEL_NEAR_NAME in arrays,
        "sha256": {name: _digest(a) for name, a in arrays.items()},
        "shapes": {name: list(a.shape) for name, a in arrays.items()},
    }
    meta["meta_sha256"] = _meta_digest(meta)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_atomically(path, buffer.getvalue())


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_atomically(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder, fsynced, and a rename: a reader
    sees the old file or the new one, never part of it. The file gets the permissions the umask gives a new
    file (``mkstemp`` alone would make it 0600)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), 0o666 & ~_umask())
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


class _Bad(ValueError):
    """A metadata value of the wrong type or out of range (the message names it)."""


def _number(value: object, name: str, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _Bad(f"'{name}' is {type(value).__name__}, not a number")
    # Compared before any conversion: NaN fails the comparison, and a JSON integer beyond int64 or float range
    # (which np.isfinite and float() reject with a TypeError or OverflowError) is simply out of range.
    if not low <= value <= high:
        raise _Bad(f"'{name}' = {value!r} is outside {low:g}..{high:g}")
    return float(value)


def _whole(value: object, name: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _Bad(f"'{name}' is {value!r}, not a whole number")
    if not low <= value <= high:
        raise _Bad(f"'{name}' = {value} is outside {low}..{high}")
    return value


def _text(value: object, name: str, pattern: str | None = None) -> str:
    if not isinstance(value, str):
        raise _Bad(f"'{name}' is {type(value).__name__}, not text")
    if pattern is not None and re.fullmatch(pattern, value) is None:
        raise _Bad(f"'{name}' = {value!r} is not of the form {pattern}")
    return value


def _table(value: object, name: str, keys: set[str]) -> dict:
    if not isinstance(value, dict):
        raise _Bad(f"'{name}' is {type(value).__name__}, not a table")
    missing = sorted(keys - set(value))
    if missing:
        raise _Bad(f"'{name}' lacks {', '.join(missing)}")
    unknown = sorted(set(value) - keys)
    if unknown:
        raise _Bad(f"'{name}' has unknown entries {', '.join(unknown)}")
    return value


_METADATA_KEYS = {f.name for f in dataclasses.fields(CalibrationMetadata)}
_SWITCH_KEYS = {f.name for f in dataclasses.fields(SwitchConfiguration)}
_RULE_KEYS = {f.name for f in dataclasses.fields(NearFarRule)}
_SCORE_KEYS = {f.name for f in dataclasses.fields(FitGammaRule)}
# What files before version 5 held beside the count rule: the fit threshold, never used since the trained score.
_OLD_RULE_KEYS = {"fit_paths", "fit_log_ratio"}


def _metadata_from(value: object) -> CalibrationMetadata:
    d = _table(value, "metadata", _METADATA_KEYS)
    sw = _table(d["switch"], "metadata.switch", _SWITCH_KEYS)
    order = sw["order"]
    if not isinstance(order, list) or not order:
        raise _Bad(f"'metadata.switch.order' is {order!r}, not a list of element numbers")
    try:
        switch = SwitchConfiguration.from_dict(sw)
    except (TypeError, ValueError, SlotConfigError) as exc:
        raise _Bad(f"'metadata.switch' is not a board configuration ({exc})") from None
    return CalibrationMetadata(
        array_name=_text(d["array_name"], "metadata.array_name"),
        array_sha256=_text(d["array_sha256"], "metadata.array_sha256", "[0-9a-f]{64}"),
        frequency_hz=_number(d["frequency_hz"], "metadata.frequency_hz", 1e8, 6e9),
        n_elements=_whole(d["n_elements"], "metadata.n_elements", 3, 32),
        packets=_whole(d["packets"], "metadata.packets", 1, 10**9),
        created_utc=_text(d["created_utc"], "metadata.created_utc"),
        software_version=_text(d["software_version"], "metadata.software_version"),
        scene=_text(d["scene"], "metadata.scene"),
        method=_text(d["method"], "metadata.method"),
        switch=switch,
        protocol_definition_hash=_text(d["protocol_definition_hash"], "metadata.protocol_definition_hash",
                                       "0x[0-9a-fA-F]{8}"),
    )


def _rule_from(value: object, version: int) -> NearFarRule:
    """The near/far rule; before version 5 without a score (its old fit threshold, if any, is dropped)."""
    if version < 5:
        if isinstance(value, dict):
            value = {k: v for k, v in value.items() if k not in _OLD_RULE_KEYS} | {"score": None}
    d = _table(value, "near_far", _RULE_KEYS)
    return NearFarRule(
        gamma_level=_number(d["gamma_level"], "near_far.gamma_level", 0.0, 1.0),
        # the chosen cut lies half a count below the smallest training count, so it can be -0.5
        count_threshold=_number(d["count_threshold"], "near_far.count_threshold", -1.0, 1e9),
        training_accuracy=_number(d["training_accuracy"], "near_far.training_accuracy", 0.0, 1.0),
        score=None if d["score"] is None else _score_from(d["score"]),
    )


def _score_from(value: object) -> FitGammaRule:
    d = _table(value, "near_far.score", _SCORE_KEYS)
    return FitGammaRule(
        fit_weight=_number(d["fit_weight"], "near_far.score.fit_weight", -1e3, 1e3),
        gamma_weight=_number(d["gamma_weight"], "near_far.score.gamma_weight", -1e3, 1e3),
        bias=_number(d["bias"], "near_far.score.bias", -1e3, 1e3),
        band=_number(d["band"], "near_far.score.band", 0.0, 50.0),
        fit_paths=_whole(d["fit_paths"], "near_far.score.fit_paths", 1, 8),
    )


def _check_arrays(contents: dict[str, np.ndarray]) -> None:
    kinds = {"ccc_h0": "c", "far_h": "c", "near_h": "c", "far_theta_rad": "f", "near_x_m": "f", "near_y_m": "f",
             "near_valid": "b"}
    for name, kind in kinds.items():
        a = contents[name]
        if a.dtype.kind != kind:
            wanted = {"c": "complex", "f": "float", "b": "bool"}[kind]
            raise _Bad(f"entry '{name}' holds {a.dtype}, not {wanted}")
        if kind != "b" and not np.all(np.isfinite(a)):
            raise _Bad(f"entry '{name}' holds NaN or inf")
    if not np.all(np.abs(contents["ccc_h0"]) > 0):
        raise _Bad("entry 'ccc_h0' holds a zero reference (the calibration divides by it)")
    for name in ("far_theta_rad", "near_x_m", "near_y_m"):
        a = contents[name]
        if a.ndim != 1 or a.size == 0 or np.any(np.diff(a) <= 0):
            raise _Bad(f"entry '{name}' is not an increasing grid")
    if np.any(np.abs(contents["far_theta_rad"]) > np.pi / 2):
        raise _Bad("entry 'far_theta_rad' holds directions beyond +-90 degrees")


def _channels_from(value: object) -> list[float]:
    if not isinstance(value, list):
        raise _Bad(f"'channels_hz' is {type(value).__name__}, not a list of carriers")
    channels = [_number(v, "channels_hz", 1e8, 6e9) for v in value]
    if any(b <= a for a, b in zip(channels, channels[1:], strict=False)):
        raise _Bad("'channels_hz' is not in increasing order")
    return channels


def _channel_models(contents: dict[str, np.ndarray], channels_hz: list[float], md: CalibrationMetadata,
                    ccc_distance_m: float, far_distance_m: float, near: bool) -> tuple[ChannelModel, ...]:
    """Each channel's CCC reference, far and (``near``) near model; the file's own channel must be one of them,
    with the file's own models."""
    if not channels_hz:
        return ()
    h0s, fars = contents["channels_ccc_h0"], contents["channels_far_h"]
    c, n, far, own_near = len(channels_hz), contents["ccc_h0"].size, contents["far_h"], contents["near_h"]
    wanted = [("channels_ccc_h0", h0s, (c, n)), ("channels_far_h", fars, (c, *far.shape))]
    if near:
        wanted.append((CHANNEL_NEAR_NAME, contents[CHANNEL_NEAR_NAME], (c, *own_near.shape)))
    for name, a, shape in wanted:
        if a.dtype.kind != "c" or a.shape != shape or not np.all(np.isfinite(a)):
            raise _Bad(f"entry '{name}' is not {shape} finite complex values, one row per channel")
    if not np.all(np.abs(h0s) > 0):
        raise _Bad("entry 'channels_ccc_h0' holds a zero reference (the calibration divides by it)")
    own = [k for k, f in enumerate(channels_hz) if f == md.frequency_hz]
    same = bool(own) and np.array_equal(h0s[own[0]], contents["ccc_h0"]) and np.array_equal(fars[own[0]], far)
    if not same or (near and not np.array_equal(contents[CHANNEL_NEAR_NAME][own[0]], own_near)):
        raise _Bad("the file's own channel is missing from 'channels_hz' or its models differ from the file's")
    theta, x, y, valid = (contents[k] for k in ("far_theta_rad", "near_x_m", "near_y_m", "near_valid"))
    return tuple(ChannelModel(f, CccReference(h0s[k], ccc_distance_m), CimFar(theta, fars[k], far_distance_m),
                              CimNear(x, y, contents[CHANNEL_NEAR_NAME][k], valid) if near else None)
                 for k, f in enumerate(channels_hz))


def _read_head(path: Path, redo: str) -> bytes:
    """The file's first bytes, or a one-line refusal of what is not a readable file."""
    if path.is_dir():
        raise CalibrationError(f"{path} is a folder, not a calibration file; give the .npz file inside it")
    if not path.exists():
        raise CalibrationError(f"calibration file {path} not found; {redo}")
    if not path.is_file():
        raise CalibrationError(f"{path} is not a regular file (a FIFO or a device?); give the .npz calibration file")
    try:
        with path.open("rb") as f:
            return f.read(8)
    except PermissionError:
        raise CalibrationError(f"calibration file {path} cannot be read (permission denied); "
                               "check its permissions or run as its owner") from None
    except OSError as exc:
        raise CalibrationError(f"calibration file {path} cannot be read ({exc.strerror or exc}); "
                               "check the disk and the path") from None


def load_calibration(path: str | Path, array: ArrayDefinition | None = None) -> Calibration:
    """Read a calibration file; with ``array``, refuse a file made for another array definition."""
    path = Path(path)
    redo = "run `polo calibrate` again to make a new one"
    head = _read_head(path, redo)
    if not head:
        raise CalibrationError(f"{path} is empty; {redo}")
    if head.startswith(_NPY_MAGIC):
        raise CalibrationError(f"{path} is a single NumPy array (.npy), not a POLO calibration file (.npz); "
                               f"give the file `polo calibrate --out` wrote")
    if not head.startswith(_ZIP_MAGIC):
        raise CalibrationError(f"{path} is not a POLO calibration file (not an .npz archive); "
                               f"give the file `polo calibrate --out` wrote")
    try:
        with np.load(path, allow_pickle=False) as npz:
            contents = {name: npz[name] for name in npz.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError, zlib.error) as exc:
        raise CalibrationError(f"{path} is corrupt or truncated ({exc.__class__.__name__}); {redo}") from None
    try:
        meta = json.loads(bytes(contents.pop("meta")).decode())
    except (KeyError, UnicodeDecodeError, json.JSONDecodeError, ValueError, TypeError):
        raise CalibrationError(f"{path} is not a POLO calibration file (no readable metadata); {redo}") from None
    if not isinstance(meta, dict):
        raise CalibrationError(f"{path} is not a POLO calibration file (its metadata is not a table); {redo}")
    if meta.get("format") != FORMAT_NAME:
        raise CalibrationError(f"{path} is not a POLO calibration file; {redo}")
    version = meta.get("version")
    if isinstance(version, bool) or version not in READABLE_VERSIONS:
        raise CalibrationError(
            f"{path} has calibration format version {version!r}, this software reads "
            f"{', '.join(map(str, READABLE_VERSIONS))}; recalibrate: {redo}"
        )
    if version >= 3 and meta.get("meta_sha256") != _meta_digest(meta):
        raise CalibrationError(f"{path}: the metadata is damaged or was edited (its SHA-256 does not match); {redo}")
    try:
        channels_hz = _channels_from(meta.get("channels_hz")) if version >= 4 else []
    except _Bad as exc:
        raise CalibrationError(f"{path}: {exc}; {redo}") from None
    channels_near = version >= 4 and meta.get("channels_near") is True and bool(channels_hz)
    names = (set(ARRAY_NAMES) | (set(CHANNEL_ARRAY_NAMES) if channels_hz else set())
             | ({CHANNEL_NEAR_NAME} if channels_near else set()))
    digests = meta.get("sha256")
    if not isinstance(digests, dict) or set(digests) != names:
        raise CalibrationError(f"{path}: the arrays' SHA-256 list is missing or incomplete; {redo}")
    for name, digest in digests.items():
        if name not in contents or _digest(contents[name]) != digest:
            raise CalibrationError(f"{path}: entry '{name}' is missing or damaged; {redo}")
    try:
        md = _metadata_from(meta.get("metadata"))
        rule = _rule_from(meta.get("near_far"), version)
        ccc_distance = _number(meta.get("ccc_distance_m"), "ccc_distance_m", 0.1, 1000.0)
        far_distance = meta.get("far_distance_m")
        far_distance_m = np.inf if far_distance is None else _number(far_distance, "far_distance_m", 0.1, 1000.0)
        _check_arrays(contents)
        channels = _channel_models(contents, channels_hz, md, ccc_distance, far_distance_m, channels_near)
    except _Bad as exc:
        raise CalibrationError(f"{path}: {exc}; {redo}") from None
    cal = Calibration(
        metadata=md,
        ccc=CccReference(h0=contents["ccc_h0"], distance_m=ccc_distance),
        cim_far=CimFar(theta_rad=contents["far_theta_rad"], h=contents["far_h"], distance_m=far_distance_m),
        cim_near=CimNear(
            x_m=contents["near_x_m"],
            y_m=contents["near_y_m"],
            h=contents["near_h"],
            valid=contents["near_valid"],
        ),
        near_far=rule,
        channels=channels,
    )
    n = md.n_elements
    shapes_ok = (cal.ccc.h0.shape == (n,) and cal.cim_far.h.shape == (cal.cim_far.theta_rad.size, n)
                 and cal.cim_near.h.shape == (cal.cim_near.x_m.size, cal.cim_near.y_m.size, n)
                 and cal.cim_near.valid.shape == cal.cim_near.h.shape[:2])
    if not shapes_ok:
        raise CalibrationError(f"{path}: the models' shapes do not fit {n} elements; {redo}")
    if array is not None and md.array_sha256 != array.sha256:
        raise CalibrationError(
            f"{path} was made for array '{md.array_name}' ({md.array_sha256[:12]}), not for '{array.name}' "
            f"({array.sha256[:12]}); pass the matching --array or run `polo calibrate --array ...`"
        )
    return cal


def check_switch_configuration(cal: Calibration, switch: SwitchConfiguration, protocol_definition_hash: str) -> None:
    """Refuse a calibration measured with another board configuration or firmware protocol than the session's."""
    md = cal.metadata
    if md.protocol_definition_hash != protocol_definition_hash:
        raise CalibrationError(f"the calibration was made with firmware protocol {md.protocol_definition_hash}, the "
                               f"board runs {protocol_definition_hash}; run `polo calibrate` again with this board")
    if md.switch != switch:
        raise CalibrationError(f"the calibration was made with {md.switch.describe()}, the board runs "
                               f"{switch.describe()}; configure the board as calibrated or run `polo calibrate` again")

"""The calibration file: a versioned, self-describing NumPy ``.npz`` (no pickle), written atomically.

Layout: one ``meta`` entry (UTF-8 JSON: format name and version, the calibration's metadata, near/far rule,
distances, and a SHA-256 of every array) and one entry per array. Loading checks the format, every checksum
and, when asked, that the file belongs to the array in use.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from polo.array import ArrayDefinition
from polo.calibration.model import (
    Calibration,
    CalibrationMetadata,
    CccReference,
    CimFar,
    CimNear,
    NearFarRule,
    SwitchConfiguration,
)
from polo.errors import CalibrationError

FORMAT_NAME = "polo-calibration"
# Version 2: the board's switch configuration and the firmware protocol hash in the metadata, and a
# geometry-free (plane-wave) far model. Version 1 files are refused: their far model holds the 3 m wavefront.
FORMAT_VERSION = 2


def _arrays(cal: Calibration) -> dict[str, np.ndarray]:
    return {
        "ccc_h0": cal.ccc.h0.astype(np.complex128),
        "far_theta_rad": cal.cim_far.theta_rad.astype(np.float64),
        "far_h": cal.cim_far.h.astype(np.complex128),
        "near_x_m": cal.cim_near.x_m.astype(np.float64),
        "near_y_m": cal.cim_near.y_m.astype(np.float64),
        "near_h": cal.cim_near.h.astype(np.complex128),
        "near_valid": cal.cim_near.valid.astype(np.bool_),
    }


def _metadata_json(md: CalibrationMetadata) -> dict:
    d = dataclasses.asdict(md)
    d["switch"]["order"] = list(md.switch.order)
    return d


def _digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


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
        "sha256": {name: _digest(a) for name, a in arrays.items()},
        "shapes": {name: list(a.shape) for name, a in arrays.items()},
    }
    buffer = io.BytesIO()
    np.savez_compressed(buffer, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_atomically(path, buffer.getvalue())


def write_atomically(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder, fsynced, and a rename: a reader
    sees the old file or the new one, never part of it."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_calibration(path: str | Path, array: ArrayDefinition | None = None) -> Calibration:
    """Read a calibration file; with ``array``, refuse a file made for another array definition."""
    path = Path(path)
    redo = "run `polo calibrate` again to make a new one"
    if not path.exists():
        raise CalibrationError(f"calibration file {path} not found; {redo}")
    try:
        with np.load(path, allow_pickle=False) as npz:
            contents = {name: npz[name] for name in npz.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise CalibrationError(f"{path} is corrupt or truncated ({exc.__class__.__name__}); {redo}") from None
    try:
        meta = json.loads(bytes(contents.pop("meta")).decode())
    except (KeyError, UnicodeDecodeError, json.JSONDecodeError):
        raise CalibrationError(f"{path} is not a POLO calibration file (no readable metadata); {redo}") from None
    if meta.get("format") != FORMAT_NAME:
        raise CalibrationError(f"{path} is not a POLO calibration file; {redo}")
    if meta.get("version") != FORMAT_VERSION:
        raise CalibrationError(
            f"{path} has calibration format version {meta.get('version')}, this software reads "
            f"{FORMAT_VERSION}; recalibrate: {redo}"
        )
    for name, digest in meta.get("sha256", {}).items():
        if name not in contents or _digest(contents[name]) != digest:
            raise CalibrationError(f"{path}: entry '{name}' is missing or damaged; {redo}")
    try:
        fields = dict(meta["metadata"])
        fields["switch"] = SwitchConfiguration.from_dict(fields["switch"])
        md = CalibrationMetadata(**fields)
        far_distance = meta["far_distance_m"]
        cal = Calibration(
            metadata=md,
            ccc=CccReference(h0=contents["ccc_h0"], distance_m=float(meta["ccc_distance_m"])),
            cim_far=CimFar(
                theta_rad=contents["far_theta_rad"], h=contents["far_h"],
                distance_m=np.inf if far_distance is None else float(far_distance)
            ),
            cim_near=CimNear(
                x_m=contents["near_x_m"],
                y_m=contents["near_y_m"],
                h=contents["near_h"],
                valid=contents["near_valid"],
            ),
            near_far=NearFarRule(**meta["near_far"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationError(f"{path}: incomplete calibration ({exc!r}); {redo}") from None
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

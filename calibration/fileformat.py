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
)
from polo.errors import CalibrationError

FORMAT_NAME = "polo-calibration"
FORMAT_VERSION = 1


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


def _digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def save_calibration(cal: Calibration, path: str | Path) -> Path:
    """Write ``cal`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    arrays = _arrays(cal)
    meta = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "metadata": dataclasses.asdict(cal.metadata),
        "ccc_distance_m": cal.ccc.distance_m,
        "far_distance_m": cal.cim_far.distance_m,
        "near_far": dataclasses.asdict(cal.near_far),
        "sha256": {name: _digest(a) for name, a in arrays.items()},
        "shapes": {name: list(a.shape) for name, a in arrays.items()},
    }
    buffer = io.BytesIO()
    np.savez_compressed(buffer, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(buffer.getvalue())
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
            f"{FORMAT_VERSION}; {redo}"
        )
    for name, digest in meta.get("sha256", {}).items():
        if name not in contents or _digest(contents[name]) != digest:
            raise CalibrationError(f"{path}: entry '{name}' is missing or damaged; {redo}")
    try:
        md = CalibrationMetadata(**meta["metadata"])
        cal = Calibration(
            metadata=md,
            ccc=CccReference(h0=contents["ccc_h0"], distance_m=float(meta["ccc_distance_m"])),
            cim_far=CimFar(
                theta_rad=contents["far_theta_rad"], h=contents["far_h"], distance_m=float(meta["far_distance_m"])
            ),
            cim_near=CimNear(
                x_m=contents["near_x_m"],
                y_m=contents["near_y_m"],
                h=contents["near_h"],
                valid=contents["near_valid"],
            ),
            near_far=NearFarRule(**meta["near_far"]),
        )
    except (KeyError, TypeError) as exc:
        raise CalibrationError(f"{path}: incomplete calibration ({exc}); {redo}") from None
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

"""The calibration file: round trip, atomic write, and refusal of corrupt, truncated or foreign files."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from polo.array import load_array
from polo.calibration.fileformat import load_calibration, save_calibration
from polo.calibration.model import (
    Calibration,
    CalibrationMetadata,
    CccReference,
    CimFar,
    CimNear,
    NearFarRule,
)
from polo.errors import CalibrationError

ARRAY = load_array()


def small_calibration(array_sha: str = ARRAY.sha256) -> Calibration:
    rng = np.random.default_rng(0)
    n = ARRAY.count

    def c(*shape: int) -> np.ndarray:
        return rng.standard_normal(shape) + 1j * rng.standard_normal(shape)

    md = CalibrationMetadata(ARRAY.name, array_sha, ARRAY.frequency_hz, n, 32, "2026-12-13T00:00:00+00:00",
                             "0.1.0", "outdoor", "test")
    x, y = np.linspace(0, 1, 5), np.linspace(-0.5, 0.5, 4)
    return Calibration(
        md,
        CccReference(c(n), 4.0),
        CimFar(np.linspace(-1.3, 1.3, 7), c(7, n), 4.0),
        CimNear(x, y, c(5, 4, n), np.outer(x >= 0.2, np.ones(4, bool))),
        NearFarRule(0.95, 3.5, 1.0),
    )


def test_round_trip(tmp_path: Path) -> None:
    cal = small_calibration()
    path = save_calibration(cal, tmp_path / "cal.npz")
    back = load_calibration(path, ARRAY)
    assert back.metadata == cal.metadata
    assert back.near_far == cal.near_far
    np.testing.assert_array_equal(back.cim_near.h, cal.cim_near.h)
    np.testing.assert_array_equal(back.cim_near.valid, cal.cim_near.valid)
    np.testing.assert_array_equal(back.cim_far.theta_rad, cal.cim_far.theta_rad)
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


def test_refuses_other_array(tmp_path: Path) -> None:
    path = save_calibration(small_calibration(), tmp_path / "cal.npz")
    with pytest.raises(CalibrationError, match="was made for array"):
        load_calibration(path, load_array("strong-coupling"))


@pytest.mark.parametrize("cut", [10, 200, -30])
def test_truncated_file_is_reported(tmp_path: Path, cut: int) -> None:
    path = save_calibration(small_calibration(), tmp_path / "cal.npz")
    data = path.read_bytes()
    path.write_bytes(data[:cut])
    with pytest.raises(CalibrationError, match="corrupt or truncated|damaged|not a POLO"):
        load_calibration(path)


def test_flipped_byte_is_detected(tmp_path: Path) -> None:
    cal = small_calibration()
    # Store uncompressed-looking damage inside an array: rewrite one entry with a changed value, keep the meta.
    path = save_calibration(cal, tmp_path / "cal.npz")
    import zipfile

    with zipfile.ZipFile(path) as z:
        entries = {name: z.read(name) for name in z.namelist()}
    with np.load(path, allow_pickle=False) as npz:
        h0 = npz["ccc_h0"].copy()
    h0[0] += 1.0
    import io

    buf = io.BytesIO()
    np.save(buf, h0)
    entries["ccc_h0.npy"] = buf.getvalue()
    with zipfile.ZipFile(path, "w") as z:
        for name, blob in entries.items():
            z.writestr(name, blob)
    with pytest.raises(CalibrationError, match="ccc_h0"):
        load_calibration(path)


def test_missing_file_says_what_to_do(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="polo calibrate"):
        load_calibration(tmp_path / "nope.npz")


def test_not_a_calibration(tmp_path: Path) -> None:
    path = tmp_path / "x.npz"
    np.savez(path, meta=np.frombuffer(b'{"format": "other"}', dtype=np.uint8))
    with pytest.raises(CalibrationError, match="not a POLO calibration"):
        load_calibration(path)


def test_pickled_content_is_not_loaded(tmp_path: Path) -> None:
    path = tmp_path / "p.npz"
    np.savez(path, meta=np.array([{"format": "polo-calibration"}], dtype=object))
    with pytest.raises(CalibrationError):
        load_calibration(path)


def test_metadata_is_complete() -> None:
    fields = {f.name for f in dataclasses.fields(CalibrationMetadata)}
    assert {"array_sha256", "frequency_hz", "packets", "created_utc", "software_version"} <= fields


def test_version_1_files_are_refused_with_recalibrate(tmp_path: Path) -> None:
    import json

    path = save_calibration(small_calibration(), tmp_path / "cal.npz")
    with np.load(path, allow_pickle=False) as npz:
        contents = {name: npz[name] for name in npz.files}
    meta = json.loads(bytes(contents.pop("meta")).decode())
    meta["version"] = 1
    np.savez(path, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **contents)
    with pytest.raises(CalibrationError, match="version 1.*recalibrate"):
        load_calibration(path)


def test_plane_wave_far_model_round_trips(tmp_path: Path) -> None:
    cal = small_calibration()
    plane = dataclasses.replace(cal, cim_far=dataclasses.replace(cal.cim_far, distance_m=np.inf))
    back = load_calibration(save_calibration(plane, tmp_path / "cal.npz"))
    assert back.cim_far.distance_m == np.inf and back.metadata.switch == cal.metadata.switch

"""A corpus of bad inputs (calibration files, array files, arguments, recordings): each is refused in one line
with exit 2 (a recording whose bits are damaged, its length and content right, is reported in ``problems``), and
nothing is written or lost.

The cases are generated below from a few good inputs, each broken one way; hypothesis feeds the metadata readers
arbitrary JSON. ``CORPUS`` lists every generated case (``test_corpus_size`` counts them).
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_sources_sigmf import reader_signal

from polo.array import load_array, parse_array
from polo.calibration import fileformat
from polo.calibration.fileformat import load_calibration, save_calibration
from polo.calibration.model import Calibration, CalibrationMetadata, CccReference, CimFar, CimNear, NearFarRule
from polo.cli.main import main
from polo.errors import ArrayDefinitionError, CalibrationError, PoloError, RecordingError
from polo.hw import DEFAULT_ARRAY, array_path
from polo.recording import receiver_config_from, switch_config_from
from polo.sdr.sources.sigmf_io import SigmfSource, SigmfWriter

ARRAY = load_array()
DEFAULT_TOML = array_path(DEFAULT_ARRAY).read_text()


# ---- helpers -----------------------------------------------------------------------------------------------------


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str]]:
    """Exit code and stderr lines of ``polo argv`` (argparse's refusals exit through SystemExit)."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code) if isinstance(exc.code, int) else 2
    return code, capsys.readouterr().err.strip().splitlines()


def assert_refused(code: int, err: list[str], *words: str) -> None:
    """Exit 2 and exactly one error line (``polo: error: ...``; argparse puts its usage above it)."""
    assert code == 2, err
    errors = [line for line in err if "error:" in line]
    assert len(errors) == 1 and errors[0] == err[-1], err
    if not err[-1].startswith("polo") or ": error: argument" not in err[-1]:
        assert err == errors and err[0].startswith("polo: error: "), err
    assert "Traceback" not in "\n".join(err)
    for w in words:
        assert w.lower() in err[-1].lower(), (w, err[-1])


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` with its bytes: compared before and after, nothing written or lost."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            with open(p, "rb") as fh:  # not Path.open: a test may deny that one
                out[str(p.relative_to(folder))] = fh.read()
    return out


# ---- calibration files -------------------------------------------------------------------------------------------


def small_calibration() -> Calibration:
    rng = np.random.default_rng(0)
    n = ARRAY.count

    def c(*shape: int) -> np.ndarray:
        return rng.standard_normal(shape) + 1j * rng.standard_normal(shape)

    md = CalibrationMetadata(ARRAY.name, ARRAY.sha256, ARRAY.frequency_hz, n, 32, "2026-12-13T00:00:00+00:00",
                             "0.1.0", "outdoor", "test")
    x, y = np.linspace(0, 1, 5), np.linspace(-0.5, 0.5, 4)
    return Calibration(md, CccReference(c(n), 4.0), CimFar(np.linspace(-1.3, 1.3, 7), c(7, n), 4.0),
                       CimNear(x, y, c(5, 4, n), np.outer(x >= 0.2, np.ones(4, bool))), NearFarRule(0.95, 3.5, 1.0))


def read_npz(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    with np.load(path, allow_pickle=False) as npz:
        contents = {name: npz[name] for name in npz.files}
    return json.loads(bytes(contents.pop("meta")).decode()), contents


def write_npz(path: Path, meta: Any, contents: dict[str, np.ndarray], *, rehash: bool) -> None:
    """Write a calibration file with ``meta``; ``rehash``: recompute the digests, so that only the value is bad."""
    if rehash and isinstance(meta, dict):
        if isinstance(meta.get("sha256"), dict):
            meta["sha256"] = {k: fileformat._digest(contents[k]) for k in meta["sha256"] if k in contents}
        meta["meta_sha256"] = fileformat._meta_digest(meta)
    np.savez(path, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **contents)


def _set(d: dict, dotted: str, value: Any) -> None:
    *head, last = dotted.split(".")
    for k in head:
        d = d[k]
    if value is _DELETE:
        del d[last]
    else:
        d[last] = value


_DELETE = object()
NAN, INF = float("nan"), float("inf")

# (field, bad value): every metadata value, of the wrong type or out of range. The digests are recomputed, so each
# case tests the value check, not the hash.
CAL_VALUES: list[tuple[str, Any]] = [
    ("metadata", [1, 2, 3]), ("metadata", "text"), ("metadata", None),
    ("metadata.array_name", 5), ("metadata.array_sha256", "xyz"), ("metadata.array_sha256", 12),
    ("metadata.frequency_hz", NAN), ("metadata.frequency_hz", INF), ("metadata.frequency_hz", "922e6"),
    ("metadata.frequency_hz", 0), ("metadata.frequency_hz", True),
    ("metadata.n_elements", 11.5), ("metadata.n_elements", 0), ("metadata.n_elements", "11"),
    ("metadata.n_elements", True), ("metadata.packets", 0), ("metadata.packets", -3), ("metadata.packets", 3.5),
    ("metadata.created_utc", 0), ("metadata.software_version", None), ("metadata.scene", []),
    ("metadata.method", {}), ("metadata.protocol_definition_hash", 7), ("metadata.protocol_definition_hash", "x"),
    ("metadata.array_name", _DELETE), ("metadata.extra_field", 1),
    ("metadata.switch", [1, 2]), ("metadata.switch", None), ("metadata.switch.slot_us", 0),
    ("metadata.switch.slot_us", 50.5), ("metadata.switch.slot_us", NAN), ("metadata.switch.guard_us", -1),
    ("metadata.switch.count", 0), ("metadata.switch.count", -2), ("metadata.switch.count", 99),
    ("metadata.switch.order", [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]), ("metadata.switch.order", "1,2,3"),
    ("metadata.switch.order", [1.5] * 11), ("metadata.switch.order", [1] * 11), ("metadata.switch.marker", "yes"),
    ("metadata.switch.open_high", 1), ("metadata.switch.count", _DELETE),
    ("near_far", [0.95, 3.5, 1.0]), ("near_far.gamma_level", NAN), ("near_far.gamma_level", 2.0),
    ("near_far.count_threshold", NAN), ("near_far.count_threshold", INF), ("near_far.count_threshold", "3"),
    ("near_far.training_accuracy", -0.1), ("near_far.training_accuracy", NAN), ("near_far.gamma_level", _DELETE),
    ("ccc_distance_m", NAN), ("ccc_distance_m", -1.0), ("ccc_distance_m", 0), ("ccc_distance_m", "4"),
    ("far_distance_m", NAN), ("far_distance_m", 0.0), ("far_distance_m", -4.0), ("far_distance_m", [4]),
]

# (description, how the file is damaged) without recomputing any digest: the integrity check must catch it.
CAL_TAMPER: list[str] = [
    "edit near/far threshold", "edit gamma level", "edit far distance", "remove meta_sha256",
    "remove sha256 entry", "remove one array digest", "edit metadata packets", "version 1", "version 99",
    "version true",
]

# arrays whose content is bad, digests recomputed (so only the value check can refuse them)
CAL_ARRAYS: list[tuple[str, str]] = [
    ("far_h", "nan"), ("ccc_h0", "inf"), ("ccc_h0", "zero"), ("near_x_m", "nan"), ("far_theta_rad", "unsorted"),
    ("far_theta_rad", "beyond"), ("near_valid", "float"), ("far_h", "real"),
]

CAL_FILES: list[str] = ["npy", "empty", "text", "folder", "unreadable", "truncated", "zip without meta",
                        "meta not json", "meta a list", "meta a number", "pickle"]


@pytest.fixture
def good_cal(tmp_path: Path) -> Path:
    return save_calibration(small_calibration(), tmp_path / "cal.npz")


def _check_calibration(path: Path, capsys: pytest.CaptureFixture[str], *words: str) -> None:
    before = snapshot(path.parent)
    code, err = run(["calibrate", "check", str(path)], capsys)
    assert_refused(code, err, *words)
    assert snapshot(path.parent) == before


@pytest.mark.parametrize(("field", "value"), CAL_VALUES, ids=[f"{f}={v!r}" for f, v in CAL_VALUES])
def test_calibration_metadata_value(good_cal: Path, field: str, value: Any, capsys: pytest.CaptureFixture[str]) -> None:
    meta, contents = read_npz(good_cal)
    _set(meta, field, value)
    write_npz(good_cal, meta, contents, rehash=True)
    _check_calibration(good_cal, capsys, "polo calibrate")


@pytest.mark.parametrize("how", CAL_TAMPER)
def test_calibration_tampering_is_detected(good_cal: Path, how: str, capsys: pytest.CaptureFixture[str]) -> None:
    meta, contents = read_npz(good_cal)
    if how == "edit near/far threshold":
        meta["near_far"]["count_threshold"] = 7.5
    elif how == "edit gamma level":
        meta["near_far"]["gamma_level"] = 0.5
    elif how == "edit far distance":
        meta["far_distance_m"] = 3.0
    elif how == "remove meta_sha256":
        del meta["meta_sha256"]
    elif how == "remove sha256 entry":
        del meta["sha256"]
    elif how == "remove one array digest":
        del meta["sha256"]["far_h"]
    elif how == "edit metadata packets":
        meta["metadata"]["packets"] = 64
    elif how.startswith("version"):
        meta["version"] = {"version 1": 1, "version 99": 99, "version true": True}[how]
    write_npz(good_cal, meta, contents, rehash=False)
    _check_calibration(good_cal, capsys, "polo calibrate")


def test_removed_array_digests_are_refused_even_when_rehashed(good_cal: Path) -> None:
    meta, contents = read_npz(good_cal)
    contents["far_h"] = np.full_like(contents["far_h"], np.nan)
    del meta["sha256"]
    write_npz(good_cal, meta, contents, rehash=True)
    with pytest.raises(CalibrationError, match="SHA-256 list"):
        load_calibration(good_cal)


@pytest.mark.parametrize(("name", "how"), CAL_ARRAYS)
def test_calibration_array_values(good_cal: Path, name: str, how: str, capsys: pytest.CaptureFixture[str]) -> None:
    meta, contents = read_npz(good_cal)
    a = contents[name].copy()
    if how == "nan":
        a.flat[0] = np.nan
    elif how == "inf":
        a.flat[-1] = np.inf
    elif how == "zero":
        a[0] = 0
    elif how == "unsorted":
        a = a[::-1].copy()
    elif how == "beyond":
        a[-1] = 2.0
    elif how == "float":
        a = a.astype(float)
    elif how == "real":
        a = a.real.copy()
    contents[name] = a
    write_npz(good_cal, meta, contents, rehash=True)
    _check_calibration(good_cal, capsys, name)


@pytest.mark.parametrize("kind", CAL_FILES)
def test_calibration_file_kinds(tmp_path: Path, kind: str, capsys: pytest.CaptureFixture[str],
                                monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "cal.npz"
    words: tuple[str, ...] = ()
    if kind == "npy":
        path = tmp_path / "cal.npy"
        np.save(path, np.zeros(3))
        words = (".npy",)
    elif kind == "empty":
        path.write_bytes(b"")
        words = ("empty",)
    elif kind == "text":
        path.write_text("hello\n")
        words = ("not a POLO calibration",)
    elif kind == "folder":
        path.mkdir()
        (path / "keep").write_text("x")
        words = ("folder",)
    elif kind == "unreadable":
        save_calibration(small_calibration(), path)
        real_open = Path.open

        def deny(self: Path, *a: Any, **k: Any) -> Any:
            if self == path:
                raise PermissionError(13, "Permission denied", str(self))
            return real_open(self, *a, **k)

        monkeypatch.setattr(Path, "open", deny)
        words = ("permission",)
    elif kind == "truncated":
        save_calibration(small_calibration(), path)
        path.write_bytes(path.read_bytes()[:300])
        words = ("corrupt or truncated",)
    elif kind == "zip without meta":
        with zipfile.ZipFile(path, "w") as z:
            buf = io.BytesIO()
            np.save(buf, np.zeros(2))
            z.writestr("x.npy", buf.getvalue())
        words = ("no readable metadata",)
    elif kind == "meta not json":
        np.savez(path, meta=np.frombuffer(b"\xff\xfe{", dtype=np.uint8))
        words = ("no readable metadata",)
    elif kind == "meta a list":
        np.savez(path, meta=np.frombuffer(b"[1, 2]", dtype=np.uint8))
        words = ("not a table",)
    elif kind == "meta a number":
        np.savez(path, meta=np.frombuffer(b"12", dtype=np.uint8))
        words = ("not a table",)
    elif kind == "pickle":
        np.savez(path, meta=np.array([{"format": "polo-calibration"}], dtype=object))
    _check_calibration(path, capsys, *words)


def test_version_2_files_are_still_read(good_cal: Path) -> None:
    """The previous format (no metadata hash) loads, with every value still range-checked."""
    meta, contents = read_npz(good_cal)
    meta["version"] = 2
    del meta["meta_sha256"]
    write_npz(good_cal, meta, contents, rehash=False)
    assert load_calibration(good_cal, ARRAY).near_far == small_calibration().near_far
    meta["near_far"]["gamma_level"] = NAN
    write_npz(good_cal, meta, contents, rehash=False)
    with pytest.raises(CalibrationError, match="gamma_level"):
        load_calibration(good_cal)


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_calibration_written_with_the_umask(tmp_path: Path, umask: int) -> None:
    old = os.umask(umask)
    try:
        path = save_calibration(small_calibration(), tmp_path / "cal.npz")
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert [p.name for p in tmp_path.iterdir()] == ["cal.npz"]


_json = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                     lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
                     max_leaves=12)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(field=st.sampled_from(["metadata", "metadata.switch", "near_far", "ccc_distance_m", "far_distance_m",
                              "metadata.frequency_hz", "metadata.switch.order", "near_far.count_threshold"]),
       value=_json)
def test_calibration_metadata_reader_never_crashes(tmp_path: Path, field: str, value: Any) -> None:
    path = tmp_path / "h.npz"
    if not path.exists():
        save_calibration(small_calibration(), path)
    meta, contents = read_npz(path)
    _set(meta, field, value)
    bad = tmp_path / "bad.npz"
    write_npz(bad, meta, contents, rehash=True)
    try:
        cal = load_calibration(bad)
    except CalibrationError as exc:
        assert "\n" not in str(exc)
    else:  # a value that happens to be valid must really be valid
        rule = cal.near_far
        assert all(math.isfinite(v) for v in (rule.gamma_level, rule.count_threshold, rule.training_accuracy))


# ---- array files -------------------------------------------------------------------------------------------------


def _toml(old: str, new: str) -> str:
    assert old in DEFAULT_TOML, old
    return DEFAULT_TOML.replace(old, new, 1)


ARRAY_CASES: list[tuple[str, str, str]] = [
    ("misspelt key", _toml("spacing_m = 0.08", "spacing_m = 0.08\nspcing_m = 0.08"), "spcing_m"),
    ("unknown key", _toml("count = 11", "count = 11\ncolour = 'red'"), "colour"),
    ("unknown table", DEFAULT_TOML + "\n[extras]\nx = 1\n", "extras"),
    ("unknown top key", "frobnicate = 1\n" + DEFAULT_TOML, "frobnicate"),
    ("removed support wire key", _toml("count = 11", "count = 11\nsupport_wire_length_m = 0.07"),
     "support_wire_length_m"),
    ("count 11.9", _toml("count = 11", "count = 11.9"), "whole number"),
    ("count string", _toml("count = 11", "count = '11'"), "whole number"),
    ("count true", _toml("count = 11", "count = true"), "whole number"),
    ("segments 11.0", _toml("segments = 11 ", "segments = 11.0 "), "whole number"),
    ("spacing nan", _toml("spacing_m = 0.08", "spacing_m = nan"), "finite"),
    ("spacing inf", _toml("spacing_m = 0.08", "spacing_m = inf"), "finite"),
    ("frequency nan", _toml("frequency_hz = 922.0e6", "frequency_hz = nan"), "finite"),
    ("dipole -inf", _toml("dipole_length_m = 0.13", "dipole_length_m = -inf"), "finite"),
    ("radius nan", _toml("wire_radius_m = 0.0005", "wire_radius_m = nan"), "finite"),
    ("spread nan", _toml("length_spread_rel = 0.02", "length_spread_rel = nan"), "finite"),
    ("receiver nan", _toml("position_m = [0.0, -0.10, 0.0]", "position_m = [nan, -0.10, 0.0]"), "finite"),
    ("receiver inf", _toml("position_m = [0.0, -0.10, 0.0]", "position_m = [0.0, inf, 0.0]"), "finite"),
    ("receiver on element", _toml("position_m = [0.0, -0.10, 0.0]", "position_m = [0.0, 0.0, 0.0]"),
     "receiver.position_m"),
    ("receiver on element 1", _toml("position_m = [0.0, -0.10, 0.0]", "position_m = [-0.4, 0.0, 0.03]"),
     "receiver.position_m"),
    ("receiver too close", _toml("position_m = [0.0, -0.10, 0.0]", "position_m = [0.08, 0.003, 0.0]"),
     "receiver.position_m"),
    ("receiver two values", _toml("position_m = [0.0, -0.10, 0.0]", "position_m = [0.0, -0.10]"), "[x, y, z]"),
    ("receiver text", _toml("position_m = [0.0, -0.10, 0.0]", "position_m = ['a', 'b', 'c']"), "not a number"),
    ("receiver far away", _toml("position_m = [0.0, -0.10, 0.0]", "position_m = [0.0, -1e9, 0.0]"), "1 km"),
    ("load inf", _toml("shorted_ohm = [25.0, 7.0]", "shorted_ohm = [inf, 7.0]"), "finite"),
    ("load nan", _toml("open_ohm = [6.5, -98.0]", "open_ohm = [6.5, nan]"), "finite"),
    ("load huge", _toml("open_ohm = [6.5, -98.0]", "open_ohm = [6.5, 1e300]"), "Mohm"),
    ("load negative resistance", _toml("open_ohm = [6.5, -98.0]", "open_ohm = [-6.5, -98.0]"), "resistance"),
    ("load one value", _toml("open_ohm = [6.5, -98.0]", "open_ohm = [6.5]"), "[real, imag]"),
    ("load bool", _toml("open_ohm = [6.5, -98.0]", "open_ohm = [true, 1.0]"), "not a number"),
    ("table not a table", _toml("[receiver]\nposition_m = [0.0, -0.10, 0.0]", "receiver = 3"), "table"),
    ("missing count", _toml("count = 11\n", ""), "count"),
    ("name a number", _toml('name = "polo-11x8cm"', "name = 5"), "name"),
    ("schema 2", _toml("schema = 1", "schema = 2"), "schema"),
    ("schema true", _toml("schema = 1", "schema = true"), "schema"),
    ("not toml", "count = = 3\n", "not valid TOML"),
]


@pytest.mark.parametrize(("what", "text", "word"), ARRAY_CASES, ids=[c[0] for c in ARRAY_CASES])
def test_array_file(tmp_path: Path, what: str, text: str, word: str, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    before = snapshot(tmp_path)
    code, err = run(["board", "configure", "--port", "emulated", "--array", str(path)], capsys)
    assert_refused(code, err, word)
    assert snapshot(tmp_path) == before


def test_unknown_key_names_the_allowed_ones(tmp_path: Path) -> None:
    with pytest.raises(ArrayDefinitionError, match=r"did you mean 'spacing_m'.*allowed in \[elements\]: count"):
        parse_array(_toml("spacing_m = 0.08", "spacing_m = 0.08\nspcing_m = 0.08"), tmp_path / "a.toml")


def test_shipped_arrays_still_parse() -> None:
    for name in ("default", "strong-coupling"):
        a = load_array(name)
        assert not hasattr(a, "support_wire_length_m")


# ---- arguments ---------------------------------------------------------------------------------------------------

REC = "REC"  # replaced by a real recording path
ARG_CASES: list[list[str]] = [
    ["record", "--out", "OUT", "--duration-s", "nan"],
    ["record", "--out", "OUT", "--duration-s", "inf"],
    ["record", "--out", "OUT", "--duration-s", "-1"],
    ["record", "--out", "OUT", "--duration-s", "0"],
    ["record", "--out", "OUT", "--duration-s", "1e-9"],
    ["record", "--out", "OUT", "--duration-s", "abc"],
    ["record", "--out", "OUT", "--seed", "-1"],
    ["record", "--out", "OUT", "--seed", "1.5"],
    ["record", "--out", "OUT", "--range-m", "nan"],
    ["record", "--out", "OUT", "--range-m", "-2"],
    ["record", "--out", "OUT", "--theta-deg", "inf"],
    ["record", "--out", "OUT", "--rate", "0"],
    ["record", "--out", "OUT", "--rate", "nan"],
    ["record", "--out", "OUT", "--freq", "-1"],
    ["record", "--out", "OUT", "--gain", "nan"],
    ["record", "--out", "OUT", "--lo-offset=inf"],
    ["decode", REC, "--resample-hz", "0"],
    ["decode", REC, "--resample-hz", "nan"],
    ["decode", REC, "--blf-hz", "0"],
    ["decode", REC, "--blf-hz", "-250e3"],
    ["replay", REC, "--packets", "0"],
    ["eval", "tce", "--distance-m", "-1"],
    ["eval", "tce", "--distance-m", "nan"],
    ["eval", "tce", "--seed", "-1"],
    ["eval", "tce", "--directions-deg", "0,nan"],
    ["eval", "far", "--seed", "-7"],
    ["eval", "los", "--step-m", "0"],
    ["eval", "approach", "--seed", "-1"],
    ["board", "configure", "--port", "emulated", "--order", "1,x"],
    ["board", "configure", "--port", "emulated", "--order", "0,1,2"],
    ["board", "configure", "--port", "emulated", "--slot-us", "0"],
    ["board", "configure", "--port", "emulated", "--guard-us", "-1"],
    ["board", "configure", "--port", "emulated", "--count", "0"],
    ["board", "hold", "--port", "emulated", "-1"],
    ["bench", "link", "--count", "0"],
    ["bench", "decode", "--seconds", "nan"],
    ["bench", "decode", "--blf-hz", "0"],
    ["bench", "decode", "--sample-rate-hz", "inf"],
    ["bench", "decode", "--reads-per-s", "-1"],
    ["bench", "decode", "--snr-db", "nan"],
    ["bench", "decode", "--repeat", "0"],
    ["bench", "decode", "--seed", "-1"],
    ["bench", "rx", "--seconds", "0"],
    ["bench", "rx", "--sample-rate-hz", "0"],
    ["bench", "rx", "--seed", "-2"],
    ["bench", "e2e", "--block-s", "0"],
    ["bench", "e2e", "--seconds", "inf"],
    ["bench", "localize", "--repeats", "0"],
    ["bench", "firmware", "--steps", "-5"],
    ["run", "--emulated", "room", "--duration-s", "nan"],
    ["run", "--emulated", "room", "--seed", "-1"],
    ["run", "--emulated", "room", "--object-m", "nan,2"],
    ["demo", "--seed", "-1"],
    ["demo", "--object-m", "1,inf"],
    ["calibrate", "--seed", "-1"],
    ["calibrate", "--channel-mhz", "nan"],
    ["calibrate", "--positioner-timeout-s", "0"],
    ["calibrate", "check", "FILE", "--seed", "-1"],
]


@pytest.fixture(scope="module")
def small_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("rec") / "small"
    with SigmfWriter(base, sample_rate_hz=4e6, center_freq_hz=922e6) as w:
        w.write(np.zeros(20000, np.complex64))
    return base


@pytest.mark.parametrize("argv", ARG_CASES, ids=[" ".join(a) for a in ARG_CASES])
def test_argument(tmp_path: Path, argv: list[str], small_recording: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = [str(tmp_path / "out") if a == "OUT" else str(small_recording) if a == REC else
            str(tmp_path / "cal.npz") if a == "FILE" else a for a in argv]
    code, err = run(argv, capsys)
    assert_refused(code, err, "argument")
    assert list(tmp_path.iterdir()) == []


# ---- recordings --------------------------------------------------------------------------------------------------


def _recording(folder: Path, edit: Any = None, data_extra: bytes = b"") -> Path:
    base = folder / "rec"
    with SigmfWriter(base, sample_rate_hz=4e6, center_freq_hz=922e6,
                     extra_global={"polo:switch_config": {"slot_us": 50, "guard_us": 0, "count": 11,
                                                          "order": list(range(1, 12)), "marker": True,
                                                          "open_high": False}}) as w:
        w.write(np.zeros(20000, np.complex64))
    meta_path = base.with_suffix(".sigmf-meta")
    meta = json.loads(meta_path.read_text())
    if edit is not None:
        edit(meta)
        meta_path.write_text(json.dumps(meta))
    if data_extra:
        with open(base.with_suffix(".sigmf-data"), "ab") as fh:
            fh.write(data_extra)
    return base


def _g(key: str, value: Any) -> Any:
    return lambda m: m["global"].__setitem__(key, value)


def _c(key: str, value: Any) -> Any:
    return lambda m: m["captures"][0].__setitem__(key, value)


def _sw(key: str, value: Any) -> Any:
    return lambda m: m["global"]["polo:switch_config"].__setitem__(key, value)


REC_CASES: list[tuple[str, Any, str]] = [
    ("rate 1", _g("core:sample_rate", 1), "core:sample_rate"),
    ("rate 1e15", _g("core:sample_rate", 1e15), "core:sample_rate"),
    ("rate 0", _g("core:sample_rate", 0), "core:sample_rate"),
    ("rate -4e6", _g("core:sample_rate", -4e6), "core:sample_rate"),
    ("rate text", _g("core:sample_rate", "4e6"), "sample_rate"),
    ("rate true", _g("core:sample_rate", True), "sample_rate"),
    ("header bytes negative", _c("core:header_bytes", -16), "header_bytes"),
    ("header bytes beyond the file", _c("core:header_bytes", 10**12), "header_bytes"),
    ("header bytes text", _c("core:header_bytes", "8"), "header_bytes"),
    ("sample start negative", _c("core:sample_start", -1), "sample_start"),
    ("global index text", _c("core:global_index", "x"), "global_index"),
    ("frequency text", _c("core:frequency", "922e6"), "frequency"),
    ("num channels text", _g("core:num_channels", "one"), "channel"),
    ("num channels 2", _g("core:num_channels", 2), "channel"),
    ("datatype unknown", _g("core:datatype", "cf16_le"), "datatype"),
    ("switch config a list", _g("polo:switch_config", [50, 0, 11]), "switch_config"),
    ("switch config a number", _g("polo:switch_config", 5), "switch_config"),
    ("switch config text", _g("polo:switch_config", "slot 50"), "switch_config"),
    ("switch zero slot", _sw("order", [0] + list(range(2, 12))), "switch_config"),
    ("switch slot_us 0", _sw("slot_us", 0), "switch_config"),
    ("switch count 0", _sw("count", 0), "switch_config"),
    ("switch count -3", _sw("count", -3), "switch_config"),
    ("switch count inf", _sw("count", 1e309), "switch_config"),
    ("switch count 11.5", _sw("count", 11.5), "switch_config"),
    ("switch count text", _sw("count", "11"), "switch_config"),
    ("switch order a number", _sw("order", 5), "switch_config"),
    ("switch order floats", _sw("order", [1.5] * 11), "switch_config"),
    ("switch guard -1", _sw("guard_us", -1), "switch_config"),
    ("switch marker text", _sw("marker", "yes"), "switch_config"),
    ("reply blf nan", _g("polo:reply_format", {"blf_hz": NAN}), "polo:"),
    ("reply blf 0", _g("polo:reply_format", {"blf_hz": 0}), "polo:"),
    ("reply m 3", _g("polo:reply_format", {"blf_hz": 250e3, "m": 3}), "polo:"),
    ("reply a list", _g("polo:reply_format", [250e3]), "polo:"),
    ("run packets 0", _g("polo:run", {"packets": 0}), "polo:"),
    ("run block nan", _g("polo:run", {"block_s": NAN}), "polo:"),
    ("run epcs a number", _g("polo:run", {"epcs": 5}), "polo:"),
]


@pytest.mark.parametrize(("what", "edit", "word"), REC_CASES, ids=[c[0] for c in REC_CASES])
def test_recording(tmp_path: Path, what: str, edit: Any, word: str, capsys: pytest.CaptureFixture[str]) -> None:
    base = _recording(tmp_path, edit)
    before = snapshot(tmp_path)
    code, err = run(["replay", str(base), "--json"], capsys)
    assert_refused(code, err, word)
    assert snapshot(tmp_path) == before


def _content(x: np.ndarray, declared: dict[str, Any] | None = None, cut_bytes: int = 0) -> Any:
    """A recording of the reader signal ``x`` whose metadata then declares ``declared`` or whose data loses its
    last ``cut_bytes``."""
    def make(folder: Path) -> Path:
        base = folder / "rec"
        with SigmfWriter(base, sample_rate_hz=4e6, center_freq_hz=922e6) as w:
            w.write(x)
        meta_path = base.with_suffix(".sigmf-meta")
        meta = json.loads(meta_path.read_text())
        meta["global"].update(declared or {})
        meta_path.write_text(json.dumps(meta))
        data = base.with_suffix(".sigmf-data")
        if cut_bytes:
            data.write_bytes(data.read_bytes()[:-cut_bytes])
        return base
    return make


_SIGNAL = reader_signal(4e6, seconds=0.005)
CONTENT_CASES: list[tuple[str, Any, str]] = [
    ("datatype ci16 for cf32", _content(_SIGNAL, {"core:datatype": "ci16_le"}), "core:datatype"),
    ("datatype ci8 for cf32", _content(_SIGNAL, {"core:datatype": "ci8"}), "core:datatype"),
    ("datatype cf64 for cf32", _content(_SIGNAL, {"core:datatype": "cf64_le"}), "core:datatype"),
    ("rate half the real one", _content(_SIGNAL, {"core:sample_rate": 2e6}), "core:sample_rate"),
    ("rate three times the real one", _content(_SIGNAL, {"core:sample_rate": 12e6}), "core:sample_rate"),
    ("rate 10 % high", _content(_SIGNAL, {"core:sample_rate": 4.4e6}), "core:sample_rate"),
    ("data shorter than declared", _content(_SIGNAL, cut_bytes=8 * 500), "shorter"),
    ("data with a partial last sample", _content(_SIGNAL, cut_bytes=3), "whole number"),
    ("data longer than declared", _content(_SIGNAL, {"polo:sample_count": _SIGNAL.size - 500}), "longer"),
]


@pytest.mark.parametrize(("what", "make", "word"), CONTENT_CASES, ids=[c[0] for c in CONTENT_CASES])
def test_recording_content(tmp_path: Path, what: str, make: Any, word: str,
                           capsys: pytest.CaptureFixture[str]) -> None:
    base = make(tmp_path)
    before = snapshot(tmp_path)
    for command in (["replay", str(base), "--json"], ["decode", str(base), "--json"]):
        code, err = run(command, capsys)
        assert_refused(code, err, word)
    assert snapshot(tmp_path) == before


def test_header_bytes_up_to_the_end_of_the_file_is_refused_as_shorter(tmp_path: Path) -> None:
    base = _recording(tmp_path, _c("core:header_bytes", 20000 * 8))
    with pytest.raises(RecordingError, match=r"shorter than its metadata declares \(0 samples"):
        SigmfSource(base)


@settings(max_examples=100, deadline=None)
@given(sw=_json)
def test_switch_config_reader_never_crashes(sw: Any) -> None:
    try:
        cfg = switch_config_from({"polo:switch_config": sw}, ARRAY)
    except RecordingError as exc:
        assert "\n" not in str(exc)
    else:
        assert sorted(cfg.element_order) == list(range(1, cfg.count + 1))


@settings(max_examples=100, deadline=None)
@given(rf=_json, run_=_json)
def test_receiver_config_reader_never_crashes(rf: Any, run_: Any) -> None:
    try:
        receiver_config_from({"polo:reply_format": rf, "polo:run": run_}, 4e6, ARRAY)
    except PoloError as exc:
        assert "\n" not in str(exc)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(["core:sample_rate", "core:num_channels", "polo:sample_count"]), value=_json)
def test_sigmf_global_reader_never_crashes(tmp_path: Path, key: str, value: Any) -> None:
    base = tmp_path / "h"
    if not base.with_suffix(".sigmf-meta").exists():
        with SigmfWriter(base, sample_rate_hz=4e6, center_freq_hz=922e6) as w:
            w.write(np.zeros(100, np.complex64))
    meta = json.loads(base.with_suffix(".sigmf-meta").read_text())
    meta["global"][key] = value
    bad = tmp_path / "bad"
    bad.with_suffix(".sigmf-meta").write_text(json.dumps(meta))
    bad.with_suffix(".sigmf-data").write_bytes(base.with_suffix(".sigmf-data").read_bytes())
    try:
        src = SigmfSource(bad)
    except RecordingError as exc:
        assert "\n" not in str(exc)
    else:
        assert 1e3 <= src.sample_rate_hz <= 1e9


# ---- the corpus --------------------------------------------------------------------------------------------------

CORPUS = ([f"calibration value {f}={v!r}" for f, v in CAL_VALUES] + [f"calibration {t}" for t in CAL_TAMPER]
          + [f"calibration array {n} {h}" for n, h in CAL_ARRAYS] + [f"calibration file {k}" for k in CAL_FILES]
          + [f"array {c[0]}" for c in ARRAY_CASES] + [" ".join(a) for a in ARG_CASES]
          + [f"recording {c[0]}" for c in REC_CASES] + [f"recording {c[0]}" for c in CONTENT_CASES])


def test_corpus_size() -> None:
    assert len(CORPUS) == len(set(CORPUS)) >= 200


def test_metadata_dataclass_fields_are_all_checked() -> None:
    """Every field of the metadata is in the reader's table (a new field must get its check)."""
    assert fileformat._METADATA_KEYS == {f.name for f in dataclasses.fields(CalibrationMetadata)}

"""SigMF recordings: a reading source and a streaming writer (the sigmf package parses the metadata).

Conventions of POLO recordings, beyond the SigMF core: the global ``polo:sample_count`` is the number of
samples written (so truncation is detected exactly), and an annotation labelled ``overflow`` at sample k
(length 0) says samples were dropped just before k. Other ``polo:*`` global fields carry the capture's
gain, array definition hash and switch configuration (see ``metadata``).

What the content can check is checked when a recording is opened, each mismatch one line
(`RecordingError`): a data file longer or shorter than the metadata declares (``polo:sample_count``, capture
and annotation positions) or not a whole number of samples; a declared datatype the content does not look like
(NaN, or values that change like random bits where another datatype reads a smooth signal: read as the wrong
datatype, a sample's low-order bytes become values of their own); a declared sample rate the reader's commands
contradict (every Gen2 reader command starts with a 12.5 us +- 5 % delimiter, so its length in samples gives
the real rate). A data file whose SHA-512 does not match the metadata (damaged bits, the length right) is
opened anyway: the problem is listed in ``problems`` and in ``metadata["problems"]``.

The writer streams into ``NAME.sigmf-data.part``, held under an exclusive lock (``flock``) while it writes, and
renames it into place at the end. A ``.part`` that nobody holds is what a killed recording left: the next
recording to that name says so and leaves it for the user to keep or delete.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from polo.errors import RecordingError
from polo.sdr.gen2.timing import DELIMITER_S
from polo.sdr.sources.base import Chunk

# SigMF datatype -> (numpy scalar type of one component pair, scale to full scale 1.0)
_DATATYPES: dict[str, tuple[str, float]] = {
    "cf32_le": ("<f4", 1.0),
    "cf64_le": ("<f8", 1.0),
    "ci16_le": ("<i2", 1.0 / 32768.0),
    "ci8": ("i1", 1.0 / 128.0),
}
_HASH_LIMIT_BYTES = 512 * 1024 * 1024
# The sample rates a recording may declare: below, not one reader command fits a sample; above, no SDR.
MIN_SAMPLE_RATE_HZ = 1e3
MAX_SAMPLE_RATE_HZ = 1e9
OVERFLOW_LABEL = "overflow"
BYTES_PER_SAMPLE = 8  # cf32_le, what the writer stores
# Free space a recording leaves on its disk: below it, the writer stops and keeps what it has.
DISK_RESERVE_BYTES = 64 * 1024 * 1024
_DISK_CHECK_BYTES = 256 * 1024 * 1024  # how often (in bytes written) a long recording looks at the free space
# The content checks look at the recording's first samples: the datatype's at enough for stable statistics, the
# rate's at enough for tens of reader commands up to 25 MS/s (a reader sends one about every millisecond).
DATATYPE_PROBE_SAMPLES = 1 << 16
RATE_PROBE_SAMPLES = 1 << 19
# A reading of the samples this smooth (`roughness`; white noise is 1) is a signal, not random bits.
SMOOTH_ROUGHNESS = 0.1
# The declared rate may differ from the one the reader's delimiters give by Gen2's +-5 %, 1 % of measurement and
# half a sample of the delimiter's length (its two edges are located to a fraction of a sample).
RATE_TOLERANCE = 0.06
MIN_COMMANDS = 3


class DiskFullError(RecordingError):
    """The recording's disk is (nearly) full: what was written so far is kept as a valid recording."""


def _gib(n: float) -> str:
    return f"{n / 2**30:.2f} GiB"


def require_free_space(folder: Path, samples: int) -> None:
    """Refuse, before anything is recorded, a recording of ``samples`` that its disk cannot hold."""
    need = samples * BYTES_PER_SAMPLE + DISK_RESERVE_BYTES
    free = shutil.disk_usage(folder).free
    if free < need:
        raise RecordingError(f"{samples} samples need {_gib(need)} at {folder} but only {_gib(free)} is free: free "
                             "some space, record to another disk or record less")


def recording_paths(path: str | os.PathLike[str]) -> tuple[Path, Path]:
    """(meta, data) paths of a recording given either file or the common base name.

    Only SigMF's own suffixes are replaced: ``run.1`` and ``run.2`` are two recordings, not one.
    """
    p = Path(path)
    base = p.with_suffix("") if p.suffix in (".sigmf-meta", ".sigmf-data", ".sigmf") else p
    return base.with_name(base.name + ".sigmf-meta"), base.with_name(base.name + ".sigmf-data")


def _check_whole(name: str, what: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise RecordingError(f"{name}: {what} is {value!r}, not a whole number of zero or more; fix the metadata "
                             "or re-record it")
    return value


def _check_capture(name: str, k: int, cap: dict) -> None:
    """Refuse a capture segment whose fields the reader would misuse (negative skips, non-numbers)."""
    for key in ("core:sample_start", "core:global_index", "core:header_bytes"):
        if key in cap:
            _check_whole(name, f"capture {k}'s {key}", cap[key])
    freq = cap.get("core:frequency", 0.0)
    if isinstance(freq, bool) or not isinstance(freq, int | float) or not np.isfinite(freq):
        raise RecordingError(f"{name}: capture {k}'s core:frequency is {freq!r}, not a finite number in Hz; fix "
                             "the metadata or re-record it")


def _check_file(path: Path, what: str, advice: str) -> None:
    """A missing file, a folder, a pipe or device and an unreadable file each get their own line."""
    if not path.exists():
        raise RecordingError(f"{what} not found: {advice}")
    if path.is_dir():
        raise RecordingError(f"{what} is a folder, not a file: {advice}")
    if not path.is_file():
        raise RecordingError(f"{what} is not a regular file (a pipe, socket or device): copy the recording into a "
                             "file and give that")
    if not os.access(path, os.R_OK):
        raise RecordingError(f"{what} cannot be read (permission denied): check its permissions")


def _precheck(meta_path: Path) -> None:
    """Refuse, in one line, the metadata values the sigmf package or the reader would trip over: the file must be
    a JSON table, the datatype one we read, one channel, a plausible rate, whole non-negative sample positions."""
    name = meta_path.name
    text = meta_path.read_bytes()
    if not text.strip():
        raise RecordingError(f"{name} is empty: give the recording's .sigmf-meta file or re-record it")
    try:
        raw = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordingError(f"{name} is not valid SigMF metadata (not JSON: {exc.__class__.__name__}): give the "
                             "recording's .sigmf-meta file or re-record it") from None
    glob = raw.get("global") if isinstance(raw, dict) else None
    if not isinstance(glob, dict):
        raise RecordingError(f"{name} has no 'global' table: it is not SigMF metadata; give the .sigmf-meta file")
    datatype = glob.get("core:datatype")
    if datatype not in _DATATYPES:
        raise RecordingError(f"{name}: datatype {datatype!r} is not supported: use one of {', '.join(_DATATYPES)}")
    channels = glob.get("core:num_channels", 1)
    if channels != 1 or isinstance(channels, bool):
        raise RecordingError(f"{name}: core:num_channels is {channels!r}; only single-channel recordings are "
                             "supported, record one channel")
    rate = glob.get("core:sample_rate")
    if isinstance(rate, bool) or not isinstance(rate, int | float):
        raise RecordingError(f"{name}: core:sample_rate is missing or not a number; write the capture's rate in "
                             "S/s into the metadata or re-record it")
    if not MIN_SAMPLE_RATE_HZ <= rate <= MAX_SAMPLE_RATE_HZ:  # also refuses NaN
        raise RecordingError(f"{name}: core:sample_rate {rate:g} S/s is outside {MIN_SAMPLE_RATE_HZ:g}.."
                             f"{MAX_SAMPLE_RATE_HZ:g} S/s; fix the metadata or re-record it")
    captures = raw.get("captures", [])
    annotations = raw.get("annotations", [])
    if not isinstance(captures, list) or not all(isinstance(c, dict) for c in captures):
        raise RecordingError(f"{name}: 'captures' is not a list of tables; fix the metadata or re-record it")
    if not isinstance(annotations, list) or not all(isinstance(a, dict) for a in annotations):
        raise RecordingError(f"{name}: 'annotations' is not a list of tables; fix the metadata or re-record it")
    for k, cap in enumerate(captures):
        _check_capture(name, k, cap)
    for a in annotations:
        for key in ("core:sample_start", "core:sample_count"):
            if key in a:
                _check_whole(name, f"an annotation's {key}", a[key])


def _as_samples(data: bytes, datatype: str) -> np.ndarray:
    """The whole samples in ``data`` read as ``datatype``, complex128, unscaled."""
    component = np.dtype(_DATATYPES[datatype][0])
    size = 2 * component.itemsize
    with np.errstate(all="ignore"):   # another datatype's bytes may read as NaN; the caller looks for them
        pairs = np.frombuffer(data[: len(data) - len(data) % size], dtype=component).astype(np.float64)
        return pairs[0::2] + 1j * pairs[1::2]


def roughness(x: np.ndarray) -> float | None:
    """How much the samples ``x`` change from one to the next: mean |x[n+1] - x[n]|^2 / (2 mean |x|^2), about 1
    for white noise and far below for a sampled signal with a carrier (None: no power, or values that are not
    finite numbers)."""
    with np.errstate(all="ignore"):
        power = float(np.mean(np.abs(x) ** 2)) if x.size > 1 else 0.0
        if not (np.isfinite(power) and power > 0.0):
            return None
        return float(np.mean(np.abs(np.diff(x)) ** 2) / (2.0 * power))


def _datatype_problem(data: bytes, datatype: str) -> str | None:
    """Why the bytes ``data`` are not IQ of ``datatype`` (another datatype's bytes), or None.

    Read as the wrong datatype, a recording's low-order bytes land in the values as random bits: they change
    like white noise from sample to sample, while the right datatype shows the carrier's smooth signal.
    """
    x = _as_samples(data, datatype)
    if not np.all(np.isfinite(x)):
        return "holds values that are not finite numbers (NaN or infinite)"
    declared = roughness(x)
    if declared is None:
        return None
    others = {d: roughness(_as_samples(data, d)) for d in _DATATYPES if d != datatype}
    smooth = {d: r for d, r in others.items() if r is not None and r < SMOOTH_ROUGHNESS and r < 0.5 * declared}
    if not smooth:
        return None
    best = min(smooth, key=lambda d: smooth[d])
    like = ", like random bits" if declared > 0.5 else ""
    return f"changes {declared / smooth[best]:.0f} times more from one sample to the next than read as {best}{like}"


def delimiter_rate_hz(x: np.ndarray) -> float | None:
    """The sample rate the reader's commands in ``x`` imply: the median length, in samples, of their delimiters
    over Gen2's 12.5 us (None: fewer than :data:`MIN_COMMANDS` commands found).

    A command is found without assuming a rate: a low pulse (the delimiter), then two rising-edge intervals in
    RTcal / Tari = 2.5-3 (data-0, RTcal), each with a low pulse of at most about half a Tari, and a delimiter
    0.5-2 Tari long (12.5 us against Tari 6.25-25 us). Edges are located at the envelope's mid level.
    """
    env = np.abs(x).astype(np.float64)
    if env.size < 16:
        return None
    high, low_level = np.percentile(env, [90.0, 0.5])
    if high <= 0.0 or high - low_level < 0.3 * high:
        return None
    threshold = 0.5 * (high + low_level)
    step = np.diff((env < threshold).astype(np.int8))

    def edges(kind: int) -> np.ndarray:
        idx = np.flatnonzero(step == kind) + 1
        before, after = env[idx - 1], env[idx]
        return idx - 1 + np.clip((before - threshold) / np.where(before != after, before - after, 1.0), 0.0, 1.0)

    falls, rises = edges(1), edges(-1)
    pair = np.searchsorted(rises, falls)
    keep = pair < rises.size
    falls, rises = falls[keep], rises[pair[keep]]
    if rises.size < 4:
        return None
    low = rises - falls
    period = np.diff(rises)
    tari, rtcal, delim = period[:-2], period[1:-1], low[:-3]
    ok = ((rtcal >= 2.45 * tari) & (rtcal <= 3.05 * tari) & (delim >= 0.45 * tari) & (delim <= 2.1 * tari)
          & (low[1:-2] <= 0.55 * tari) & (low[2:-1] <= 0.55 * tari) & (period[2:] <= 3.05 * rtcal))
    found = delim[ok]
    if found.size < MIN_COMMANDS:
        return None
    median = float(np.median(found))
    if np.mean(np.abs(found / median - 1.0) < 0.05) < 0.5:   # no consistent delimiter length: not commands
        return None
    return median / DELIMITER_S


def _check_datatype(name: str, datatype: str, data: bytes) -> None:
    """Refuse a recording whose first samples (``data``, bytes) contradict its declared datatype."""
    why = _datatype_problem(data, datatype)
    if why is not None:
        raise RecordingError(f"{name}: read as {datatype} the data {why}: the declared core:datatype is likely "
                             "wrong; fix it or re-record")


def _check_rate(name: str, probe: np.ndarray, rate_hz: float) -> None:
    """Refuse a recording whose first samples ``probe`` hold reader commands that contradict its declared rate."""
    implied = delimiter_rate_hz(probe)
    tolerance = RATE_TOLERANCE + 0.5 / (implied * DELIMITER_S) if implied is not None else 0.0
    if implied is not None and abs(implied / rate_hz - 1.0) > tolerance:
        twice = any(abs(implied / rate_hz - f) < tolerance * f for f in (0.5, 2.0))
        hint = " (or core:datatype, if its sample size is half or twice the right one)" if twice else ""
        raise RecordingError(f"{name}: the reader's commands say the sample rate is {implied / 1e6:.4g} MS/s (their "
                             f"12.5 us delimiters last {implied * DELIMITER_S:.1f} samples), not the declared "
                             f"{rate_hz / 1e6:.4g} MS/s: fix core:sample_rate{hint} or re-record")


def _check_length(name: str, n: int, declared: object, captures: list[dict], annotations: list[dict]) -> None:
    """Refuse data longer or shorter than the metadata says (``polo:sample_count``, capture and annotation
    positions)."""
    if isinstance(declared, int) and not isinstance(declared, bool) and declared != n:
        what = "shorter" if declared > n else "longer"
        advice = ("copy the recording again or re-record it" if declared > n
                  else "data was appended after the recording closed; give the recording as written")
        raise RecordingError(f"{name}: the data is {what} than its metadata declares ({n} samples, "
                             f"polo:sample_count {declared}): {advice}")
    starts = [("capture", int(c.get("core:sample_start", 0))) for c in captures]
    starts += [("annotation", int(a.get("core:sample_start", 0))) for a in annotations]
    beyond = [(what, at) for what, at in starts if at > n]
    if beyond:
        what, at = max(beyond, key=lambda w: w[1])
        article = "an" if what == "annotation" else "a"
        raise RecordingError(f"{name}: the data is shorter than its metadata declares ({article} {what} at sample "
                             f"{at}, {n} samples present): copy the recording again or re-record it")


class SigmfSource:
    """Samples of a single-channel SigMF recording, in chunks, as complex64."""

    def __init__(self, path: str | os.PathLike[str], *, verify_checksum: bool = True) -> None:
        from sigmf import sigmffile  # noqa: PLC0415 - keep `import polo.sdr.sources` light

        meta_path, data_path = recording_paths(path)
        _check_file(meta_path, f"recording metadata {meta_path}", "give the .sigmf-meta file")
        _check_file(data_path, f"recording data {data_path}", f"it must sit beside {meta_path.name}")
        if data_path.stat().st_size == 0:
            raise RecordingError(f"{data_path.name} is empty: the recording holds no samples; re-record it")
        _precheck(meta_path)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self._sigmf = sigmffile.fromfile(str(meta_path), skip_checksum=True)
        except (ValueError, KeyError, OSError) as exc:
            raise RecordingError(f"{meta_path.name} is not valid SigMF metadata ({exc}): re-record it") from exc
        except Exception as exc:  # the sigmf package raises its own error types for schema problems
            raise RecordingError(f"{meta_path.name} is not a usable SigMF recording ({exc})") from exc
        glob = self._sigmf.get_global_info()
        datatype = str(glob.get("core:datatype", ""))
        rate = glob["core:sample_rate"]
        component, self._scale = _DATATYPES[datatype]
        self._component = np.dtype(component)
        self._rate = float(rate)
        captures = self._sigmf.get_captures()
        self._freq = float(captures[0].get("core:frequency", 0.0)) if captures else 0.0
        self._global = dict(glob)
        self._captures = [dict(cap) for cap in captures]
        self.problems: list[str] = []
        sample_bytes = 2 * self._component.itemsize
        # core:offset only labels the first index; a capture's core:header_bytes is a real byte skip.
        offset = int(captures[0].get("core:header_bytes", 0)) if captures else 0
        size = data_path.stat().st_size
        if offset > size:
            raise RecordingError(f"{meta_path.name}: core:header_bytes {offset} lies beyond the {size}-byte data "
                                 "file; fix the capture's core:header_bytes or give the matching .sigmf-data")
        self._n = (size - offset) // sample_bytes
        with data_path.open("rb") as fh:
            fh.seek(offset)
            head = fh.read(DATATYPE_PROBE_SAMPLES * sample_bytes)
        # A wrong datatype also makes the length wrong: it is named first, being the cause.
        _check_datatype(meta_path.name, datatype, head)
        if (size - offset) % sample_bytes:
            raise RecordingError(f"{data_path.name}: its {size - offset} bytes of samples are not a whole number of "
                                 f"{datatype} samples ({sample_bytes} bytes each): the declared core:datatype is "
                                 "wrong or the file is cut short; fix the metadata or copy the recording again")
        _check_length(meta_path.name, self._n, glob.get("polo:sample_count"), self._captures,
                      [dict(a) for a in self._sigmf.get_annotations()])
        sha = glob.get("core:sha512")
        if verify_checksum and isinstance(sha, str) and size <= _HASH_LIMIT_BYTES:
            digest = hashlib.sha512()
            with data_path.open("rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    digest.update(block)
            if digest.hexdigest() != sha.lower():
                self.problems.append("corrupt or truncated: the data's SHA-512 does not match the metadata")
        self._data = (
            np.memmap(data_path, dtype=self._component, mode="r", offset=offset, shape=(2 * self._n,))
            if self._n
            else np.zeros(0, dtype=self._component)
        )
        # Capture segments map file positions to the recorder's sample clock (``core:global_index`` jumps where
        # samples were dropped): a segment's start is a gap, like a recorded ``overflow`` annotation.
        self._segments = np.array(sorted((int(cap.get("core:sample_start", 0)),
                                          int(cap.get("core:global_index", cap.get("core:sample_start", 0))))
                                         for cap in captures) or [(0, 0)], dtype=np.int64)
        self._overflows = np.array(
            sorted(
                {int(a.get("core:sample_start", 0)) for a in self._sigmf.get_annotations()
                 if a.get("core:label") == OVERFLOW_LABEL}
                | {int(start) for start in self._segments[1:, 0]}
            ),
            dtype=np.int64,
        )
        self._pos = 0
        self.meta_path, self.data_path = meta_path, data_path
        _check_rate(meta_path.name, self._convert(0, min(self._n, RATE_PROBE_SAMPLES)), self._rate)

    @property
    def sample_rate_hz(self) -> float:
        return self._rate

    @property
    def center_freq_hz(self) -> float:
        return self._freq

    @property
    def sample_count(self) -> int:
        """Whole samples readable."""
        return self._n

    @property
    def metadata(self) -> dict[str, Any]:
        out = {k: v for k, v in self._global.items() if k != "core:sha512"}
        out["source"] = "sigmf"
        out["problems"] = list(self.problems)
        return out

    def read_all(self) -> np.ndarray:
        """Every readable sample, complex64."""
        return self._convert(0, self._n)

    def samples(self, start: int, stop: int) -> np.ndarray:
        """Samples [start, stop) clipped to what is readable, complex64 (random access)."""
        a = min(max(int(start), 0), self._n)
        return self._convert(a, min(max(int(stop), a), self._n))

    def _convert(self, a: int, b: int) -> np.ndarray:
        pairs = np.asarray(self._data[2 * a : 2 * b], dtype=np.float32)
        out = (pairs[0::2] + 1j * pairs[1::2]).astype(np.complex64)
        if self._scale != 1.0:
            out *= np.float32(self._scale)
        return out

    def read(self, n: int) -> Chunk:
        """The next ``n`` samples (fewer at the end, and a chunk stops at a recorded overflow)."""
        a = self._pos
        b = min(a + max(int(n), 0), self._n)
        later = self._overflows[self._overflows > a]
        if later.size and later[0] < b:
            b = int(later[0])
        overflow = bool(np.any(self._overflows == a)) and a > 0
        self._pos = b
        return Chunk(
            samples=self._convert(a, b), start_sample=self.global_index(a), overflow_before=overflow,
            end_of_stream=b >= self._n,
        )

    def global_index(self, position: int) -> int:
        """The recorder's sample index of the file's sample ``position`` (they differ after dropped samples)."""
        k = int(np.searchsorted(self._segments[:, 0], position, side="right")) - 1
        start, index = self._segments[max(k, 0)]
        return int(index + position - start)

    @property
    def start_utc(self) -> str | None:
        """``core:datetime`` of the first capture segment (ISO 8601 UTC), when the recording has it."""
        value = self._captures[0].get("core:datetime") if self._captures else None
        return value if isinstance(value, str) else None


def _claim(part: Path, meta_path: Path) -> Any:
    """Open the recording's ``.part`` for writing, exclusively locked for as long as it is open; a ``.part``
    another recording holds, or one a killed recording left (nobody holds it), is refused untouched."""
    left = meta_path.with_name(meta_path.name + ".part")
    if left.exists():
        raise RecordingError(f"{left} is left by a recording killed while it closed: its data is "
                             f"{part.with_suffix('')}; rename it to {meta_path.name} to keep that recording, or "
                             "delete it")
    try:
        fd = os.open(part, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o666)
    except FileExistsError:
        fd = os.open(part, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RecordingError(f"another recording is writing {part.with_suffix('')} now: wait for it to end or "
                                 "choose another --out") from None
        finally:
            os.close(fd)
        raise RecordingError(f"{part} holds {part.stat().st_size // BYTES_PER_SAMPLE} samples of a recording that "
                             "was killed (no metadata was written): delete it, or move it away, to record here"
                             ) from None
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    return os.fdopen(fd, "wb")


class SigmfWriter:
    """Streams complex64 chunks into a SigMF recording, written atomically on :meth:`close`.

    Data go to a temporary file beside the target, annotations to another (memory stays bounded over a long
    run); ``close`` writes the metadata (with SHA-512 and ``polo:sample_count``) and moves both into place
    with ``os.replace``. A chunk whose ``start_sample`` is not the one after the previous (samples were
    dropped) opens a new capture segment with its ``core:global_index``. Interrupting a recording (Ctrl-C)
    keeps what was recorded, as a valid shorter recording, and so does a disk that fills up (the writer stops
    while some space is left); any other error, or an interruption before the first sample, discards it.
    ``expected_samples`` refuses at once a recording its disk cannot hold. The data's temporary is claimed
    (locked) when the writer is made, so a path it cannot have is refused before any work.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        sample_rate_hz: float,
        center_freq_hz: float,
        extra_global: dict[str, Any] | None = None,
        description: str = "",
        start_utc: str | Callable[[], str] | None = None,
        expected_samples: int | None = None,
    ) -> None:
        self.meta_path, self.data_path = recording_paths(path)
        if expected_samples is not None:
            require_free_space(self.data_path.parent, expected_samples)
        self._unchecked_bytes = 0
        self._tmp_data = self.data_path.with_name(self.data_path.name + ".part")
        self._tmp_notes = self.meta_path.with_name(self.meta_path.name + ".annotations.part")
        self._fh = _claim(self._tmp_data, self.meta_path)
        self._notes = self._tmp_notes.open("w")
        # The data's hash and sample count change together, in one assignment: an interruption (Ctrl-C) between
        # a chunk's write and its bookkeeping leaves them agreeing, and `close` cuts the file to the count.
        self._written: tuple[Any, int] = (hashlib.sha512(), 0)
        self._next: int | None = None
        self._freq = float(center_freq_hz)
        self._captures: list[dict[str, Any]] = []
        self._start_utc = start_utc
        self._global: dict[str, Any] = {
            "core:datatype": "cf32_le",
            "core:sample_rate": float(sample_rate_hz),
            "core:version": "1.0.0",
            "core:num_channels": 1,
            "core:recorder": "polo",
            "core:extensions": [{"name": "polo", "version": "1.0.0", "optional": True}],
        }
        if description:
            self._global["core:description"] = description
        self._global.update(extra_global or {})

    @property
    def sample_count(self) -> int:
        return self._written[1]

    def update_global(self, fields: dict[str, Any]) -> None:
        """Global fields known only as the recording goes (the reader's link parameters, the final status)."""
        self._global.update(fields)

    def write(self, samples: np.ndarray, *, overflow_before: bool = False, start_sample: int | None = None) -> None:
        """Append ``samples``; ``start_sample`` is their index on the source's clock (a jump opens a segment),
        ``overflow_before`` marks samples lost just before them when the clock does not show it."""
        count = self._written[1]
        index = count if start_sample is None else int(start_sample)
        if not self._captures or (self._next is not None and index != self._next):
            capture: dict[str, Any] = {"core:sample_start": count, "core:global_index": index,
                                       "core:frequency": self._freq}
            if not self._captures and self._start_utc is not None:
                # A callable is asked at the first write: a live stream's first sample time is known by then.
                start = self._start_utc
                capture["core:datetime"] = start() if callable(start) else start
            self._captures.append(capture)
        elif overflow_before and count:
            self.annotate(count, 0, OVERFLOW_LABEL)
        data = np.ascontiguousarray(samples, dtype=np.complex64).tobytes()
        self._unchecked_bytes += len(data)
        if self._unchecked_bytes >= _DISK_CHECK_BYTES:
            self._unchecked_bytes = 0
            free = shutil.disk_usage(self.data_path.parent).free
            if free < DISK_RESERVE_BYTES + len(data):
                raise DiskFullError(f"the disk of {self.data_path} is nearly full ({_gib(free)} free): the recording "
                                    f"stops here and keeps its first {count} samples")
        digest = self._written[0].copy()
        digest.update(data)
        n = len(data) // BYTES_PER_SAMPLE
        self._fh.write(data)
        self._written = (digest, count + n)
        self._next = index + n

    def annotate(self, sample_start: int, sample_count: int, label: str, **fields: Any) -> None:
        """An annotation over file samples [sample_start, sample_start + sample_count)."""
        note = {"core:sample_start": int(sample_start), "core:sample_count": int(sample_count), "core:label": label}
        note.update(fields)
        self._notes.write(json.dumps(note) + "\n")

    def file_position(self, start_sample: int) -> int:
        """The file position of sample ``start_sample`` of the source's clock (in the current segment)."""
        if not self._captures:
            return int(start_sample)
        last = self._captures[-1]
        return int(last["core:sample_start"] + start_sample - last["core:global_index"])

    def close(self) -> None:
        digest, count = self._written
        self._fh.flush()
        self._fh.truncate(count * BYTES_PER_SAMPLE)   # a chunk an interruption cut short is not kept
        os.fsync(self._fh.fileno())
        self._fh.close()
        self._notes.close()
        notes = []
        with open(self._tmp_notes) as fh:
            for line in fh:
                try:
                    notes.append(json.loads(line))
                except json.JSONDecodeError:   # the last line, cut short by an interruption
                    continue
        notes = sorted((a for a in notes if a["core:sample_start"] <= count), key=lambda a: a["core:sample_start"])
        meta = {
            "global": {**self._global, "core:sha512": digest.hexdigest(), "polo:sample_count": count},
            "captures": self._captures or [{"core:sample_start": 0, "core:frequency": self._freq}],
            "annotations": notes,
        }
        tmp_meta = self.meta_path.with_name(self.meta_path.name + ".part")
        with open(tmp_meta, "w") as f:
            f.write(json.dumps(meta, indent=2) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(self._tmp_data, self.data_path)
        os.replace(tmp_meta, self.meta_path)
        self._tmp_notes.unlink(missing_ok=True)

    def discard(self) -> None:
        """Drop the recording (nothing replaces an older one at the path)."""
        self._fh.close()
        self._notes.close()
        self._tmp_data.unlink(missing_ok=True)
        self._tmp_notes.unlink(missing_ok=True)

    def __enter__(self) -> SigmfWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        # An interruption keeps what was recorded; before the first sample there is nothing to keep, and an older
        # recording at the path stays.
        if exc_type is None or (issubclass(exc_type, KeyboardInterrupt | DiskFullError) and self.sample_count):
            self.close()
        else:
            self.discard()

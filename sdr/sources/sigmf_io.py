"""SigMF recordings: a reading source and a streaming writer (the sigmf package parses the metadata).

Conventions of POLO recordings, beyond the SigMF core: the global ``polo:sample_count`` is the number of
samples written (so truncation is detected exactly), and an annotation labelled ``overflow`` at sample k
(length 0) says samples were dropped just before k. Other ``polo:*`` global fields carry the capture's
gain, array definition hash and switch configuration (see ``metadata``).

A recording that is truncated (data shorter than declared or a partial last sample) or corrupt (SHA-512
mismatch) is opened anyway: the problems are listed in ``problems`` and in ``metadata["problems"]``, and
every whole sample that is there is delivered.
"""

from __future__ import annotations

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
        if (size - offset) % sample_bytes:
            self.problems.append(f"truncated: partial last sample, {self._n} whole samples readable")
        declared = glob.get("polo:sample_count")
        if isinstance(declared, int) and not isinstance(declared, bool):
            if declared > self._n:
                self.problems.append(f"truncated: {self._n} of {declared} samples present")
            elif declared < self._n:
                self.problems.append(f"longer than declared: {self._n} samples present, {declared} declared "
                                     "(polo:sample_count); data was appended after the recording closed")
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


class SigmfWriter:
    """Streams complex64 chunks into a SigMF recording, written atomically on :meth:`close`.

    Data go to a temporary file beside the target, annotations to another (memory stays bounded over a long
    run); ``close`` writes the metadata (with SHA-512 and ``polo:sample_count``) and moves both into place
    with ``os.replace``. A chunk whose ``start_sample`` is not the one after the previous (samples were
    dropped) opens a new capture segment with its ``core:global_index``. Interrupting a recording (Ctrl-C)
    keeps what was recorded, as a valid shorter recording, and so does a disk that fills up (the writer stops
    while some space is left); any other error discards it. ``expected_samples`` refuses at once a recording its
    disk cannot hold.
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
        self._fh = self._tmp_data.open("wb")
        self._notes = self._tmp_notes.open("w")
        self._hash = hashlib.sha512()
        self._count = 0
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
        return self._count

    def update_global(self, fields: dict[str, Any]) -> None:
        """Global fields known only as the recording goes (the reader's link parameters, the final status)."""
        self._global.update(fields)

    def write(self, samples: np.ndarray, *, overflow_before: bool = False, start_sample: int | None = None) -> None:
        """Append ``samples``; ``start_sample`` is their index on the source's clock (a jump opens a segment),
        ``overflow_before`` marks samples lost just before them when the clock does not show it."""
        index = self._count if start_sample is None else int(start_sample)
        if not self._captures or (self._next is not None and index != self._next):
            capture: dict[str, Any] = {"core:sample_start": self._count, "core:global_index": index,
                                       "core:frequency": self._freq}
            if not self._captures and self._start_utc is not None:
                # A callable is asked at the first write: a live stream's first sample time is known by then.
                start = self._start_utc
                capture["core:datetime"] = start() if callable(start) else start
            self._captures.append(capture)
        elif overflow_before and self._count:
            self.annotate(self._count, 0, OVERFLOW_LABEL)
        data = np.ascontiguousarray(samples, dtype=np.complex64).tobytes()
        self._unchecked_bytes += len(data)
        if self._unchecked_bytes >= _DISK_CHECK_BYTES:
            self._unchecked_bytes = 0
            free = shutil.disk_usage(self.data_path.parent).free
            if free < DISK_RESERVE_BYTES + len(data):
                raise DiskFullError(f"the disk of {self.data_path} is nearly full ({_gib(free)} free): the recording "
                                    f"stops here and keeps its first {self._count} samples")
        self._fh.write(data)
        self._hash.update(data)
        n = int(np.asarray(samples).size)
        self._count += n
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
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        self._notes.close()
        with open(self._tmp_notes) as fh:
            notes = [json.loads(line) for line in fh if line.strip()]
        notes.sort(key=lambda a: a["core:sample_start"])
        meta = {
            "global": {**self._global, "core:sha512": self._hash.hexdigest(), "polo:sample_count": self._count},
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
        if exc_type is None or issubclass(exc_type, KeyboardInterrupt | DiskFullError):
            self.close()
        else:
            self.discard()

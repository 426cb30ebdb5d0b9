"""The calibration journal: append-only JSON Lines, one fsynced line per accepted placement, so that nothing
measured is lost to Ctrl-C, a crash or a lost device.

Line 1 is the identity header (array, firmware protocol and switch configuration, carrier frequency, plan,
seed, measurement method, software version); every further line is a placement record
(``{"kind": "placement", "index": ..., "snapshot": {...}}``, complex numbers as [re, im] pairs) or, last, the
``{"kind": "finished"}`` mark. A line is written in one ``write`` and fsynced before the next placement, so
only the last line can be torn; a torn last line is reported and ignored, damage anywhere else is refused.
Reading never modifies the file; only :meth:`Journal.resume` cuts a torn last line, after every check passed.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from polo import __version__
from polo.array import ArrayDefinition
from polo.calibration.model import SwitchConfiguration, protocol_hash_text
from polo.calibration.plan import STEPS, CalibrationPlan, Placement, channel_frequency_hz
from polo.errors import CalibrationError
from polo.sdr.snapshot import ChannelSnapshot

JOURNAL_FORMAT = "polo-calibration-journal"
JOURNAL_VERSION = 1


@dataclass(frozen=True)
class Identity:
    """What a journal's measurements belong to; a resumed calibration must match it exactly."""

    array_name: str
    array_sha256: str
    protocol_definition_hash: str
    switch: SwitchConfiguration
    frequency_hz: float
    plan: CalibrationPlan
    seed: int
    method: str
    scene: str
    software_version: str = __version__

    @classmethod
    def make(cls, array: ArrayDefinition, plan: CalibrationPlan, *, seed: int, method: str, scene: str,
             switch: SwitchConfiguration | None = None, protocol_definition_hash: str | None = None) -> Identity:
        """The identity of a calibration of ``array``; without a board, the firmware's default configuration."""
        return cls(array.name, array.sha256, protocol_definition_hash or protocol_hash_text(),
                   switch or SwitchConfiguration.default(array.count), channel_frequency_hz(plan, array), plan,
                   int(seed), method, scene)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["switch"]["order"] = list(self.switch.order)
        d["plan"] = self.plan.as_dict()
        return d

    @classmethod
    def from_json(cls, d: dict) -> Identity:
        d = dict(d)
        d["switch"] = SwitchConfiguration.from_dict(d["switch"])
        d["plan"] = CalibrationPlan.from_dict(d["plan"])
        return cls(**d)

    def mismatch(self, other: Identity) -> str | None:
        """The first way ``other`` (the journal's) differs from this (the current run), in words, or None."""
        if other.array_sha256 != self.array_sha256:
            return (f"array '{other.array_name}' ({other.array_sha256[:12]}), not '{self.array_name}' "
                    f"({self.array_sha256[:12]})")
        if other.protocol_definition_hash != self.protocol_definition_hash:
            return (f"firmware protocol {other.protocol_definition_hash}, not {self.protocol_definition_hash}")
        if other.switch != self.switch:
            return f"board configuration ({other.switch.describe()}), not ({self.switch.describe()})"
        if other.frequency_hz != self.frequency_hz:
            return f"carrier {other.frequency_hz / 1e6:.3f} MHz, not {self.frequency_hz / 1e6:.3f} MHz"
        if other.plan.channels_hz != self.plan.channels_hz:
            def mhz(plan: CalibrationPlan) -> str:
                ch = plan.channels_hz
                return (f"{len(ch)} channels {ch[0] / 1e6:.3f}-{ch[-1] / 1e6:.3f} MHz" if ch
                        else "one channel")

            return f"{mhz(other.plan)}, not {mhz(self.plan)}"
        if other.plan != self.plan:
            names = [f.name for f in dataclasses.fields(CalibrationPlan)
                     if getattr(other.plan, f.name) != getattr(self.plan, f.name)]
            return f"another plan ({', '.join(names)} differ)"
        if other.method != self.method or other.scene != self.scene:
            return f"measurements by '{other.method}' in '{other.scene}', not '{self.method}' in '{self.scene}'"
        if other.seed != self.seed:
            return f"seed {other.seed}, not {self.seed}"
        return None


def _pairs(z: np.ndarray) -> list[list[float] | None]:
    # JSON has no NaN: a channel the receiver could not estimate is written as null.
    return [[float(v.real), float(v.imag)] if np.isfinite(v) else None for v in np.asarray(z, dtype=complex).ravel()]


def _floats(a: np.ndarray) -> list[float | None]:
    # JSON has no NaN or inf: an unknown noise level is written as null.
    return [float(v) if np.isfinite(v) else None for v in np.asarray(a, dtype=float).ravel()]


def snapshot_to_json(s: ChannelSnapshot) -> dict:
    return {"epc": s.epc, "h": _pairs(s.h), "noise_std": _floats(s.noise_std), "packets": int(s.packets),
            "time_s": float(s.time_s), "flags": list(s.flags), "channel_hz": s.channel_hz}


def snapshot_from_json(d: dict) -> ChannelSnapshot:
    h = np.array([complex(np.nan, np.nan) if v is None else complex(v[0], v[1]) for v in d["h"]], dtype=complex)
    noise = np.array([np.inf if v is None else v for v in d["noise_std"]], dtype=float)
    channel = d.get("channel_hz")
    return ChannelSnapshot(epc=str(d["epc"]), h=h, time_s=float(d["time_s"]), packets=int(d["packets"]),
                           noise_std=noise, flags=tuple(str(f) for f in d["flags"]),
                           channel_hz=None if channel is None else float(channel))


@dataclass(frozen=True)
class Record:
    """One accepted placement: ``status`` is "ok", or "silent" for a training placement the reader could not
    power (left out of the rule, as a person would see no reads there)."""

    index: int
    step: str
    status: str
    attempts: int
    snapshot: ChannelSnapshot
    quality: dict

    def to_json(self) -> dict:
        return {"kind": "placement", "index": self.index, "step": self.step, "status": self.status,
                "attempts": self.attempts, "snapshot": snapshot_to_json(self.snapshot), "quality": self.quality,
                "time_utc": datetime.now(UTC).isoformat(timespec="seconds")}

    @classmethod
    def from_json(cls, d: dict) -> Record:
        return cls(int(d["index"]), str(d["step"]), str(d["status"]), int(d["attempts"]),
                   snapshot_from_json(d["snapshot"]), dict(d["quality"]))


@dataclass(frozen=True)
class JournalContents:
    """What a journal holds: its identity, the accepted placements by index, whether the calibration was
    finished, and the 1-based number of a torn last line that was ignored (None when intact)."""

    identity: Identity
    records: dict[int, Record]
    finished: bool
    torn_line: int | None
    intact_bytes: int


def read_journal(path: str | Path, placements: list[Placement] | None = None) -> JournalContents:
    """Read and check a journal without touching it; damage is one CalibrationError line."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CalibrationError(f"journal {path} not found; start the calibration without --resume") from None
    lines = data.split(b"\n")
    torn_line: int | None = None
    if lines[-1] == b"":
        lines = lines[:-1]
    else:
        torn_line = len(lines)  # the last write did not complete: it carries nothing that was accepted
        lines = lines[:-1]
    intact = sum(len(line) + 1 for line in lines)
    where = f"journal {path}"
    if not lines:
        raise CalibrationError(f"{where} has no complete header line; it is not usable, start a new calibration")

    def parse(number: int, raw: bytes) -> dict:
        try:
            obj = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            obj = None
        if not isinstance(obj, dict):
            raise CalibrationError(f"{where} is damaged at line {number} (not a JSON object); it was left "
                                   "untouched: restore it from a backup or start a new calibration")
        return obj

    head = parse(1, lines[0])
    if head.get("kind") != "header" or head.get("format") != JOURNAL_FORMAT:
        raise CalibrationError(f"{path} is not a POLO calibration journal (no header line)")
    if head.get("version") != JOURNAL_VERSION:
        raise CalibrationError(f"{where} has journal version {head.get('version')}, this software reads "
                               f"{JOURNAL_VERSION}; finish it with the software that wrote it or recalibrate")
    try:
        identity = Identity.from_json(head["identity"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationError(f"{where} has an incomplete header ({exc}); start a new calibration") from None
    records: dict[int, Record] = {}
    finished = False
    for number, raw in enumerate(lines[1:], start=2):
        obj = parse(number, raw)
        if finished:
            raise CalibrationError(f"{where} is damaged at line {number} (entries after the finish mark)")
        if obj.get("kind") == "finished":
            finished = True
            continue
        try:
            rec = Record.from_json(obj)
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{where} is damaged at line {number} (bad placement record: {exc!r})") from None
        known = placements is None or (0 <= rec.index < len(placements) and placements[rec.index].step == rec.step)
        if not known or rec.index in records or rec.step not in STEPS:
            raise CalibrationError(f"{where} is damaged at line {number} (placement {rec.index} is not in the "
                                   "plan or appears twice)")
        records[rec.index] = rec
    return JournalContents(identity, records, finished, torn_line, intact)


class Journal:
    """An open journal, appended to line by line."""

    def __init__(self, path: Path) -> None:
        self.path = path

    @classmethod
    def create(cls, path: str | Path, identity: Identity) -> Journal:
        """A new journal holding only the header; refuses to overwrite an unfinished one."""
        path = Path(path)
        if path.exists():
            try:
                old = read_journal(path)
                done = old.finished
            except CalibrationError:
                done = False
            if not done:
                raise CalibrationError(f"journal {path} holds an unfinished calibration; continue it with --resume "
                                       "or move it away to start again")
        header = {"kind": "header", "format": JOURNAL_FORMAT, "version": JOURNAL_VERSION,
                  "identity": identity.to_json(), "created_utc": datetime.now(UTC).isoformat(timespec="seconds")}
        tmp = path.with_name(f".{path.name}.new")
        with open(tmp, "wb") as f:
            f.write((json.dumps(header) + "\n").encode())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
        return cls(path)

    @classmethod
    def resume(cls, path: str | Path, identity: Identity, placements: list[Placement]) -> tuple[Journal,
                                                                                                 JournalContents]:
        """Open an existing journal for more placements; a journal of another identity is refused untouched."""
        path = Path(path)
        # The identity first: another plan's records would otherwise read as damage to this one's.
        why = identity.mismatch(read_journal(path).identity)
        if why is not None:
            raise CalibrationError(f"journal {path} was made with {why}; resume with the same settings or "
                                   "start a new calibration with another --out")
        contents = read_journal(path, placements)
        if contents.torn_line is not None:
            # Appending after a torn line would glue the next record to it; the torn bytes were never accepted.
            os.truncate(path, contents.intact_bytes)
        return cls(path), contents

    def append(self, obj: dict[str, Any]) -> None:
        line = (json.dumps(obj) + "\n").encode()
        with open(self.path, "ab") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def add(self, record: Record) -> None:
        self.append(record.to_json())

    def finish(self, calibration_path: Path) -> None:
        self.append({"kind": "finished", "file": str(calibration_path),
                     "time_utc": datetime.now(UTC).isoformat(timespec="seconds")})


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)

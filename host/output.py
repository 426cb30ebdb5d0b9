"""Where a command's results go: output paths checked before the work starts, the temporaries an interrupted
write left beside them, and status lines on stderr (so stdout stays machine-readable).

Files are written through a temporary beside them and a rename (`polo.calibration.fileformat.write_atomically`:
``.NAME.XXXXXXXX.tmp``; a calibration journal: ``.NAME.new``), so a run killed mid-write (kill -9, power loss)
leaves the finished file as it was and the temporary behind. The next run that writes NAME says so, and
removes temporaries old enough that no write can still be using them. What a killed run streamed into
``NAME.partial`` (a ROS 2 bag, `polo.ros2.bag`) is its data, recoverable: a run that would overwrite it is
refused instead. (A recording's ``.part`` is the SigMF writer's own: `polo.sdr.sources.sigmf_io`.)
"""

from __future__ import annotations

import os
import sys
import time
from datetime import datetime
from pathlib import Path

from polo.errors import PoloError

# A write through a temporary takes well under a second; one this old belongs to a run that is gone.
STALE_AFTER_S = 600.0


def progress(message: str) -> None:
    """One status line on stderr."""
    print(f"polo: {message}", file=sys.stderr, flush=True)


def interrupted_writes(path: Path) -> list[Path]:
    """The temporaries of interrupted writes of ``path`` in its folder (oldest first)."""
    if not path.parent.is_dir():
        return []
    found = [*path.parent.glob(f".{path.name}.*.tmp"), path.parent / f".{path.name}.new"]
    return sorted((p for p in found if p.is_file()), key=lambda p: p.stat().st_mtime)


def clean_interrupted_writes(path: Path, *, now_s: float | None = None) -> list[Path]:
    """Say, one line each, which temporaries interrupted writes of ``path`` left; remove those older than
    :data:`STALE_AFTER_S` (a younger one may be another run's write in progress). The removed ones."""
    now = time.time() if now_s is None else now_s
    removed = []
    for tmp in interrupted_writes(path):
        stat = tmp.stat()
        when = datetime.fromtimestamp(stat.st_mtime).isoformat(sep=" ", timespec="seconds")
        what = f"{tmp} ({stat.st_size} bytes, {when}) is left by an interrupted write of {path.name}"
        if now - stat.st_mtime < STALE_AFTER_S:
            progress(f"{what}, or another run is writing it now; {path.name} itself is whole. Delete it once no "
                     "other polo is running")
            continue
        try:
            tmp.unlink()
        except OSError as exc:
            progress(f"{what}; it cannot be removed ({exc.strerror}): delete it")
            continue
        removed.append(tmp)
        progress(f"{what}: removed it ({path.name} itself is whole)")
    return removed


def check_output_path(path: str | Path) -> Path:
    """Refuse an output path that cannot be written, before any long work starts; clean up what interrupted
    writes of it left (:func:`clean_interrupted_writes`)."""
    out = Path(path)
    if out.is_dir():
        raise PoloError(f"{out} is a folder; give a file name inside it, e.g. {out / 'out.npz'}")
    if not out.parent.is_dir():
        raise PoloError(f"folder {out.parent} does not exist; create it or choose another path")
    if not os.access(out.parent, os.W_OK):
        raise PoloError(f"folder {out.parent} is not writable; choose another path")
    if out.exists() and not out.is_file():
        raise PoloError(f"{out} is not a regular file (a pipe, socket or device); choose a file name")
    partial = out.with_name(out.name + ".partial")
    if partial.exists():
        raise PoloError(f"{partial} holds what a run killed while writing {out.name} wrote (an MCAP bag: `mcap "
                        "recover` saves it); move or delete it to write here")
    clean_interrupted_writes(out)
    return out


def check_output_folder(path: str | Path) -> Path:
    """A folder for output files (``--plot DIR``), refused before any work if it is a file or cannot be made or
    written; a missing one is made when the first file goes into it, so nothing is made for a refused command."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise PoloError(f"{out} is a file, not a folder: give a folder for the figures (it is made if missing)")
    existing = next(p for p in (out, *out.parents) if p.exists())
    if not existing.is_dir():
        raise PoloError(f"{existing} is a file, so folder {out} cannot be made; choose another path")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise PoloError(f"folder {existing} is not writable, so {out} cannot hold the figures; choose another path")
    return out

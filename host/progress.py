"""Progress of long work (the calibration's placements): counts and the time left, through rich.

On a terminal the bar is redrawn in place; in ``lines`` mode (an operator typing between steps, so no live
display can own the terminal) each step prints one line; elsewhere (a pipe, CI) it is quiet and only messages
(a placement measured again, a warning) are printed, so logs hold what matters.
"""

from __future__ import annotations

import sys
import time
from types import TracebackType
from typing import TextIO

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn


def _minutes(seconds: float) -> str:
    return f"{int(seconds // 60)} min {int(seconds % 60):02d} s left"


class TaskProgress:
    """One counted task: ``advance()`` per finished item, ``message()`` for anything worth a line of its own."""

    def __init__(self, description: str, total: int, *, done: int = 0, stream: TextIO | None = None,
                 mode: str | None = None) -> None:
        self.stream = sys.stderr if stream is None else stream
        if mode is None:
            mode = "live" if self.stream.isatty() else "quiet"
        if mode not in ("live", "lines", "quiet"):
            raise ValueError(f"progress mode {mode!r} is not live, lines or quiet")
        self.mode = mode
        self._console = Console(file=self.stream, highlight=False, soft_wrap=True)
        self._progress = Progress(
            TextColumn("polo: {task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[note]}"), TimeRemainingColumn(),
            console=self._console, disable=mode != "live", transient=False,
        )
        self._task = self._progress.add_task(description, total=total, completed=done, note="")
        self.total = total
        self._started = time.monotonic()
        self._measured = 0  # items done by this run, for the time left (resumed ones took no time here)
        self._progress.start()

    @property
    def completed(self) -> int:
        return int(self._progress.tasks[0].completed)

    def advance(self, note: str = "", description: str | None = None) -> None:
        """One more item done; ``note`` (e.g. "accepted after 2 attempts") shows beside the count."""
        self._progress.update(self._task, advance=1, description=description, note=note)
        self._measured += 1
        if self.mode == "lines":
            task = self._progress.tasks[0]
            per_item_s = (time.monotonic() - self._started) / self._measured
            left = _minutes(per_item_s * (self.total - self.completed))
            line = f"polo: {task.description} {self.completed}/{self.total}, {left}"
            self.stream.write(f"{line} {note}".rstrip() + "\n")
            self.stream.flush()

    def message(self, text: str) -> None:
        """A line of its own, above the bar on a terminal."""
        if self.mode == "live":
            self._progress.console.print(f"polo: {text}", markup=False)
        else:
            self.stream.write(f"polo: {text}\n")
            self.stream.flush()

    def close(self) -> None:
        self._progress.stop()

    def __enter__(self) -> TaskProgress:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

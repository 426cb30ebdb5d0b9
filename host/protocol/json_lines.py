"""JSON Lines as polo reads them (fixes from `polo run`, phase and pose logs): one JSON object per line.

Blank lines are skipped; a line that is not JSON, or holds something other than an object, stops the read with
one line naming the file and the line, and the caller's hint of what to give instead.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from typing import Any

from polo.errors import PoloError


def json_objects(lines: Iterable[str], where: str, hint: str) -> Iterator[tuple[int, dict[str, Any]]]:
    """The objects of JSON Lines text, one per non-blank line.

    Parameters
    ----------
    lines
        The text's lines (an open text file, ``str.splitlines()``), read lazily.
    where
        What the lines come from, for the messages (a path, "stdin").
    hint
        What the user should give instead, ending every message (e.g. "each line holds one read").

    Returns
    -------
    Iterator of (line number counted from 1, the line's object).

    Raises
    ------
    PoloError
        At the first line that is not JSON or not a JSON object.
    """
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            raise PoloError(f"{where}: line {number} is not JSON ({exc.msg}); {hint}") from None
        if not isinstance(obj, dict):
            raise PoloError(f"{where}: line {number} is not a JSON object; {hint}")
        yield number, obj

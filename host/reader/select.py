"""Find, then select: inventory every tag briefly, list what was seen (EPC, RSSI, read rate), pick one.

POLO needs 8 replies of the object's tag per fix, and a reader shares its replies among all the tags it
powers; a Gen2 Select on the object's EPC (`polo.reader.llrp`) gives them all to that tag. Without an EPC
given, a survey (`polo.reader.control`) finds the candidates: the user picks one from the list, or a robot
takes the strongest.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from polo.errors import PoloError
from polo.reader.llrp import TagRead

PICKS = ("ask", "strongest")


@dataclass(frozen=True)
class SeenTag:
    """A tag of the survey: its EPC, reads, read rate (reads per second of survey) and median peak RSSI."""

    epc_hex: str
    reads: int
    rate_hz: float
    rssi_dbm: float | None

    def line(self) -> str:
        rssi = f"{self.rssi_dbm:6.1f} dBm" if self.rssi_dbm is not None else "   -     "
        return f"{self.epc_hex}  {rssi}  {self.rate_hz:6.1f} reads/s"


def seen_tags(reads: list[TagRead], duration_s: float) -> list[SeenTag]:
    """The tags in ``reads``, strongest first (median RSSI, then read rate)."""
    by_epc: dict[str, list[TagRead]] = {}
    for read in reads:
        by_epc.setdefault(read.epc_hex, []).append(read)
    tags = []
    for epc, rs in by_epc.items():
        levels = [r.rssi_dbm for r in rs if r.rssi_dbm is not None]
        tags.append(SeenTag(epc, len(rs), len(rs) / duration_s, float(np.median(levels)) if levels else None))
    return sorted(tags, key=lambda t: (-(t.rssi_dbm if t.rssi_dbm is not None else -1e9), -t.rate_hz))


def pick(tags: list[SeenTag], how: str, ask: Callable[[str], str] = input,
         show: Callable[[str], None] = print) -> str:
    """The EPC to select: ``how`` = "strongest" takes the first of ``tags``, "ask" lists them and asks."""
    if how not in PICKS:
        raise PoloError(f"--pick {how!r}: use one of {', '.join(PICKS)}")
    if not tags:
        raise PoloError("the reader saw no tag in its survey: bring the object's tag into the reader's field "
                        "(or give --epc)")
    if how == "strongest":
        return tags[0].epc_hex
    for k, tag in enumerate(tags, start=1):
        show(f"{k:3d}  {tag.line()}")
    answer = ask(f"tag to follow (1-{len(tags)}): ").strip()
    if answer.isdigit() and 1 <= int(answer) <= len(tags):
        return tags[int(answer) - 1].epc_hex
    match = [t.epc_hex for t in tags if t.epc_hex == answer.upper()]
    if match:
        return match[0]
    raise PoloError(f"{answer!r} is none of the listed tags: give its number (1-{len(tags)}) or its EPC")

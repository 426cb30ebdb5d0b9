"""The reader's part of a live run: connect, select the tag to follow (given or found), start the inventory.

A reader that refuses a setting or takes no Select filter, or drops the connection, costs one health line and
the run goes on without selection (the receiver follows whatever tags answer, or the EPCs asked for); a reader
that does not answer at all is a health line too: the run goes on with whatever the reader does.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from polo.errors import DeviceError
from polo.reader.llrp import AppliedSettings, LlrpReader, ReaderSettings, parse_host
from polo.reader.select import SeenTag, pick, seen_tags

SURVEY_S = 0.5


@dataclass(frozen=True)
class ReaderRequest:
    """``address``: HOST[:PORT] (or "emulated": the emulated session's own LLRP reader); ``settings``: what to
    ask for (``settings.epcs`` empty: find, then select); ``pick``: "ask" or "strongest"; ``survey_s``: how long
    the survey inventories (the reader's clock)."""

    address: str
    settings: ReaderSettings = ReaderSettings()
    pick: str = "ask"
    survey_s: float = SURVEY_S


class ReaderControl:
    """The reader of one run: :meth:`open` before the receiver starts, :meth:`close` with the session."""

    def __init__(self, request: ReaderRequest, *, health: Callable[[str], None],
                 ask: Callable[[str], str] = input, show: Callable[[str], None] = print) -> None:
        self.request = request
        self.health = health
        self.ask, self.show = ask, show
        self.reader: LlrpReader | None = None
        self.applied: AppliedSettings | None = None
        self.picked: str | None = None

    def open(self, address: str | None = None) -> tuple[str, ...]:
        """Connect to ``address`` (default: the request's), select and start; the EPCs the receiver follows."""
        host, port = parse_host(address or self.request.address)
        reader = LlrpReader(host, port, health=self.health)
        self.reader = reader
        settings = self.request.settings
        try:
            caps = reader.connect()
        except DeviceError as exc:
            if "no LLRP reader" in str(exc):
                raise
            self.health(f"{exc}: running without reader control")
            return settings.epcs
        self.health(f"reader {host}:{port}: {len(caps.modes)} RF modes, {len(caps.power_table_dbm)} power levels "
                    f"{caps.power_table_dbm[0]:g}-{caps.power_table_dbm[-1]:g} dBm, "
                    f"{'hopping over ' if caps.hopping else ''}{len(caps.channels_hz)} channels, "
                    f"{'?' if caps.max_select_filters is None else caps.max_select_filters} Select filters"
                    if caps.power_table_dbm else f"reader {host}:{port}")
        if not settings.epcs and caps.max_select_filters != 0:
            tags = self._survey(reader, settings)
            self.picked = pick(tags, self.request.pick, ask=self.ask, show=self.show)
            self.health(f"selecting {self.picked} (of {len(tags)} tags seen)")
            settings = replace(settings, epcs=(self.picked,))
        try:
            self.applied = reader.start(settings)
        except DeviceError as exc:
            self.health(f"{exc}: running without reader control")
            return settings.epcs
        return tuple(self.applied.select_epcs) or settings.epcs

    def _survey(self, reader: LlrpReader, settings: ReaderSettings) -> list[SeenTag]:
        """Inventory without selection for ``survey_s`` of the reader's own clock (its reads' timestamps)."""
        reader.start(replace(settings, epcs=()))
        reads = []
        first: float | None = None
        deadline = time.monotonic() + max(5.0, 20 * self.request.survey_s)
        while time.monotonic() < deadline and reader.connected.is_set():
            reads += reader.drain()
            if reads:
                first = reads[0].time_s if first is None else first
                if reads[-1].time_s - first >= self.request.survey_s:
                    break
            time.sleep(0.02)
        reader.stop()
        span = reads[-1].time_s - reads[0].time_s if len(reads) > 1 else self.request.survey_s
        return seen_tags(reads, max(span, 1e-3))

    def metadata(self) -> dict[str, Any]:
        """The reader's settings for the run's metadata and recording."""
        out: dict[str, Any] = {"address": self.request.address, "picked": self.picked}
        if self.applied is not None:
            out.update(self.applied.as_dict())
        if self.reader is not None and self.reader.accepted_utc is not None:
            out["rospec_accepted_utc"] = self.reader.accepted_utc
        return out

    def close(self) -> None:
        if self.reader is not None:
            self.reader.close()

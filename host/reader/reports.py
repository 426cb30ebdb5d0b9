"""A live reader's tag reports as a stream: connect, ask for phase, RSSI, channel and time, hand batches on.

`stream_tag_reports` connects with `polo.reader.llrp.LlrpReader` (sllurp), asks for the reader's channel
index, peak RSSI and first/last-seen timestamps (LLRP's TagReportContentSelector) and, on an Impinj reader,
its RF phase angle and peak RSSI extensions, starts the inventory and yields each RO_ACCESS_REPORT's tag
reports as sllurp decoded them (values unconverted: `polo.sar.sllurp_reports` converts them). The reader's
frequency table is ``channels_hz`` (LLRP's ChannelIndex 1 is its first entry). Leaving the stream (the caller
stops, the duration ends, Ctrl-C) stops the inventory (the ROSpecs deleted) and closes the connection; a
reader that drops the connection ends the stream after the reports it sent, with one line.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from polo.errors import PoloError
from polo.protocol.llrp_wire import IMPINJ_PEN
from polo.reader.llrp import CONNECT_TIMEOUT_S, LLRP_PORT, AppliedSettings, LlrpReader, ReaderSettings
from polo.sdr.gen2.regions import channel_plan

POLL_S = 0.05
DROP_NOTE = "recording stopped; every report received before it is kept"


class TagReportStream:
    """An inventory running on the reader at ``host``:``port`` with the asked settings (see
    :func:`stream_tag_reports`); :meth:`batches` gives its tag reports, :meth:`close` ends it."""

    def __init__(self, reader: LlrpReader, settings: ReaderSettings, region: str | None) -> None:
        self.reader = reader
        self._queue: queue.SimpleQueue[list[dict[str, Any]]] = queue.SimpleQueue()
        caps = reader.connect()
        where = f"the LLRP reader at {reader.host}:{reader.port}"
        if caps.manufacturer != IMPINJ_PEN:
            reader.close()
            raise PoloError(f"{where} is no Impinj reader (manufacturer {caps.manufacturer}): it reports no RF "
                            "phase angle, which the phase log needs; use an Impinj-class reader")
        self.channels_hz = self._channel_table(caps.channels_hz, region, where)
        reader.add_report_listener(self._queue.put)
        self.applied: AppliedSettings = reader.start(settings)
        self.dropped = False

    def _channel_table(self, reported: tuple[float, ...], region: str | None, where: str) -> np.ndarray:
        """The reader's own frequency table; the region's plan when the reader reports none."""
        if region is None and not reported:
            raise PoloError(f"{where} reports no frequency table: give --region (e.g. fcc)")
        plan = channel_plan(region).centres_hz if region is not None else None
        if not reported:
            assert plan is not None
            return np.asarray(plan, dtype=float)
        table = np.asarray(reported, dtype=float)
        if plan is not None and (plan.size != table.size or np.max(np.abs(plan - table)) > 1e3):
            self.reader.health(f"{where}: its frequency table ({table.size} channels from "
                               f"{table[0] / 1e6:.3f} MHz) is not region '{region}'s plan; the reader's is used")
        return table

    def batches(self, duration_s: float | None = None,
                stop: Callable[[], bool] | None = None) -> Iterator[list[dict[str, Any]]]:
        """The tag reports of each RO_ACCESS_REPORT until ``duration_s`` has passed (None: until the caller
        stops, ``stop()`` says so, or the reader drops the connection)."""
        end = None if duration_s is None else time.monotonic() + duration_s
        while (end is None or time.monotonic() < end) and not (stop is not None and stop()):
            if not self.reader.connected.is_set():
                self.dropped = True
                break
            wait = POLL_S if end is None else max(min(POLL_S, end - time.monotonic()), 0.0)
            try:
                yield self._queue.get(timeout=wait)
            except queue.Empty:
                pass
            self.reader.drain()   # the reader's converted copies of the reads are not needed here
        yield from self._pending()

    def _pending(self) -> Iterator[list[dict[str, Any]]]:
        while True:
            try:
                yield self._queue.get_nowait()
            except queue.Empty:
                return

    def close(self) -> list[list[dict[str, Any]]]:
        """Stop the inventory, delete its ROSpecs, disconnect; the reports that came meanwhile."""
        self.reader.stop()
        self.reader.close()
        return list(self._pending())

    def __enter__(self) -> TagReportStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def stream_tag_reports(host: str, *, port: int = LLRP_PORT, region: str | None = None,
                       fixed_channel: int | None = None, mode_id: int | None = None, power_dbm: float | None = None,
                       timeout_s: float = CONNECT_TIMEOUT_S, health: Callable[[str], None] | None = None
                       ) -> TagReportStream:
    """Start an inventory with phase reporting on the reader at ``host``:``port``: ``region`` checks (or, for a
    reader that reports none, gives) the frequency table, ``fixed_channel`` (1-based) pins the carrier where the
    region allows it, ``mode_id`` / ``power_dbm`` set the RF mode and transmit power (None: the reader's
    choice). A reader that is not there or does not answer within ``timeout_s`` is a one-line `DeviceError`."""
    reader = LlrpReader(host, port, timeout_s=timeout_s, health=health, on_drop=DROP_NOTE)
    settings = ReaderSettings(mode_id=mode_id, tx_power_dbm=power_dbm, channel=fixed_channel, phase=True)
    try:
        return TagReportStream(reader, settings, region)
    except BaseException:
        reader.close()
        raise

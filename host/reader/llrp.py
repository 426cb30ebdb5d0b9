"""The reader over LLRP with sllurp: connect, read its capabilities, set the RF mode, channels, transmit power
and Select filters, start and stop the inventory, and collect its tag reads.

sllurp (`sllurp.llrp.LLRPReaderClient`) runs the LLRP state machine; this module checks the wanted settings
against what the reader reports before it asks for them (so a mode that is not in the reader's
UHFC1G2RFModeTable or a fixed channel where the region requires hopping is one clear line, not a refused
ROSpec), and reads each received message on its own, so a malformed message costs that message only (sllurp's
own receive path drops the rest of the buffer with it). The values sllurp passes through unconverted (Impinj's
phase angle and peak RSSI, LLRP's microsecond timestamps) are converted by `polo.protocol.impinj`.
"""

from __future__ import annotations

import logging
import queue
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from typing import Any

from polo.errors import DeviceError, PoloError
from polo.protocol import llrp_wire as wire
from polo.protocol.impinj import TagReportError, tag_values

LLRP_PORT = 5084
CONNECT_TIMEOUT_S = 5.0
IMPINJ_DUAL_TARGET = 2   # ImpinjInventorySearchMode: tags read in one round answer in the next
BUSY = "another client holds the reader"
BUSY_RETRIES, BUSY_WAIT_S = 10, 0.1
DROP_NOTE = "the reads stop, the run goes on with whatever the reader does"


class _Busy(Exception):
    """The reader's connection event said another client is connected."""


@dataclass(frozen=True)
class ReaderMode:
    """One row of the reader's UHFC1G2RFModeTable: its ID, tag encoding (m: 1 = FM0, 2/4/8 Miller), BLF
    (BDR x M), Tari range and PIE ratio."""

    mode_id: int
    m: int
    blf_hz: float
    tari_min_s: float
    tari_max_s: float
    pie: float


@dataclass(frozen=True)
class ReaderCapabilities:
    """What the reader reported: model, modes, transmit power table (dBm by LLRP index - 1), whether its region
    hops and its channel centres, and how many Select filters it takes per Query (0: none; None: it does not
    say, and a filter is tried)."""

    manufacturer: int
    model: int
    modes: tuple[ReaderMode, ...]
    power_table_dbm: tuple[float, ...]
    hopping: bool
    channels_hz: tuple[float, ...]
    max_select_filters: int | None

    def mode(self, mode_id: int) -> ReaderMode:
        for mode in self.modes:
            if mode.mode_id == mode_id:
                return mode
        known = ", ".join(f"{m.mode_id} (M{m.m} {m.blf_hz / 1e3:g} kHz)" for m in self.modes)
        raise PoloError(f"the reader has no RF mode {mode_id}: use one of {known}")


@dataclass(frozen=True)
class ReaderSettings:
    """What to ask the reader for; None leaves the reader's own choice. ``channel``: a fixed channel (1-based)
    where the region allows one; ``epcs``: Select masks (the EPC bank from bit 0x20); ``session``: the Gen2
    session of the Queries (0 with dual target keeps every selected tag answering every round)."""

    mode_id: int | None = None
    tx_power_dbm: float | None = None
    channel: int | None = None
    epcs: tuple[str, ...] = ()
    session: int = 0
    phase: bool = True


@dataclass(frozen=True)
class TagRead:
    """One read: EPC (hex, upper case), the reader's UTC time (s), peak RSSI (dBm), channel index (1-based),
    phase (rad, Impinj's 0-4095 over 2 pi; None without Impinj's phase)."""

    epc_hex: str
    time_s: float
    rssi_dbm: float | None
    channel_index: int | None
    phase_rad: float | None


@dataclass
class AppliedSettings:
    """What the reader runs with (for the run's metadata): the settings as accepted, the mode's link
    parameters, and the lines about what it did not accept."""

    host: str
    port: int
    mode: dict[str, Any] | None = None
    tx_power_dbm: float | None = None
    channels: str = "reader's choice"
    session: int = 0
    select_epcs: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def parse_host(text: str) -> tuple[str, int]:
    """HOST or HOST:PORT (LLRP's 5084 by default)."""
    host, _, port = text.rpartition(":") if text.count(":") == 1 else (text, "", "")
    if not port:
        return text, LLRP_PORT
    try:
        value = int(port)
    except ValueError:
        value = -1
    if not 0 < value < 65536 or not host:
        raise PoloError(f"--reader {text!r}: give HOST or HOST:PORT, e.g. 192.168.1.100 or 192.168.1.100:5084")
    return host, value


def _sllurp() -> Any:
    from sllurp import llrp

    # sllurp logs every state change and decoding detail at INFO; a run's health lines say what matters.
    logging.getLogger("sllurp").setLevel(logging.CRITICAL)
    return llrp


def _capabilities(caps: dict[str, Any]) -> ReaderCapabilities:
    gdc = caps.get("GeneralDeviceCapabilities", {})
    band = caps["RegulatoryCapabilities"]["UHFBandCapabilities"]
    rows = band["UHFC1G2RFModeTable"]["UHFC1G2RFModeTableEntry"]
    rows = rows if isinstance(rows, list) else [rows]
    # sllurp names the entry's fields one off from LLRP 1.0.1 16.2.3.2.1.2: its "Mod" is the M code
    # (0 FM0 .. 3 Miller-8), read here by position.
    modes = tuple(ReaderMode(mode_id=int(r["ModeIdentifier"]), m=(1, 2, 4, 8)[int(r["Mod"])],
                             blf_hz=float(r["BDR"]) * (1, 2, 4, 8)[int(r["Mod"])], tari_min_s=r["MinTari"] * 1e-9,
                             tari_max_s=r["MaxTari"] * 1e-9, pie=r["PIE"] / 1000.0) for r in rows)
    powers = band.get("TransmitPowerLevelTableEntry", [])
    table = tuple(float(p["TransmitPowerValue"]) / 100.0 for p in sorted(powers, key=lambda p: p["Index"]))
    info = band.get("FrequencyInformation", {})
    hop = info.get("FrequencyHopTable") or []
    fixed = info.get("FixedFrequencyTable") or {}
    freqs = (hop[0].get("Frequency", []) if hop else fixed.get("Frequency", []))
    c1g2 = caps.get("C1G2LLRPCapabilities")
    return ReaderCapabilities(manufacturer=int(gdc.get("DeviceManufacturerName", 0)),
                              model=int(gdc.get("ModelName", 0)), modes=modes, power_table_dbm=table,
                              hopping=bool(info.get("Hopping", False)),
                              channels_hz=tuple(float(f) * 1e3 for f in freqs),
                              max_select_filters=int(c1g2["MaxNumSelectFiltersPerQuery"]) if c1g2 else None)


def _status_text(lmsg: Any) -> str:
    st = lmsg.msgdict.get(lmsg.getName(), {}).get("LLRPStatus", {})
    text = st.get("ErrorDescription", b"")
    text = text.decode(errors="replace") if isinstance(text, bytes) else str(text)
    return f"{st.get('StatusCode', '?')} {text}".strip()


def _read(report: dict[str, Any]) -> TagRead | None:
    values = tag_values(report)
    if values.epc_hex is None:
        return None
    # A reader that stamps neither time (the ROSpec asks for both) is timed by the report's arrival here.
    return TagRead(epc_hex=values.epc_hex, time_s=time.time() if values.time_s is None else values.time_s,
                   rssi_dbm=values.rssi_dbm, channel_index=values.channel_index, phase_rad=values.phase_rad)


class LlrpReader:
    """A reader at ``host``:``port``; ``health`` gets one line per event (refusals, drops, malformed messages;
    ``on_drop`` says what a dropped connection means to the caller).

    :meth:`connect` reads the capabilities, :meth:`start` asks for the settings and starts the inventory
    (falling back, with a line, to no selection and then to the reader's own settings if it refuses them),
    :meth:`reads` / :meth:`drain` give the tag reads, :meth:`close` stops and disconnects.
    """

    def __init__(self, host: str, port: int = LLRP_PORT, *, timeout_s: float = CONNECT_TIMEOUT_S,
                 health: Callable[[str], None] | None = None, on_drop: str = DROP_NOTE) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self.health = health or (lambda _line: None)
        self.on_drop = on_drop
        self.capabilities: ReaderCapabilities | None = None
        self.applied: AppliedSettings | None = None
        self.connected = threading.Event()
        self.inventorying = threading.Event()
        self.accepted_at: float | None = None      # time.monotonic() when the reader accepted the ROSpec
        self.accepted_utc: str | None = None
        self._reads: queue.SimpleQueue[TagRead] = queue.SimpleQueue()
        self._report_listeners: list[Callable[[list[dict[str, Any]]], None]] = []
        self._client: Any = None
        self._refusal: str | None = None
        self._failed = threading.Event()
        self._closing = False
        self._reset_seen = False
        self._errors_seen: set[str] = set()
        # sllurp sends a request before it records the answer it waits for: a fast reader's answer, handled on
        # sllurp's thread in between, would be lost. Requests from this side hold the receive path meanwhile.
        self.rx_lock = threading.Lock()

    # -- connection ------------------------------------------------------------------------------------------
    def connect(self) -> ReaderCapabilities:
        """Read the capabilities (an LLRP session that ends again: :meth:`start` opens the inventory's own); a
        reader that is not there or does not answer within ``timeout_s`` is a :class:`DeviceError`."""
        self._open(None)
        self._hard_close()
        assert self.capabilities is not None
        return self.capabilities

    def _open(self, config: Any) -> None:
        """Connect (again): a reader still closing the previous session refuses a new one for a moment."""
        for attempt in range(BUSY_RETRIES + 1):
            try:
                self._open_once(config)
                return
            except _Busy:
                if attempt == BUSY_RETRIES:
                    raise DeviceError(f"the LLRP reader at {self.host}:{self.port} is held by another client: "
                                      "close it (LLRP allows one)") from None
                time.sleep(BUSY_WAIT_S)

    def _open_once(self, config: Any) -> None:
        llrp = _sllurp()
        self.connected.clear()
        self.inventorying.clear()
        self._failed.clear()
        self._refusal = None
        self._reset_seen = False
        self._start_sent = False
        cfg = config or llrp.LLRPReaderConfig({"start_inventory": False, "reconnect": False,
                                                "keepalive_interval": 5000})
        client = _Client(self, self.host, self.port, cfg, timeout=self.timeout_s)
        client.add_state_callback(llrp.LLRPReaderState.STATE_SENT_DELETE_ROSPEC, self._on_reset)
        client.add_state_callback(llrp.LLRPReaderState.STATE_CONNECTED, self._on_connected)
        client.add_state_callback(llrp.LLRPReaderState.STATE_INVENTORYING, self._on_inventorying)
        client.add_tag_report_callback(self._on_reports)
        client.add_disconnected_callback(self._on_disconnected)
        client.add_message_callback("READER_EVENT_NOTIFICATION", self._on_event)
        for name in ("ADD_ROSPEC_RESPONSE", "ENABLE_ROSPEC_RESPONSE", "START_ROSPEC_RESPONSE",
                     "GET_READER_CAPABILITIES_RESPONSE", "IMPINJ_ENABLE_EXTENSIONS_RESPONSE"):
            client.add_message_callback(name, self._on_response)
        self._client = client
        try:
            client.connect()
        except OSError as exc:
            self._client = None
            raise DeviceError(f"no LLRP reader at {self.host}:{self.port} ({exc}): check the address and that "
                              "no other client holds the reader") from None
        if not self._wait(self.connected):
            reason = self._refusal or "it accepted the connection but did not answer"
            self._hard_close()
            if self._refusal == BUSY:
                raise _Busy()
            raise DeviceError(f"the LLRP reader at {self.host}:{self.port} did not get ready within "
                              f"{self.timeout_s:g} s: {reason}")

    def _on_event(self, _client: Any, lmsg: Any) -> None:
        data = lmsg.msgdict.get("READER_EVENT_NOTIFICATION", {}).get("ReaderEventNotificationData", {})
        status = data.get("ConnectionAttemptEvent", {}).get("Status")
        if status is not None and status != "Success":
            self._refusal = BUSY if "already exists" in str(status) else f"connection refused: {status}"
            self._failed.set()

    def _on_reset(self, _client: Any, _state: Any) -> None:
        self._reset_seen = True

    def _wait(self, event: threading.Event) -> bool:
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            if event.wait(0.02):
                return True
            if self._failed.is_set():
                return False
        return False

    def _on_connected(self, client: Any, _state: Any) -> None:
        # sllurp passes CONNECTED twice while connecting: after the capabilities and after its reset (the
        # DELETE_ROSPEC of reset_on_connect); only the second is ready for a ROSpec.
        if not self._reset_seen:
            return
        if self.capabilities is None and client.llrp.capabilities:
            try:
                self.capabilities = _capabilities(client.llrp.capabilities)
            except (KeyError, TypeError, IndexError, ValueError) as exc:
                self._refusal = f"its capabilities are incomplete ({exc!r})"
                self._failed.set()
                return
        self.connected.set()

    def _on_inventorying(self, client: Any, _state: Any) -> None:
        # The ROSpec's start trigger is null (`_Client`): after ENABLE, sllurp's INVENTORYING, START_ROSPEC
        # starts it (on sllurp's thread, inside its message handling), and its confirmation is the start.
        if not self._start_sent:
            self._start_sent = True
            client.llrp.send_START_ROSPEC(None, client.llrp.rospec, onCompletion=self._on_started)
            return
        self.accepted_at = time.monotonic()
        self.accepted_utc = datetime.now(UTC).isoformat(timespec="microseconds").replace("+00:00", "Z")
        self.inventorying.set()

    def _on_started(self, _state: Any, success: bool, *_args: Any) -> None:
        if success and self._client is not None:
            llrp = _sllurp()
            self._client.llrp.setState(llrp.LLRPReaderState.STATE_INVENTORYING)

    def _on_response(self, _client: Any, lmsg: Any) -> None:
        if lmsg.isSuccess():
            return
        self._refusal = f"{lmsg.getName()}: {_status_text(lmsg)}"
        self._failed.set()

    def _on_reports(self, _client: Any, reports: Any) -> None:
        kept = []
        for report in reports if isinstance(reports, list) else [reports]:
            try:
                read = _read(report)
            except TagReportError as exc:
                self.malformed(f"a tag report: {exc}")
                continue
            if read is None:
                continue
            kept.append(report)
            self._reads.put(read)
        for report_listener in list(self._report_listeners) if kept else []:
            report_listener(kept)

    def _on_disconnected(self, _client: Any) -> None:
        was_up = self.connected.is_set()
        self.connected.clear()
        self.inventorying.clear()
        self._failed.set()
        if was_up and not self._closing and self._refusal is None:
            self.health(f"reader {self.host}:{self.port} dropped the LLRP connection: {self.on_drop}")

    def error_message(self, lmsg: Any) -> None:
        self._once(f"reader {self.host}:{self.port} answered ERROR_MESSAGE ({_status_text(lmsg)}): ignored")

    def nothing_to_delete(self, lmsg: Any) -> None:
        self._once(f"reader {self.host}:{self.port} answered {lmsg.getName()} with {_status_text(lmsg)}: "
                   "taken as nothing left to delete")

    def _once(self, line: str) -> None:
        if line not in self._errors_seen:
            self._errors_seen.add(line)
            self.health(line)

    def malformed(self, text: str) -> None:
        self.health(f"reader {self.host}:{self.port} sent a malformed LLRP message ({text}): skipped it")

    # -- settings and inventory ------------------------------------------------------------------------------
    def start(self, settings: ReaderSettings) -> AppliedSettings:
        """Ask for ``settings`` and start the inventory. A reader that refuses the Select filter (or has none)
        runs without selection; one that refuses the rest runs with its own settings; each with a line."""
        if self.capabilities is None:
            self.connect()
        caps = self.capabilities
        assert caps is not None
        applied = AppliedSettings(self.host, self.port, session=settings.session)
        epcs = settings.epcs
        if epcs and caps.max_select_filters == 0:
            applied.notes.append("the reader takes no Select filters: running without selection")
            epcs = ()
        elif caps.max_select_filters is not None and len(epcs) > caps.max_select_filters:
            applied.notes.append(f"the reader takes {caps.max_select_filters} Select filters: selecting the first "
                                 f"{caps.max_select_filters} EPCs")
            epcs = epcs[: caps.max_select_filters]
        attempts = [(settings, epcs)]
        if epcs:
            attempts.append((settings, ()))
        attempts.append((ReaderSettings(session=settings.session, phase=settings.phase), ()))
        for k, (want, masks) in enumerate(attempts):
            config = self._config(want, masks, caps, applied if k == 0 else AppliedSettings(self.host, self.port))
            self._hard_close()
            try:
                self._open(config)
            except DeviceError as exc:
                self._refusal = str(exc)
            if self._wait(self.inventorying):
                applied = self._describe(want, masks, caps, applied.notes)
                self.applied = applied
                for note in applied.notes:
                    self.health(note)
                return applied
            refusal = self._refusal or "it did not confirm the ROSpec"
            what = "the Select filter" if masks else "the RF settings"
            nxt = "without selection" if masks else "with the reader's own settings"
            if k + 1 < len(attempts):
                applied.notes.append(f"the reader refused {what} ({refusal}): running {nxt}")
            else:
                self._hard_close()
                raise DeviceError(f"the LLRP reader at {self.host}:{self.port} refused to inventory: {refusal}")
        raise DeviceError("unreachable")

    def _config(self, want: ReaderSettings, masks: tuple[str, ...], caps: ReaderCapabilities,
                applied: AppliedSettings) -> Any:
        llrp = _sllurp()
        if want.mode_id is not None:
            caps.mode(want.mode_id)
        table = caps.power_table_dbm
        power_index = len(table)   # the reader's maximum, a reader's own default
        wanted = want.tx_power_dbm
        if wanted is not None:
            if not table:
                raise PoloError("the reader reports no transmit power table: leave out --power-dbm")
            power_index = min(range(len(table)), key=lambda i: abs(table[i] - wanted)) + 1
            if abs(table[power_index - 1] - wanted) > 0.13:
                applied.notes.append(f"--power-dbm {wanted:g}: the reader's nearest level is "
                                     f"{table[power_index - 1]:g} dBm")
            if not table[0] - 0.13 <= wanted <= table[-1] + 0.13:
                raise PoloError(f"--power-dbm {wanted:g} is outside the reader's "
                                f"{table[0]:g}-{table[-1]:g} dBm")
        frequencies: dict[str, Any] = {"HopTableId": 1, "ChannelList": [1], "Automatic": False}
        if want.channel is not None:
            if caps.hopping:
                raise PoloError(f"--channel {want.channel}: the reader's region requires frequency hopping over "
                                "its hop table; leave out --channel")
            if not 1 <= want.channel <= len(caps.channels_hz):
                raise PoloError(f"--channel {want.channel} is outside the reader's 1..{len(caps.channels_hz)}")
            frequencies["ChannelList"] = [want.channel]
        content = {"EnableROSpecID": True, "EnableAntennaID": True, "EnableChannelIndex": True,
                   "EnablePeakRSSI": True, "EnableFirstSeenTimestamp": True, "EnableLastSeenTimestamp": True,
                   "EnableTagSeenCount": True}
        impinj = caps.manufacturer == wire.IMPINJ_PEN
        options: dict[str, Any] = {
            "start_inventory": True, "reconnect": False, "reset_on_connect": True, "keepalive_interval": 5000,
            "session": want.session, "tag_population": 4, "report_every_n_tags": 1, "tx_power": power_index,
            "mode_identifier": want.mode_id, "tag_filter_mask": list(masks), "frequencies": frequencies,
            "tag_content_selector": content,
        }
        if impinj:
            options["impinj_search_mode"] = IMPINJ_DUAL_TARGET
            if want.phase:
                options["impinj_tag_content_selector"] = {"EnableRFPhaseAngle": True, "EnablePeakRSSI": True,
                                                          "EnableRFDopplerFrequency": False}
        return llrp.LLRPReaderConfig(options)

    def _describe(self, want: ReaderSettings, masks: tuple[str, ...], caps: ReaderCapabilities,
                  notes: list[str]) -> AppliedSettings:
        applied = AppliedSettings(self.host, self.port, session=want.session, select_epcs=list(masks),
                                  notes=list(notes))
        if want.mode_id is not None:
            mode = caps.mode(want.mode_id)
            applied.mode = {"id": mode.mode_id, "m": mode.m, "blf_hz": mode.blf_hz, "tari_s": mode.tari_max_s,
                            "pie": mode.pie}
        if caps.power_table_dbm:
            table = caps.power_table_dbm
            wanted = table[-1] if want.tx_power_dbm is None else want.tx_power_dbm
            applied.tx_power_dbm = min(table, key=lambda p: abs(p - wanted))
        if want.channel is not None:
            applied.channels = f"fixed channel {want.channel} ({caps.channels_hz[want.channel - 1] / 1e6:.3f} MHz)"
        elif caps.hopping:
            applied.channels = f"hopping over {len(caps.channels_hz)} channels"
        return applied

    # -- reads -----------------------------------------------------------------------------------------------
    def add_report_listener(self, listener: Callable[[list[dict[str, Any]]], None]) -> None:
        """``listener`` gets each RO_ACCESS_REPORT's tag reports as sllurp decoded them (values unconverted)."""
        self._report_listeners.append(listener)

    def drain(self) -> list[TagRead]:
        """The reads received since the last call."""
        out = []
        while True:
            try:
                out.append(self._reads.get_nowait())
            except queue.Empty:
                return out

    def reads(self, duration_s: float) -> list[TagRead]:
        """The reads of the next ``duration_s`` (the inventory must be running)."""
        self.drain()
        end = time.monotonic() + duration_s
        while time.monotonic() < end and self.connected.is_set():
            time.sleep(min(0.02, max(end - time.monotonic(), 0.0)))
        return self.drain()

    def stop(self) -> None:
        """Stop the inventory (delete the ROSpecs), keep the connection."""
        client = self._client
        if client is None or not self.inventorying.is_set():
            return
        llrp = _sllurp()
        done = threading.Event()

        def stopped(_state: Any, success: bool, *_args: Any) -> None:
            if success:
                client.llrp.setState(llrp.LLRPReaderState.STATE_CONNECTED)
            done.set()

        self.inventorying.clear()
        with self.rx_lock:
            client.llrp.stopPolitely(onCompletion=stopped)
        if not done.wait(self.timeout_s):
            self.health(f"reader {self.host}:{self.port} did not confirm the end of the inventory")

    def close(self) -> None:
        """Stop the inventory and disconnect (safe to call twice; a reader already gone is fine)."""
        self._closing = True
        client, self._client = self._client, None
        if client is None:
            return
        if self.connected.is_set():
            try:
                with self.rx_lock:
                    client.disconnect()
                client.join(self.timeout_s)
            except Exception:  # noqa: BLE001 - a reader that went away mid-goodbye has nothing left to stop
                pass
        client.hard_disconnect()
        self.connected.clear()

    def _hard_close(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            self._closing = True
            client.hard_disconnect()
            client.join(1.0)
            self._closing = False

    def __enter__(self) -> LlrpReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _client_class() -> type:
    llrp = _sllurp()
    from sllurp.llrp_errors import LLRPError, ReaderConfigurationError

    class Client(llrp.LLRPReaderClient):  # type: ignore[name-defined]
        """sllurp's client, reading every received message on its own."""

        def __init__(self, owner: LlrpReader, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self._owner = owner
            self._buffer = b""
            build = self.llrp.getROSpec

            def rospec(force_new: bool = False) -> Any:
                # sllurp's ROSpec starts itself on ENABLE (immediate trigger), which not every reader honours;
                # a null trigger and an explicit START_ROSPEC mean the same to all of them.
                spec = build(force_new)
                spec["ROBoundarySpec"]["ROSpecStartTrigger"]["ROSpecStartTriggerType"] = "Null"
                return spec

            self.llrp.getROSpec = rospec

        def raw_data_received(self, data: bytes) -> None:
            with self._owner.rx_lock:
                self._receive(data)

        def _receive(self, data: bytes) -> None:
            self._buffer += data
            while len(self._buffer) >= wire.HEADER.size:
                try:
                    mtype, length, _ = wire.split_header(self._buffer[: wire.HEADER.size])
                except wire.WireError as exc:
                    self._owner.malformed(f"{exc}; the rest of this read is lost")
                    self._buffer = b""
                    return
                if len(self._buffer) < length:
                    return
                raw, self._buffer = self._buffer[:length], self._buffer[length:]
                try:
                    if mtype != wire.CUSTOM:
                        # sllurp's decoder takes a parameter longer than its message as far as it goes; the
                        # framing is checked first (a reader's messages are parameters only, LLRP 1.0.1
                        # section 16), so a damaged report is dropped, not read with made-up fields.
                        for _ in wire.parse_params(raw[wire.HEADER.size :]):
                            pass
                    lmsg = llrp.LLRPMessage(msgbytes=raw)
                except (LLRPError, wire.WireError, KeyError, IndexError, ValueError, TypeError, struct.error) as exc:
                    self._owner.malformed(f"{wire.MESSAGE_NAMES.get(mtype, f'type {mtype}')}, {len(raw)} bytes: {exc}")
                    continue
                self._on_llrp_message_received(lmsg)
                if lmsg.getName() in ("DELETE_ROSPEC_RESPONSE", "DELETE_ACCESSSPEC_RESPONSE") and not lmsg.isSuccess():
                    # sllurp only deletes all specs (ID 0); a reader that has none may say so with an error,
                    # which leaves nothing undone, but sllurp would stop its connect sequence on it.
                    self._owner.nothing_to_delete(lmsg)
                    lmsg.msgdict[lmsg.getName()]["LLRPStatus"]["StatusCode"] = "Success"
                if lmsg.getName() == "ERROR_MESSAGE":
                    # A reader's answer to a message it does not take (some answer ENABLE_EVENTS_AND_REPORTS,
                    # which has no response, so); sllurp would give the session up. A request it was waiting
                    # for times out with its own line instead.
                    self._owner.error_message(lmsg)
                    continue
                try:
                    self.llrp.handleMessage(lmsg)
                except ReaderConfigurationError:
                    raise
                except (LLRPError, KeyError, IndexError, ValueError, TypeError) as exc:
                    self._owner.malformed(f"{lmsg.getName()}: {exc}")

    return Client


class _Client:
    """Factory for sllurp's client subclass (sllurp is imported when a reader is used, not with the CLI)."""

    def __new__(cls, owner: LlrpReader, *args: Any, **kwargs: Any) -> Any:
        return _client_class()(owner, *args, **kwargs)

"""LLRP reader control against two independent peers: sllurp's own client against our emulated reader, and our
client (`polo.reader`) against llrpkit's emulator and ours; refusals, a dropped connection, malformed messages,
a reader that never answers; the emulated run's whole path (LLRP -> the world's Select -> IQ -> receiver)."""

from __future__ import annotations

import asyncio
import socket
import struct
import threading
import time
from collections import Counter
from collections.abc import Iterator

import numpy as np
import pytest

from polo.array import load_array
from polo.errors import DeviceError, PoloError
from polo.protocol import llrp_wire as wire
from polo.reader.control import ReaderRequest
from polo.reader.llrp import LlrpReader, ReaderSettings, parse_host
from polo.reader.select import pick, seen_tags
from polo.sdr.emulator.llrp_reader import LlrpReaderEmulator, ReaderIdentity
from polo.sdr.gen2.regions import channel_plan
from polo.sdr.gen2.rf_modes import reader_modes
from polo.session import LiveSession, SessionConfig

# Ten tags in front of the reader, 0.3 m apart, the nearest (index 5) straight ahead.
EPCS = tuple(f"E2000000000000000000{k:04X}" for k in range(10))
TAGS = tuple((e, (0.3 * (k - 5), 1.2 + 0.25 * abs(k - 5), 0.0)) for k, e in enumerate(EPCS))
# How long a connection may take to get ready: the client runs on threads that a loaded test machine may not
# schedule for seconds (the product default, 5 s, is for a reader on a quiet host).
READY_S = 30.0


@pytest.fixture
def emulator(request: pytest.FixtureRequest) -> Iterator[LlrpReaderEmulator]:
    identity = getattr(request, "param", ReaderIdentity())
    lines: list[str] = []
    emu = LlrpReaderEmulator.standalone("room", TAGS, identity=identity, health=lines.append)
    emu.lines = lines
    yield emu
    emu.close()


def _sllurp_session(port: int, options: dict[str, object], seconds: float) -> tuple[list[dict], object]:
    from sllurp.llrp import LLRPReaderClient, LLRPReaderConfig

    got: list[dict] = []
    client = LLRPReaderClient("127.0.0.1", port, LLRPReaderConfig({"report_every_n_tags": 1, **options}))
    client.add_tag_report_callback(lambda _c, reports: got.extend(reports))
    client.connect()
    time.sleep(seconds)
    caps = client.llrp.capabilities
    client.disconnect(timeout=3)
    return got, caps


def test_sllurp_reads_our_capabilities_and_gets_only_the_selected_tag(emulator: LlrpReaderEmulator) -> None:
    options = {"mode_identifier": 1, "tx_power_dbm": 25.0, "tag_filter_mask": [EPCS[2]],
               "impinj_tag_content_selector": {"EnableRFPhaseAngle": True, "EnablePeakRSSI": True,
                                               "EnableRFDopplerFrequency": False},
               "tag_content_selector": {"EnablePeakRSSI": True, "EnableChannelIndex": True,
                                        "EnableFirstSeenTimestamp": True}}
    t0 = time.time()
    got, caps = _sllurp_session(emulator.port, options, 1.0)
    band = caps["RegulatoryCapabilities"]["UHFBandCapabilities"]  # type: ignore[index]
    rows = band["UHFC1G2RFModeTable"]["UHFC1G2RFModeTableEntry"]
    assert [r["ModeIdentifier"] for r in rows] == [m.mode_id for m in reader_modes()]
    for row, mode in zip(rows, reader_modes(), strict=True):
        assert row["BDR"] * (1, 2, 4, 8)[row["Mod"]] == pytest.approx(mode.blf_hz)
        assert row["PIE"] == pytest.approx(mode.pie * 1000) and row["MaxTari"] == pytest.approx(mode.tari_s * 1e9)
    plan = channel_plan("fcc")
    hop = band["FrequencyInformation"]["FrequencyHopTable"][0]
    assert np.allclose(np.array(hop["Frequency"]) * 1e3, plan.centres_hz)
    assert [p["TransmitPowerValue"] for p in band["TransmitPowerLevelTableEntry"]][:2] == [1000, 1025]
    assert got and Counter(r["EPC"] for r in got) == {EPCS[2].lower().encode(): len(got)}
    for r in got:
        assert 0 <= r["ImpinjRFPhaseAngle"] < 4096
        assert r["ImpinjPeakRSSI"] == pytest.approx(100 * r["PeakRSSI"], abs=50)
        assert 1 <= r["ChannelIndex"] <= plan.count
        assert t0 - 1 < r["FirstSeenTimestampUTC"] * 1e-6 < time.time() + 1


def test_sllurp_without_filter_reads_every_tag_and_nearer_tags_are_stronger(emulator: LlrpReaderEmulator) -> None:
    got, _ = _sllurp_session(emulator.port, {"tag_content_selector": {"EnablePeakRSSI": True},
                                             "keepalive_interval": 200}, 1.0)
    assert emulator.keepalive_acks >= 2
    by_epc: dict[str, list[float]] = {}
    for r in got:
        by_epc.setdefault(r["EPC"].decode().upper(), []).append(r["PeakRSSI"])
    assert set(by_epc) == set(EPCS)
    # Ground truth the reader never saw: the distances; the link budget makes the nearest the strongest.
    near, far = np.median(by_epc[EPCS[5]]), np.median(by_epc[EPCS[0]])
    assert near > far + 3


def test_our_client_selects_through_our_emulator_and_finds_the_strongest(emulator: LlrpReaderEmulator) -> None:
    lines: list[str] = []
    with LlrpReader("127.0.0.1", emulator.port, health=lines.append, timeout_s=READY_S) as reader:
        caps = reader.connect()
        assert caps.max_select_filters == 2 and caps.hopping and len(caps.modes) == len(reader_modes())
        reader.start(ReaderSettings(mode_id=1))
        survey = seen_tags(reader.reads(0.6), 0.6)
        reader.stop()
        assert len(survey) == len(EPCS) and pick(survey, "strongest") == EPCS[5]
        applied = reader.start(ReaderSettings(mode_id=1, tx_power_dbm=27.0, epcs=(EPCS[7],)))
        reads = reader.reads(0.6)
    assert applied.select_epcs == [EPCS[7]] and applied.tx_power_dbm == 27.0 and applied.mode["m"] == 2
    assert reads and {r.epc_hex for r in reads} == {EPCS[7]}
    assert all(r.phase_rad is not None and 0 <= r.phase_rad < 2 * np.pi for r in reads)
    # Every tag's reads shared the inventory before; the selected one has it alone now.
    assert len(reads) > 3 * max(t.reads for t in survey)


@pytest.mark.parametrize("emulator", [ReaderIdentity(max_select_filters=0)], indirect=True)
def test_a_reader_without_filters_runs_without_selection(emulator: LlrpReaderEmulator) -> None:
    lines: list[str] = []
    with LlrpReader("127.0.0.1", emulator.port, health=lines.append, timeout_s=READY_S) as reader:
        applied = reader.start(ReaderSettings(epcs=(EPCS[1],)))
        reads = reader.reads(0.5)
    assert applied.select_epcs == [] and any("no Select filters" in line for line in lines)
    assert len({r.epc_hex for r in reads}) > 3


@pytest.mark.parametrize("emulator", [ReaderIdentity(refuse=frozenset({"C1G2Filter"}))], indirect=True)
def test_a_refused_filter_is_one_line_and_the_inventory_goes_on(emulator: LlrpReaderEmulator) -> None:
    lines: list[str] = []
    with LlrpReader("127.0.0.1", emulator.port, health=lines.append, timeout_s=READY_S) as reader:
        applied = reader.start(ReaderSettings(mode_id=2, epcs=(EPCS[1],)))
        reads = reader.reads(0.5)
    refusals = [line for line in lines if "refused the Select filter" in line]
    assert len(refusals) == 1 and "C1G2Filter" in refusals[0] and applied.select_epcs == []
    assert applied.mode is not None and applied.mode["id"] == 2 and len({r.epc_hex for r in reads}) > 3


def test_settings_the_reader_cannot_take_are_clear_errors(emulator: LlrpReaderEmulator) -> None:
    with LlrpReader("127.0.0.1", emulator.port, timeout_s=READY_S) as reader:
        with pytest.raises(PoloError, match="no RF mode 9: use one of 0"):
            reader.start(ReaderSettings(mode_id=9))
        with pytest.raises(PoloError, match="requires frequency hopping"):
            reader.start(ReaderSettings(channel=3))
        with pytest.raises(PoloError, match="outside the reader's 10-30 dBm"):
            reader.start(ReaderSettings(tx_power_dbm=36.0))
    with pytest.raises(PoloError, match="HOST:PORT"):
        parse_host("reader:notaport")


def test_a_dropped_connection_keeps_every_report_sent_before_it(emulator: LlrpReaderEmulator) -> None:
    lines: list[str] = []
    with LlrpReader("127.0.0.1", emulator.port, health=lines.append, timeout_s=READY_S) as reader:
        reader.start(ReaderSettings())
        time.sleep(0.4)
        emulator.drop()
        time.sleep(0.2)
        reads = reader.drain()
        assert not reader.connected.is_set()
    assert len(reads) == emulator.reported > 10
    assert sum("dropped the LLRP connection" in line for line in lines) == 1


def test_malformed_messages_cost_only_themselves(emulator: LlrpReaderEmulator) -> None:
    lines: list[str] = []
    with LlrpReader("127.0.0.1", emulator.port, health=lines.append, timeout_s=READY_S) as reader:
        reader.start(ReaderSettings())
        time.sleep(0.2)
        # An RO_ACCESS_REPORT whose TagReportData claims more bytes than it has, then one of an unknown type.
        bad = struct.pack("!HH", 240, 60) + b"\x8d" + bytes(12)
        emulator.inject(wire.HEADER.pack((1 << 10) | 61, wire.HEADER.size + len(bad), 0) + bad)
        emulator.inject(wire.HEADER.pack((1 << 10) | 999, wire.HEADER.size, 0))
        time.sleep(0.3)
        reader.stop()
        reads = reader.drain()
    assert sum("malformed" in line for line in lines) >= 1
    assert len(reads) == emulator.reported > 10


def test_a_header_shorter_than_llrps_is_one_line_from_the_shared_framing(emulator: LlrpReaderEmulator) -> None:
    lines: list[str] = []
    with LlrpReader("127.0.0.1", emulator.port, health=lines.append, timeout_s=READY_S) as reader:
        reader.start(ReaderSettings())
        emulator.inject(wire.HEADER.pack((1 << 10) | 61, 4, 0))
        deadline = time.monotonic() + 5.0
        while not any("shorter than LLRP's 10-byte header" in line for line in lines) and time.monotonic() < deadline:
            time.sleep(0.02)
        reader.stop()
    assert any("malformed" in line and "message length 4 is shorter than LLRP's 10-byte header" in line
               for line in lines), lines


def _recv_message(sock: socket.socket) -> wire.Message:
    header = b""
    while len(header) < wire.HEADER.size:
        header += sock.recv(wire.HEADER.size - len(header))
    mtype, length, mid = wire.split_header(header)
    body = b""
    while len(body) < length - wire.HEADER.size:
        body += sock.recv(length - wire.HEADER.size - len(body))
    return wire.decode_message(mtype, mid, body)


def test_the_emulated_reader_answers_a_malformed_message_and_stays_up(emulator: LlrpReaderEmulator) -> None:
    with socket.create_connection(("127.0.0.1", emulator.port), timeout=5) as sock:
        assert _recv_message(sock).name == "READER_EVENT_NOTIFICATION"
        truncated = struct.pack("!HH", 177, 40) + bytes(6)          # a ROSpec claiming 40 bytes, 10 there
        sock.sendall(wire.message("ADD_ROSPEC", 7, truncated))
        answer = _recv_message(sock)
        assert answer.name == "ERROR_MESSAGE" and answer.message_id == 7
        status = wire.find(list(wire.parse_params(answer.body)), "LLRPStatus")[0]
        assert struct.unpack_from("!H", status.value)[0] == wire.M_PARAMETER_ERROR
        sock.sendall(wire.message("GET_READER_CAPABILITIES", 8, b"\x00"))
        assert _recv_message(sock).name == "GET_READER_CAPABILITIES_RESPONSE"
    assert sum("malformed" in line for line in emulator.lines) == 1


@pytest.mark.parametrize("emulator", [ReaderIdentity(answer=False)], indirect=True)
def test_a_reader_that_never_answers(emulator: LlrpReaderEmulator) -> None:
    reader = LlrpReader("127.0.0.1", emulator.port, timeout_s=0.5)
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match="did not get ready within 0.5 s"):
        reader.connect()
    assert time.monotonic() - t0 < 3
    reader.close()
    with pytest.raises(DeviceError, match="no LLRP reader at 127.0.0.1:1"):
        LlrpReader("127.0.0.1", 1).connect()


@pytest.fixture
def llrpkit_reader() -> Iterator[int]:
    from llrpkit.emulator.core import EmulatedTag, LLRPEmulator

    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    tags = [EmulatedTag(epc=bytes.fromhex(e), rssi_dbm=-50.0 - k) for k, e in enumerate(EPCS[:5])]
    emu = LLRPEmulator(tags=tags, reads_per_sec=300.0, antenna_count=1)
    asyncio.run_coroutine_threadsafe(emu.start(), loop).result(5)
    yield emu.port
    asyncio.run_coroutine_threadsafe(emu.stop(), loop).result(5)
    loop.call_soon_threadsafe(loop.stop)
    thread.join(5)


def test_our_client_against_llrpkits_emulator(llrpkit_reader: int) -> None:
    lines: list[str] = []
    with LlrpReader("127.0.0.1", llrpkit_reader, health=lines.append, timeout_s=READY_S) as reader:
        caps = reader.connect()
        assert caps.manufacturer == 25882 and caps.modes and caps.power_table_dbm[-1] == 30.0
        applied = reader.start(ReaderSettings(mode_id=caps.modes[2].mode_id, tx_power_dbm=25.0, epcs=(EPCS[3],)))
        selected = reader.reads(0.5)
        reader.stop()
        reader.start(ReaderSettings())
        everyone = reader.reads(0.5)
    assert applied.select_epcs == [EPCS[3]] and applied.tx_power_dbm == 25.0
    assert selected and {r.epc_hex for r in selected} == {EPCS[3]}
    assert all(r.phase_rad is not None and r.channel_index is not None for r in selected)
    assert {r.epc_hex for r in everyone} == set(EPCS[:5])


def test_the_emulated_run_selects_over_llrp_and_the_receiver_follows_the_pick() -> None:
    tags = ((EPCS[0], (1.0, 2.8, 0.0)), (EPCS[1], (-1.0, 3.6, 0.0)), (EPCS[2], (0.2, 4.2, 0.0)))
    lines: list[str] = []
    request = ReaderRequest("emulated", ReaderSettings(mode_id=1), pick="strongest", survey_s=0.3)
    with LiveSession.emulated(load_array(), "room", SessionConfig(), seed=2, tags=tags, realtime=False,
                              health=lines.append, reader=request) as session:
        assert session.reader is not None and session.reader.applied is not None
        picked = session.reader.picked
        assert picked in EPCS[:3] and session.config.epcs == (picked,)
        world = session.emulator.world
        assert world.reader.selects and world.reader.m == 2 and world.inventorying
        snaps = []
        for snap in session.snapshots():
            if snap.valid:
                snaps.append(snap)
            if len(snaps) == 2:
                break
        meta = session.reader.metadata()
    assert {s.epc for s in snaps} == {picked}
    assert meta["select_epcs"] == [picked] and meta["mode"]["id"] == 1
    assert any("selecting" in line for line in lines)

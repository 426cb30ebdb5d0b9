"""polo.link.BoardLink against the emulated board and against devices that are not our firmware."""

from __future__ import annotations

import os
import pty
import threading
import time
import tty

import pytest

from polo.errors import DeviceError
from polo.link import BoardCommandError, BoardLink, SlotConfig, SlotConfigError
from polo.link import constants as c
from polo.link.frame import cobs_decode, cobs_encode, crc16
from polo.sdr.emulator.board import BoardClock, EmulatedBoard, FirmwareCore


@pytest.fixture
def board():
    with EmulatedBoard(pace_baud=0) as b:
        yield b


class FakeDevice:
    """A pty device for the failure paths: answers with `respond(frame) -> bytes | None`."""

    def __init__(self, respond):
        self.respond = respond
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.running = True
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        buf = bytearray()
        while self.running:
            try:
                buf += os.read(self.master, 1024)
            except OSError:
                return
            while b"\x00" in buf:
                end = buf.index(b"\x00")
                frame = bytes(buf[:end])
                del buf[: end + 1]
                out = self.respond(frame)
                if out:
                    try:
                        os.write(self.master, out)
                    except OSError:
                        return

    def close(self):
        self.running = False
        os.close(self.slave)
        os.close(self.master)


def test_handshake_configure_start_hold_stop(board):
    with BoardLink(board.port) as link:
        assert link.info.protocol_version == c.PROTOCOL_VERSION
        assert link.info.definition_hash == c.DEFINITION_HASH
        cfg = SlotConfig(slot_us=60, guard_us=12, count=7, order=(7, 6, 5, 4, 3, 2, 1))
        link.configure(cfg)
        link.start()
        time.sleep(0.01)
        st = link.status()
        assert st.mode == c.Mode.RUNNING and st.config == cfg and st.host_configured
        link.hold(3)
        assert link.status().mode == c.Mode.HOLDING and board.open_elements()[2]
        link.stop()
        assert link.status().mode == c.Mode.STOPPED and not board.open_elements().any()


def test_firmware_rejections_raise_with_advice(board):
    with BoardLink(board.port) as link:
        with pytest.raises(BoardCommandError, match="out_of_range"):
            link.hold(40)
        link.start()
        with pytest.raises(BoardCommandError, match="bad_state"):
            link.save_defaults()
        assert link.status().bad_frames == 2


def test_host_side_limits():
    with pytest.raises(SlotConfigError, match="slot"):
        SlotConfig(slot_us=5)
    with pytest.raises(SlotConfigError, match="permutation"):
        SlotConfig(count=3, order=(1, 1, 2))
    with pytest.raises(SlotConfigError, match="guard"):
        SlotConfig(slot_us=50, guard_us=45)
    with pytest.raises(SlotConfigError, match="guard 3 us must be 0 or 12"):
        SlotConfig(slot_us=50, guard_us=3)


def test_reset_is_detected_and_the_configuration_restored(board):
    with BoardLink(board.port) as link:
        cfg = SlotConfig(slot_us=80, count=5)
        link.configure(cfg)
        link.hold(2)
        board.reset()  # reset button: firmware restarts from its defaults
        st = link.status()
        assert st.config == cfg and st.mode == c.Mode.HOLDING and st.held_state == 2
        link.reset()  # RESET command
        st = link.status()
        assert st.config == cfg and st.mode == c.Mode.HOLDING


def test_wrong_port_is_a_clear_error():
    with pytest.raises(DeviceError, match="cannot open serial port /dev/does-not-exist"):
        BoardLink("/dev/does-not-exist")


def test_a_device_that_echoes_is_not_our_firmware():
    with pytest.raises(DeviceError, match="no POLO firmware answered on loop://"):
        BoardLink("loop://", timeout_s=0.05, retries=1)


def test_a_silent_device_times_out_with_advice():
    dev = FakeDevice(lambda frame: None)
    try:
        with pytest.raises(DeviceError, match="is the firmware flashed"):
            BoardLink(dev.port, timeout_s=0.05, retries=1)
    finally:
        dev.close()


def _reply(raw_request: bytes, version: int, payload: bytes) -> bytes:
    raw = bytes([version, raw_request[1], raw_request[2] | c.REPLY_FLAG, 0]) + payload
    return cobs_encode(raw + crc16(raw).to_bytes(2, "big")) + b"\x00"


def test_incompatible_protocol_version_says_reflash():
    payload = c.MAGIC + bytes([c.PROTOCOL_VERSION + 1, 2, 0]) + (0x12345678).to_bytes(4, "little") + b"\x0b"
    dev = FakeDevice(lambda frame: _reply(cobs_decode(frame), c.PROTOCOL_VERSION + 1, payload))
    try:
        with pytest.raises(DeviceError, match="speaks protocol v2.*reflash"):
            BoardLink(dev.port, timeout_s=0.1)
    finally:
        dev.close()


def test_other_firmware_without_magic():
    dev = FakeDevice(lambda frame: _reply(cobs_decode(frame), c.PROTOCOL_VERSION, b"ACME" + bytes(8)))
    try:
        with pytest.raises(DeviceError, match="not the POLO firmware"):
            BoardLink(dev.port, timeout_s=0.1)
    finally:
        dev.close()


def test_lost_and_corrupted_frames_are_retried():
    core = FirmwareCore()
    calls = {"n": 0}

    def flaky(frame: bytes) -> bytes | None:
        calls["n"] += 1
        if calls["n"] % 3 == 1:
            return None  # request lost
        if calls["n"] % 3 == 2:
            corrupted = bytearray(frame)
            corrupted[-1] ^= 0x01
            return core.feed(bytes(corrupted) + b"\x00")  # bit error: the firmware NACKs bad_crc
        return core.feed(frame + b"\x00")

    dev = FakeDevice(flaky)
    try:
        with BoardLink(dev.port, timeout_s=0.05, retries=3) as link:
            link.configure(SlotConfig(count=4))
            assert link.status().config.count == 4
            assert link.retry_count >= 4
    finally:
        dev.close()


class TcpBoard:
    """The firmware core behind a TCP port (pyserial's socket:// URL); drop() cuts the connection
    like a USB re-enumeration after a board reset, and the next connection sees a reset board."""

    def __init__(self):
        import socket

        self.core = FirmwareCore()
        self.server = socket.create_server(("127.0.0.1", 0))
        self.url = f"socket://127.0.0.1:{self.server.getsockname()[1]}"
        self.conn = None
        self.running = True
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        while self.running:
            try:
                conn, _ = self.server.accept()
            except OSError:
                return
            self.conn = conn
            while True:
                try:
                    data = conn.recv(1024)
                except OSError:
                    break
                if not data:
                    break
                out = self.core.feed(data)
                if out:
                    conn.sendall(out)
            conn.close()

    def drop(self):
        import socket

        self.core.reset()
        assert self.conn is not None
        self.conn.shutdown(socket.SHUT_RDWR)

    def close(self):
        self.running = False
        self.server.close()


def test_reconnects_after_the_port_drops_and_restores_the_configuration():
    board = TcpBoard()
    try:
        with BoardLink(board.url, timeout_s=0.1, retries=1, reconnect_s=3.0) as link:
            cfg = SlotConfig(slot_us=90, count=6)
            link.configure(cfg)
            link.start()
            board.drop()
            st = link.status()
            assert link.reconnect_count == 1
            assert st.config == cfg and st.mode == c.Mode.RUNNING and st.host_configured
    finally:
        board.close()


def test_gives_up_with_a_clear_message_when_the_board_stays_away():
    dev = FakeDevice(lambda frame: FirmwareCore().feed(frame + b"\x00"))
    link = BoardLink(dev.port, timeout_s=0.05, retries=1, reconnect_s=0.3)
    dev.close()
    with pytest.raises(DeviceError, match="could not reconnect"):
        link.status()
    link.close()


def test_a_second_configure_waits_for_the_frame_boundary():
    # The board's time follows the wall clock; slowed 100x, its 48 ms frame lasts 4.8 s, so the second
    # configure lands inside it however loaded the machine is.
    with EmulatedBoard(BoardClock(ppm=-990_000.0), pace_baud=0) as board, BoardLink(board.port) as link:
        link.configure(SlotConfig(slot_us=4000, count=11))
        link.configure(SlotConfig(slot_us=50, count=11))  # busy until the 48 ms frame ends: retried
        assert link.retry_count >= 1
        assert link.status().config.slot_us == 50

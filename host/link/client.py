"""The serial link to the board: pyserial, framed requests with retries, handshake and reconnect.

Timeouts are sized for the LaunchPad's 9600 baud back-channel UART: the longest request plus the
longest reply is about 75 byte times (78 ms), plus the information-memory write of save_defaults.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass

import serial

from polo.errors import DeviceError
from polo.link import constants as c
from polo.link.config import BoardStatus, FirmwareInfo, SlotConfig
from polo.link.frame import Reply, decode_reply, encode_request

MAX_FRAME_BYTES = c.MAX_DECODED + 2  # COBS overhead + delimiter
DEFAULT_TIMEOUT_S = 2 * MAX_FRAME_BYTES * c.BYTE_TIME_US * 1e-6 + 0.15
RETRYABLE = {c.ErrorCode.BAD_FRAME, c.ErrorCode.BAD_CRC, c.ErrorCode.BUSY}
# `busy`: a configuration waits for the frame boundary; the longest frame is (N + 2) slots of 4 ms.
BUSY_WAIT_S = (c.MAX_ELEMENTS + 2) * c.SLOT_US_MAX * 1e-6
ADVICE = {
    c.ErrorCode.BAD_VERSION: "the firmware speaks another protocol version: reflash it with `polo flash`",
    c.ErrorCode.UNKNOWN_COMMAND: "the firmware does not know this command: reflash it with `polo flash`",
    c.ErrorCode.BAD_LENGTH: "host and firmware disagree on a payload: reflash with `polo flash`",
    c.ErrorCode.OUT_OF_RANGE: "a value is outside the firmware's limits (hw/protocol.toml [limits])",
    c.ErrorCode.BAD_STATE: "not allowed in the board's current mode (stop the sequence first)",
    c.ErrorCode.FLASH: "the information memory write failed: retry, or the MCU's flash is worn",
}


class BoardCommandError(DeviceError):
    """The firmware rejected a command (NACK with an error code)."""

    def __init__(self, command: c.Command, code: c.ErrorCode) -> None:
        self.command = command
        self.code = code
        advice = ADVICE.get(code, "retry; if it persists, reset the board")
        super().__init__(f"board rejected {command.name.lower()}: {code.name.lower()}; {advice}")


@dataclass
class _Desired:
    """What the host last asked for, restored after the board resets."""

    config: SlotConfig | None = None
    mode: c.Mode | None = None
    held_state: int = 0


class BoardLink:
    """A POLO board on a serial port (a device path, or any pyserial URL such as ``socket://``).

    Opening performs the VERSION handshake and raises :class:`polo.errors.DeviceError` with what to
    do for a wrong port, a device that is not our firmware, or an incompatible protocol.
    """

    def __init__(self, port: str, *, timeout_s: float = DEFAULT_TIMEOUT_S, retries: int = 3,
                 reconnect_s: float = 5.0) -> None:
        self.port = port
        self.timeout_s = timeout_s
        self.retries = retries
        self.reconnect_s = reconnect_s
        self.retry_count = 0
        self.reconnect_count = 0
        self.restore_count = 0  # times the host's configuration was restored after a board reset
        self._seq = 0
        self._rx = bytearray()
        self._desired = _Desired()
        self._serial: serial.SerialBase | None = None
        self._open_port()
        try:
            self.info = self._handshake()
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> BoardLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._serial is not None:
            self._serial.close()
            self._serial = None

    def _open_port(self) -> None:
        try:
            self._serial = serial.serial_for_url(self.port, baudrate=c.BAUD, timeout=0.01, write_timeout=1.0)
        except (serial.SerialException, ValueError, OSError) as exc:
            reason = getattr(exc, "strerror", None) or str(exc)
            raise DeviceError(
                f"cannot open serial port {self.port}: {reason}; list ports with `python -m serial.tools.list_ports`"
            ) from None
        self._serial.reset_input_buffer()
        self._rx.clear()

    def _handshake(self) -> FirmwareInfo:
        try:
            reply = self._transact(c.Command.VERSION, b"", reconnect=False, any_version=True)
        except _NoAnswer as exc:
            raise DeviceError(
                f"no POLO firmware answered on {self.port} at {c.BAUD} baud ({exc}): is it the LaunchPad's"
                " application UART, and is the firmware flashed (`polo flash`)?"
            ) from None
        payload = reply.payload
        if len(payload) < 12 or payload[:4] != c.MAGIC:
            raise DeviceError(f"the device on {self.port} is not the POLO firmware (no POLO magic in VERSION)")
        protocol, major, minor, definition, max_elements = struct.unpack_from("<BBBIB", payload, 4)
        if protocol != c.PROTOCOL_VERSION or definition != c.DEFINITION_HASH:
            raise DeviceError(
                f"firmware on {self.port} speaks protocol v{protocol} (definition {definition:08x}), this host"
                f" v{c.PROTOCOL_VERSION} ({c.DEFINITION_HASH:08x}): reflash the board with `polo flash`"
            )
        return FirmwareInfo(protocol, f"{major}.{minor}", definition, max_elements)

    # -- commands --------------------------------------------------------------------------------

    def version(self) -> FirmwareInfo:
        return self._handshake()

    def status(self) -> BoardStatus:
        """STATUS; if the board was reset since the host configured it, restores that first."""
        st = BoardStatus.from_payload(self._transact(c.Command.STATUS).payload)
        if not st.host_configured and self._desired.mode is not None:
            self._restore()
            st = BoardStatus.from_payload(self._transact(c.Command.STATUS).payload)
        return st

    def configure(self, config: SlotConfig) -> None:
        """Takes effect at the next frame boundary while running, at once otherwise."""
        if config.count > self.info.max_elements:
            raise DeviceError(f"the board drives at most {self.info.max_elements} elements, not {config.count}")
        self._transact(c.Command.CONFIGURE, config.to_bytes())
        self._desired.config = config

    def start(self) -> None:
        self._transact(c.Command.START)
        self._desired.mode = c.Mode.RUNNING

    def stop(self) -> None:
        self._transact(c.Command.STOP)
        self._desired.mode = c.Mode.STOPPED

    def hold(self, state: int) -> None:
        """Freeze one state: 0 = t_0 (all shorted), i = element i open alone, count + 1 = all open."""
        if not 0 <= state <= 255:
            raise DeviceError(f"hold state {state} must be 0..count + 1")
        self._transact(c.Command.HOLD, bytes([state]))
        self._desired.mode = c.Mode.HOLDING
        self._desired.held_state = state

    def save_defaults(self) -> None:
        """Store the current configuration in information memory (board stopped or holding)."""
        self._transact(c.Command.SAVE_DEFAULTS)

    def clear_defaults(self) -> None:
        self._transact(c.Command.CLEAR_DEFAULTS)

    def reset(self) -> None:
        """Reset the MCU; the link then restores the host's configuration on the next status()."""
        self._transact(c.Command.RESET)

    def round_trip_s(self) -> float:
        """Wall time of one STATUS request and its reply."""
        t0 = time.perf_counter()
        self._transact(c.Command.STATUS)
        return time.perf_counter() - t0

    # -- transport -------------------------------------------------------------------------------

    def _restore(self) -> None:
        self.restore_count += 1
        desired = self._desired
        if desired.config is not None:
            self._transact(c.Command.CONFIGURE, desired.config.to_bytes(), reconnect=False)
        if desired.mode == c.Mode.RUNNING:
            self._transact(c.Command.START, reconnect=False)
        elif desired.mode == c.Mode.HOLDING:
            self._transact(c.Command.HOLD, bytes([desired.held_state]), reconnect=False)
        elif desired.mode == c.Mode.STOPPED:
            self._transact(c.Command.STOP, reconnect=False)

    def _reconnect(self) -> None:
        """Reopen the port (a USB re-enumeration after a reset) and handshake again, within reconnect_s."""
        deadline = time.monotonic() + self.reconnect_s
        last: Exception | None = None
        while time.monotonic() < deadline:
            self.close()
            try:
                self._open_port()
                self.info = self._handshake()
                self.reconnect_count += 1
                self._restore()
                return
            except DeviceError as exc:
                last = exc
                time.sleep(0.2)
        raise DeviceError(f"lost the board on {self.port} and could not reconnect within {self.reconnect_s} s ({last})")

    def _transact(self, command: c.Command, payload: bytes = b"", *, reconnect: bool = True,
                  any_version: bool = False) -> Reply:
        try:
            return self._attempts(command, payload, any_version)
        except (_NoAnswer, serial.SerialException, OSError) as exc:
            if not reconnect or self.reconnect_s <= 0:
                if isinstance(exc, _NoAnswer):
                    raise
                raise DeviceError(f"serial port {self.port} failed: {exc}; is the board still plugged in?") from None
            self._reconnect()
            return self._attempts(command, payload, any_version)

    def _attempts(self, command: c.Command, payload: bytes, any_version: bool) -> Reply:
        garbage = 0
        for attempt in range(self.retries + 1):
            if attempt:
                self.retry_count += 1
            self._seq = (self._seq + 1) & 0xFF
            seq = self._seq
            assert self._serial is not None
            self._serial.write(encode_request(seq, command, payload))
            reply = self._await_reply(seq)
            if reply is None:
                continue
            if isinstance(reply, DeviceError):
                garbage += 1
                continue
            if reply.status == c.ErrorCode.OK:
                if reply.version != c.PROTOCOL_VERSION and not any_version:
                    raise DeviceError(
                        f"firmware on {self.port} replies with protocol v{reply.version}: reflash with `polo flash`"
                    )
                return reply
            code = c.ErrorCode(reply.status) if reply.status in c.ErrorCode._value2member_map_ else None
            if code is None:
                garbage += 1
                continue
            if code in RETRYABLE:
                time.sleep(BUSY_WAIT_S if code == c.ErrorCode.BUSY else 0.002)
                continue
            raise BoardCommandError(command, code)
        if garbage:
            raise _NoAnswer(f"{garbage} replies that are not POLO frames: wrong port or wrong firmware?")
        raise _NoAnswer(f"no reply to {command.name.lower()} after {self.retries + 1} tries of {self.timeout_s:.2f} s")

    def _await_reply(self, seq: int) -> Reply | DeviceError | None:
        """The reply with this seq (or a seq-less NACK), a decoding error, or None on timeout."""
        assert self._serial is not None
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            chunk = self._serial.read(max(1, self._serial.in_waiting))
            self._rx += chunk
            while b"\x00" in self._rx:
                end = self._rx.index(b"\x00")
                encoded = bytes(self._rx[:end])
                del self._rx[: end + 1]
                if not encoded:
                    continue
                try:
                    reply = decode_reply(encoded)
                except DeviceError as exc:
                    return exc
                if reply.seq == seq or reply.status in (c.ErrorCode.BAD_FRAME, c.ErrorCode.BAD_CRC):
                    return reply
        return None


class _NoAnswer(DeviceError):
    """No usable reply after every retry."""

"""Slot sequencer configuration and board status as the host sees them (payloads of hw/protocol.toml)."""

from __future__ import annotations

import struct
from dataclasses import dataclass

from polo.errors import PoloError
from polo.link import constants as c


class SlotConfigError(PoloError):
    """A slot configuration outside the firmware's limits."""


@dataclass(frozen=True)
class SlotConfig:
    """The TCE sequence: t_0 (all shorted), then ``order`` one element open at a time, ``slot_us`` each.

    ``guard_us``: at each slot boundary the lines first return to all-shorted for this long
    (break before make). ``marker``: an extra all-open slot ends each frame, for receiver alignment.
    ``open_high``: the line level while an element is open, set by the board's wiring.
    """

    slot_us: int = c.DEFAULT_SLOT_US
    guard_us: int = c.DEFAULT_GUARD_US
    count: int = c.DEFAULT_COUNT
    order: tuple[int, ...] | None = None
    open_high: bool = c.OPEN_LEVEL == 1
    marker: bool = c.DEFAULT_MARKER

    def __post_init__(self) -> None:
        if self.order is None:
            object.__setattr__(self, "order", tuple(range(1, self.count + 1)))
        else:
            object.__setattr__(self, "order", tuple(int(e) for e in self.order))
        self.validate()

    @property
    def element_order(self) -> tuple[int, ...]:
        assert self.order is not None
        return self.order

    @property
    def frame_slots(self) -> int:
        return self.count + 1 + int(self.marker)

    @property
    def frame_us(self) -> int:
        return self.slot_us * self.frame_slots

    def validate(self) -> None:
        if not c.COUNT_MIN <= self.count <= c.MAX_ELEMENTS:
            raise SlotConfigError(f"element count {self.count} outside {c.COUNT_MIN}..{c.MAX_ELEMENTS} (board maximum)")
        if not c.SLOT_US_MIN <= self.slot_us <= c.SLOT_US_MAX:
            raise SlotConfigError(f"slot {self.slot_us} us outside {c.SLOT_US_MIN}..{c.SLOT_US_MAX} us")
        top = min(c.GUARD_US_MAX, self.slot_us - c.GUARD_MARGIN_US)
        if self.guard_us != 0 and not c.GUARD_US_MIN <= self.guard_us <= top:
            raise SlotConfigError(
                f"guard {self.guard_us} us must be 0 or {c.GUARD_US_MIN}..{top} us for {self.slot_us} us slots"
            )
        if sorted(self.element_order) != list(range(1, self.count + 1)):
            raise SlotConfigError(f"element order {self.element_order} must be a permutation of 1..{self.count}")

    def to_bytes(self) -> bytes:
        flags = (c.Flag.OPEN_HIGH if self.open_high else 0) | (c.Flag.MARKER if self.marker else 0)
        return struct.pack("<HHBB", self.slot_us, self.guard_us, flags, self.count) + bytes(self.element_order)

    @classmethod
    def from_bytes(cls, data: bytes) -> SlotConfig:
        slot_us, guard_us, flags, count = struct.unpack_from("<HHBB", data)
        return cls(
            slot_us=slot_us,
            guard_us=guard_us,
            count=count,
            order=tuple(data[6 : 6 + count]),
            open_high=bool(flags & c.Flag.OPEN_HIGH),
            marker=bool(flags & c.Flag.MARKER),
        )


@dataclass(frozen=True)
class FirmwareInfo:
    """The VERSION reply."""

    protocol_version: int
    firmware_version: str
    definition_hash: int
    max_elements: int


@dataclass(frozen=True)
class BoardStatus:
    """The STATUS reply."""

    mode: c.Mode
    held_state: int
    frame_count: int
    bad_frames: int
    last_error: c.ErrorCode
    host_configured: bool
    defaults_from_flash: bool
    pending: bool
    config: SlotConfig

    @classmethod
    def from_payload(cls, payload: bytes) -> BoardStatus:
        mode, held, frames, bad, last, flags = struct.unpack_from("<BBIHBB", payload)
        return cls(
            mode=c.Mode(mode),
            held_state=held,
            frame_count=frames,
            bad_frames=bad,
            last_error=c.ErrorCode(last),
            host_configured=bool(flags & c.StatusFlag.HOST_CONFIGURED),
            defaults_from_flash=bool(flags & c.StatusFlag.DEFAULTS_FROM_FLASH),
            pending=bool(flags & c.StatusFlag.PENDING),
            config=SlotConfig.from_bytes(payload[10:]),
        )

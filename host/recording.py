"""What a POLO recording says about itself: the ``polo:`` global fields of its SigMF metadata.

A recording is self-describing, so that `polo replay` rebuilds exactly the receiver that ran: the array
definition's hash and name, the board's switch configuration as the board reported it, the tags' reply format
(or that the receiver read it off the reader's Queries), and the run's own settings (packets per snapshot,
the tags followed, the processing block). The fields are declared as the ``polo`` extension in
``core:extensions``.
"""

from __future__ import annotations

import math
from typing import Any

from polo.array import ArrayDefinition
from polo.errors import RecordingError
from polo.link.config import SlotConfig, SlotConfigError
from polo.sdr.gen2.tag_encoding import ReplyFormat, TagEncodingError
from polo.sdr.receiver import ReceiverConfig
from polo.session import slot_plan

RECORDING_VERSION = 2


def reply_format_fields(fmt: ReplyFormat) -> dict[str, Any]:
    return {"blf_hz": fmt.blf_hz, "m": fmt.m, "trext": fmt.trext}


def recording_metadata(array: ArrayDefinition, switch: SlotConfig, *, source: str, gain_db: float | None,
                       reply: ReplyFormat | None, run: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``polo:`` global fields. ``reply`` None: the receiver learns the format from the Queries (a live
    run); ``run``: the live run's receiver settings (packets, epcs, block_s)."""
    meta: dict[str, Any] = {
        "polo:version": RECORDING_VERSION,
        "polo:source": source,
        "polo:gain_db": None if gain_db is None else float(gain_db),
        "polo:array_sha256": array.sha256,
        "polo:array_name": array.name,
        "polo:switch_config": {
            "slot_us": switch.slot_us,
            "guard_us": switch.guard_us,
            "count": switch.count,
            "order": list(switch.element_order),
            "marker": switch.marker,
            "open_high": switch.open_high,
        },
    }
    if reply is not None:
        meta["polo:reply_format"] = reply_format_fields(reply)
    if run is not None:
        meta["polo:run"] = run
    return meta


def switch_config_from(meta: dict[str, Any], array: ArrayDefinition) -> SlotConfig:
    """The board's configuration a recording was made with (the firmware's defaults, marker on, if absent)."""
    sw = meta.get("polo:switch_config")
    if sw is None:
        return SlotConfig(count=array.count, marker=True)
    if not isinstance(sw, dict):
        raise RecordingError(f"the recording's polo:switch_config is {type(sw).__name__}, not a table: "
                             "fix the metadata or re-record it")
    try:
        count = _whole(sw.get("count", array.count), "count")
        order = sw.get("order", list(range(1, count + 1)))
        if not isinstance(order, list):
            raise TypeError(f"order {order!r} is not a list")
        return SlotConfig(slot_us=_whole(sw.get("slot_us", 50), "slot_us"),
                          guard_us=_whole(sw.get("guard_us", 0), "guard_us"), count=count,
                          order=tuple(_whole(v, "order entry") for v in order),
                          marker=_flag(sw.get("marker", True), "marker"),
                          open_high=_flag(sw.get("open_high", False), "open_high"))
    except (TypeError, ValueError, SlotConfigError) as exc:
        raise RecordingError(f"the recording's polo:switch_config is malformed ({exc}): re-record it") from None


def _whole(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} {value!r} is not a whole number")
    return value


def _flag(value: object, name: str) -> bool:
    if not isinstance(value, bool):
        raise TypeError(f"{name} {value!r} is not true or false")
    return value


def _positive(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} {value!r} is not a positive number")
    return float(value)


def receiver_config_from(meta: dict[str, Any], rate_hz: float, array: ArrayDefinition) -> ReceiverConfig:
    """The receiver a recording was made for: the live run's own settings where it recorded them."""
    plan = slot_plan(switch_config_from(meta, array))
    rf = meta.get("polo:reply_format") or {}
    run = meta.get("polo:run") or {}
    try:
        if not isinstance(rf, dict) or not isinstance(run, dict):
            raise TypeError("polo:reply_format and polo:run must be tables")
        learn = _flag(run.get("reply_learned", not rf), "reply_learned")
        fmt = None if learn else ReplyFormat(blf_hz=_positive(rf["blf_hz"], "blf_hz"), m=_whole(rf.get("m", 4), "m"),
                                              trext=_flag(rf.get("trext", False), "trext"))
        packets = _whole(run.get("packets", ReceiverConfig.packets), "packets")
        if packets < 1:
            raise ValueError(f"packets {packets} is below 1")
        epcs = run.get("epcs", [])
        if not isinstance(epcs, list) or not all(isinstance(e, str) for e in epcs):
            raise TypeError(f"epcs {epcs!r} is not a list of hex EPCs")
        return ReceiverConfig(sample_rate_hz=rate_hz, plan=plan, reply=fmt, packets=packets,
                              epcs=tuple(e.upper() for e in epcs),
                              block_s=_positive(run.get("block_s", ReceiverConfig.block_s), "block_s"))
    except (TypeError, ValueError, KeyError, AttributeError, TagEncodingError) as exc:
        raise RecordingError(f"the recording's polo: metadata is malformed ({exc}): re-record it") from None

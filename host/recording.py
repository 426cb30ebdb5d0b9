"""What a POLO recording says about itself: the ``polo:`` global fields of its SigMF metadata.

A recording is self-describing, so that `polo replay` rebuilds exactly the receiver that ran: the array
definition's hash and name, the board's switch configuration as the board reported it, the tags' reply format
(or that the receiver read it off the reader's Queries), and the run's own settings (packets per snapshot,
the tags followed, the processing block). The fields are declared as the ``polo`` extension in
``core:extensions``.
"""

from __future__ import annotations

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
        raise RecordingError("the recording's polo:switch_config is not a table: re-record it")
    try:
        count = int(sw.get("count", array.count))
        order = tuple(int(v) for v in sw.get("order", range(1, count + 1)))
        return SlotConfig(slot_us=int(sw.get("slot_us", 50)), guard_us=int(sw.get("guard_us", 0)), count=count,
                          order=order, marker=bool(sw.get("marker", True)), open_high=bool(sw.get("open_high", False)))
    except (TypeError, ValueError, SlotConfigError) as exc:
        raise RecordingError(f"the recording's polo:switch_config is malformed ({exc}): re-record it") from None


def receiver_config_from(meta: dict[str, Any], rate_hz: float, array: ArrayDefinition) -> ReceiverConfig:
    """The receiver a recording was made for: the live run's own settings where it recorded them."""
    plan = slot_plan(switch_config_from(meta, array))
    rf = meta.get("polo:reply_format") or {}
    run = meta.get("polo:run") or {}
    try:
        learn = bool(run.get("reply_learned", not rf))
        fmt = None if learn else ReplyFormat(blf_hz=float(rf["blf_hz"]), m=int(rf.get("m", 4)),
                                              trext=bool(rf.get("trext", False)))
        return ReceiverConfig(sample_rate_hz=rate_hz, plan=plan, reply=fmt,
                              packets=int(run.get("packets", ReceiverConfig.packets)),
                              epcs=tuple(str(e).upper() for e in run.get("epcs", ())),
                              block_s=float(run.get("block_s", ReceiverConfig.block_s)))
    except (TypeError, ValueError, KeyError, AttributeError, TagEncodingError) as exc:
        raise RecordingError(f"the recording's polo: metadata is malformed ({exc}): re-record it") from None

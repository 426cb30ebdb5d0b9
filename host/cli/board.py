"""``polo board ...``: bring-up commands over the serial link; ``polo bench link``: round trips.

``--port`` (default ``$POLO_PORT``) takes a device (``/dev/ttyACM0``, ``COM5``) or a pyserial URL;
``emulated`` runs the emulated board (the firmware core on a pseudo-terminal) for a dry run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import time
from collections.abc import Callable, Iterator

from polo.cli.common import element_order, non_negative_int, positive_int
from polo.cli.main import CommandTree, add_array_option
from polo.errors import PoloError
from polo.link import BoardLink, BoardStatus, SlotConfig
from polo.link import constants as c

EMULATED = "emulated"


@contextlib.contextmanager
def _link(port: str) -> Iterator[BoardLink]:
    if port == EMULATED:
        from polo.sdr.emulator.board import EmulatedBoard

        with EmulatedBoard() as board, BoardLink(board.port) as link:
            yield link
        return
    with BoardLink(port) as link:
        yield link


def _status_dict(st: BoardStatus) -> dict:
    cfg = st.config
    return {
        "mode": st.mode.name.lower(),
        "held_state": st.held_state,
        "frame_count": st.frame_count,
        "bad_frames": st.bad_frames,
        "last_error": st.last_error.name.lower(),
        "host_configured": st.host_configured,
        "defaults_from_flash": st.defaults_from_flash,
        "config": {
            "slot_us": cfg.slot_us,
            "guard_us": cfg.guard_us,
            "count": cfg.count,
            "order": list(cfg.element_order),
            "open_high": cfg.open_high,
            "marker": cfg.marker,
        },
    }


def _version(args: argparse.Namespace) -> int:
    with _link(args.port) as link:
        info = link.info
    print(
        f"POLO firmware {info.firmware_version}, protocol v{info.protocol_version}, definition"
        f" {info.definition_hash:08x}, {info.max_elements} elements max"
    )
    return 0


def _status(args: argparse.Namespace) -> int:
    with _link(args.port) as link:
        st = link.status()
    if args.json:
        print(json.dumps(_status_dict(st)))
    else:
        d = _status_dict(st)
        cfg = d.pop("config")
        print(" ".join(f"{k}={v}" for k, v in d.items()))
        print(" ".join(f"{k}={v}" for k, v in cfg.items()))
    return 0


def _simple(action: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        with _link(args.port) as link:
            getattr(link, action)()
        print(f"board: {action.replace('_', ' ')} ok")
        return 0

    return run


def _hold(args: argparse.Namespace) -> int:
    with _link(args.port) as link:
        link.hold(args.state)
    print(f"board: holding state {args.state}")
    return 0


def _configure(args: argparse.Namespace) -> int:
    count = args.count
    if count is None:
        from polo.array import load_array

        count = load_array(args.array).count
    order = tuple(int(v) for v in args.order.split(",")) if args.order else None
    try:
        config = SlotConfig(slot_us=args.slot_us, guard_us=args.guard_us, count=count, order=order,
                            marker=args.marker, open_high=c.OPEN_LEVEL == 1)
    except ValueError:
        raise PoloError("--order must be comma-separated element numbers, e.g. 1,2,3") from None
    with _link(args.port) as link:
        link.configure(config)
        if args.save:
            link.stop()
            link.save_defaults()
            link.start()
    print(f"board: configured {config.count} elements, {config.slot_us} us slots, frame {config.frame_us} us")
    return 0


def _bench_link(args: argparse.Namespace) -> int:
    from polo.sdr.emulator.board import EmulatedBoard

    result: dict = {"commands": args.count}
    for label, pace in (("paced_9600", c.BAUD), ("unpaced", 0)):
        with EmulatedBoard(pace_baud=pace) as board, BoardLink(board.port) as link:
            samples = [link.round_trip_s() for _ in range(args.count)]
            t0 = time.perf_counter()
            link.configure(SlotConfig())
            configure_s = time.perf_counter() - t0
            result[label] = {
                "status_round_trip_ms_median": round(statistics.median(samples) * 1e3, 3),
                "status_round_trip_ms_p95": round(sorted(samples)[int(0.95 * (len(samples) - 1))] * 1e3, 3),
                "status_round_trip_ms_max": round(max(samples) * 1e3, 3),
                "configure_round_trip_ms": round(configure_s * 1e3, 3),
                "retries": link.retry_count,
            }
    result["wire_time_ms_status"] = round((6 + 34) * 10 / c.BAUD * 1e3, 3)
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return 0


def register(tree: CommandTree) -> None:
    board = tree.top.add_parser("board", help="talk to the tag array board (bring-up)")
    sub = board.add_subparsers(dest="board_command", metavar="ACTION", required=True)

    def add(name: str, help_text: str, handler: object) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text)
        default = os.environ.get("POLO_PORT")
        p.add_argument("--port", required=default is None, default=default,
                       help=f"serial port or pyserial URL ('{EMULATED}' for the emulated board; default $POLO_PORT)")
        p.set_defaults(handler=handler)
        return p

    add("version", "firmware and protocol version (the handshake)", _version)
    add("status", "mode, frame counter, errors, configuration", _status).add_argument(
        "--json", action="store_true", help="one JSON object on stdout"
    )
    add("start", "run the TCE sequence from t_0", _simple("start"))
    add("stop", "stop; all elements shorted", _simple("stop"))
    add("save-defaults", "store the configuration as power-on default (board stopped)", _simple("save_defaults"))
    add("clear-defaults", "forget the stored default", _simple("clear_defaults"))
    hold = add("hold", "freeze one state: 0 = t_0, i = element i open, count + 1 = all open", _hold)
    hold.add_argument("state", type=non_negative_int)
    cfg = add("configure", "set slot length, guard, element count and order", _configure)
    cfg.add_argument("--slot-us", type=positive_int, default=c.DEFAULT_SLOT_US)
    cfg.add_argument("--guard-us", type=non_negative_int, default=c.DEFAULT_GUARD_US)
    cfg.add_argument("--count", type=positive_int, default=None, help="elements (default: the array definition's N)")
    cfg.add_argument("--order", type=element_order, default=None, help="element order, e.g. 1,3,2 (default 1..N)")
    cfg.add_argument("--marker", action="store_true", help="append the all-open frame-marker slot")
    cfg.add_argument("--save", action="store_true", help="also store it as the power-on default")
    add_array_option(cfg)

    bench = tree.bench.add_parser("link", help="command round trip on the emulated board")
    bench.add_argument("--json", action="store_true", help="one JSON object on stdout")
    bench.add_argument("--count", type=positive_int, default=30, help="STATUS round trips per run")
    bench.set_defaults(handler=_bench_link)

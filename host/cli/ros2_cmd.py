"""``polo bag``: JSON Lines fixes to a ROS 2 MCAP bag, and a bag back to fixes.

``polo bag FIXES.jsonl --out run.mcap [--mount X,Y,Z,YAW_DEG]`` (``-`` reads stdin, so ``polo run ... | polo bag -
--out run.mcap`` works) writes the messages `polo run --bag` writes (`polo.ros2.convert`); ``polo bag --read
run.mcap`` prints the bag's fixes as the JSON Lines they came from (``--json``: one object with the fixes,
health lines, mounting and topics). cyclonedds and mcap are imported only when the command runs.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from typing import IO, Any

from polo.cli.main import CommandTree
from polo.errors import PoloError
from polo.protocol.json_lines import json_objects


def register(tree: CommandTree) -> None:
    from polo.ros2.sink import DEFAULT_NAMESPACE, DEFAULT_PARENT

    p = tree.top.add_parser("bag", help="JSON Lines fixes to a ROS 2 MCAP bag (--out), or a bag back to fixes (--read)")
    p.add_argument("fixes", metavar="FIXES.jsonl", nargs="?", default=None,
                   help="JSON Lines of `polo run` / `polo replay --calibration` (- for stdin)")
    p.add_argument("--out", metavar="FILE.mcap", default=None, help="the bag to write")
    p.add_argument("--read", metavar="FILE.mcap", default=None, help="print this bag's fixes as JSON Lines")
    p.add_argument("--json", action="store_true", help="with --read: one JSON object (fixes, health, mount, topics)")
    p.add_argument("--ros2-namespace", metavar="NS", default=DEFAULT_NAMESPACE, help="topic namespace")
    p.add_argument("--mount", metavar="X,Y,Z,YAW_DEG", default=None,
                   help="the array's mounting, written on /tf_static (metres, degrees about z)")
    p.add_argument("--mount-parent", metavar="FRAME", default=DEFAULT_PARENT, help="the frame --mount is given in")
    p.set_defaults(handler=run_bag)


def run_bag(args: argparse.Namespace) -> int:
    if args.read is not None:
        if args.fixes is not None or args.out is not None:
            raise PoloError("give either --read BAG, or FIXES.jsonl --out BAG")
        return print_bag(args.read, args.json)
    if args.fixes is None or args.out is None:
        raise PoloError("give FIXES.jsonl --out FILE.mcap (JSON Lines to a bag) or --read FILE.mcap")
    return _write_bag(args)


def print_bag(path: str, as_json: bool) -> int:
    """A bag's fixes on stdout as JSON Lines (or one JSON object); also `polo replay FILE.mcap`."""
    from polo.cli.common import emit_json
    from polo.fixes import fix_line
    from polo.output import progress
    from polo.ros2 import require

    require("cyclonedds", "mcap", "mcap_ros2")
    from polo.ros2.bag import read_bag

    contents = read_bag(path)
    if as_json:
        emit_json(contents.as_dict())
        return 0
    for record in contents.fixes:
        print(fix_line(record), flush=True)
    for text in contents.health:
        progress(f"health: {text}")
    return 0


def _records(stream: IO[str], name: str) -> Iterator[dict[str, Any]]:
    hint = "give the JSON Lines `polo run` writes"
    for n, record in json_objects(stream, name, hint):
        if record.get("type") != "fix":
            raise PoloError(f"{name}: line {n} is not a fix record (\"type\": \"fix\"); {hint}")
        yield record


def _write_bag(args: argparse.Namespace) -> int:
    from polo.output import check_output_path
    from polo.ros2 import require

    check_output_path(args.out)
    if not args.out.endswith(".mcap"):
        raise PoloError(f"--out {args.out}: give a file name ending in .mcap (ROS 2's MCAP storage)")
    require("cyclonedds", "mcap", "mcap_ros2")
    from polo.ros2.convert import Mount, TopicNames
    from polo.ros2.sink import Ros2Options, Ros2Sink

    TopicNames(args.ros2_namespace)
    options = Ros2Options(bag=args.out, namespace=args.ros2_namespace, parent_frame=args.mount_parent,
                          mount=None if args.mount is None else Mount.parse(args.mount))

    def emit(text: str) -> None:
        print(f"polo: health: {text}", file=sys.stderr, flush=True)

    stream = sys.stdin if args.fixes == "-" else open(args.fixes, encoding="utf-8")  # noqa: SIM115
    sink = Ros2Sink(options, emit)
    try:
        with stream:
            for record in _records(stream, "stdin" if args.fixes == "-" else args.fixes):
                sink.fix(record)
    except BaseException:
        if sink.bag is not None:
            sink.bag.discard()
        raise
    sink.close()
    return 0

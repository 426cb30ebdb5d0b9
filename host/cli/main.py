"""Entry point of the ``polo`` command.

Every module of this package that defines ``register(tree: CommandTree)`` contributes commands, so each
command lives beside the code it drives and this file never lists them.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Callable
from dataclasses import dataclass

from polo import __version__
from polo.errors import PoloError

Handler = Callable[[argparse.Namespace], int | None]


@dataclass(frozen=True)
class CommandTree:
    """Where commands attach: the top level, and the ``eval`` and ``bench`` groups."""

    top: argparse._SubParsersAction
    eval: argparse._SubParsersAction
    bench: argparse._SubParsersAction


def add_array_option(parser: argparse.ArgumentParser) -> None:
    """The ``--array FILE`` option of every command that uses an array."""
    parser.add_argument(
        "--array",
        metavar="FILE",
        default=None,
        help="array definition (TOML file, or a shipped name: default, strong-coupling)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="polo", description="POLO portable RFID locator")
    parser.add_argument("--version", action="version", version=f"polo {__version__}")
    top = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    eval_parser = top.add_parser("eval", help="accuracy against the emulator's ground truth (--json)")
    bench_parser = top.add_parser("bench", help="speed benchmarks (--json)")
    tree = CommandTree(
        top=top,
        eval=eval_parser.add_subparsers(dest="what", metavar="WHAT", required=True),
        bench=bench_parser.add_subparsers(dest="what", metavar="WHAT", required=True),
    )
    import polo.cli as package

    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        if info.name == "main":
            continue
        module = importlib.import_module(f"polo.cli.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(tree)
    return parser


def _interrupted(exc: BaseException) -> bool:
    """Whether ``exc`` was caused, directly or down its chain, by a KeyboardInterrupt."""
    seen: set[int] = set()
    cause: BaseException | None = exc
    while cause is not None and id(cause) not in seen:
        if isinstance(cause, KeyboardInterrupt):
            return True
        seen.add(id(cause))
        cause = cause.__cause__ or cause.__context__
    return False

def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        code = args.handler(args)
    except PoloError as exc:
        print(f"polo: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("polo: interrupted", file=sys.stderr)
        return 130
    except SystemError as exc:
        # Ctrl-C that lands inside a compiled (numba) call surfaces as a SystemError caused by the interrupt.
        if not _interrupted(exc):
            raise
        print("polo: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of our stdout went away (`polo decode ... | head`): not an error of ours.
        sys.stderr.close()
        return 0
    except OSError as exc:
        # A path the user gave cannot be read or written (a folder, a missing parent, no permission).
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"polo: error: {where}{exc.strerror or exc}; check the path and try again", file=sys.stderr)
        return 2
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())

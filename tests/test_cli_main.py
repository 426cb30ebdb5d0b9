"""The CLI's top level: how an interrupt that surfaces through a compiled kernel ends a command."""

from __future__ import annotations

import argparse
from collections.abc import Callable

import pytest

from polo.cli import main as cli


def _interrupt_inside_numba(_args: argparse.Namespace) -> int:
    try:
        raise KeyboardInterrupt
    except KeyboardInterrupt as exc:
        raise SystemError("<numba dispatcher> returned a result with an exception set") from exc


def _other_system_error(_args: argparse.Namespace) -> int:
    raise SystemError("a genuine interpreter fault")


def _run_with(handler: Callable[[argparse.Namespace], int], monkeypatch: pytest.MonkeyPatch) -> int:
    parser = argparse.ArgumentParser()
    parser.set_defaults(handler=handler)
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    return cli.main([])


def test_ctrl_c_inside_a_compiled_call_is_an_interrupt(monkeypatch: pytest.MonkeyPatch,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    assert _run_with(_interrupt_inside_numba, monkeypatch) == 130
    assert capsys.readouterr().err.strip() == "polo: interrupted"


def test_a_system_error_of_another_cause_is_not_swallowed(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(SystemError, match="genuine"):
        _run_with(_other_system_error, monkeypatch)

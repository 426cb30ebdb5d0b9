"""Progress of long work: counts and time left on a terminal, one line per step for an operator, quiet in a pipe."""

import io
import re

from polo.progress import TaskProgress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_lines_mode_counts_from_the_resumed_position_with_the_time_left() -> None:
    out = io.StringIO()
    with TaskProgress("far arc", 5, done=2, stream=out, mode="lines") as bar:
        bar.advance()
        bar.advance("(accepted after 2 attempts)", description="near grid")
    lines = out.getvalue().splitlines()
    assert re.fullmatch(r"polo: far arc 3/5, \d+ min \d\d s left", lines[0])
    assert re.fullmatch(r"polo: near grid 4/5, \d+ min \d\d s left \(accepted after 2 attempts\)", lines[1])


def test_a_pipe_gets_only_the_messages() -> None:
    out = io.StringIO()
    with TaskProgress("calibration", 3, stream=out) as bar:
        bar.advance()
        bar.message("placement 2: too few packets; measuring again")
        bar.advance()
    assert out.getvalue() == "polo: placement 2: too few packets; measuring again\n"


def test_a_terminal_gets_the_bar_with_its_count() -> None:
    out = _Terminal()
    with TaskProgress("calibration", 4, stream=out) as bar:
        for _ in range(4):
            bar.advance()
    assert "4/4" in out.getvalue()

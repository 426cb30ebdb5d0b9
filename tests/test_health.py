"""Health lines from the receiver's own fault lines: each kind written once, when it first appears."""

from polo.health import HealthMonitor
from polo.sdr.receiver import BlockReport, ReceiverStatus


def test_a_receiver_problem_is_a_health_line_once_when_it_appears() -> None:
    lines: list[str] = []
    monitor = HealthMonitor(lines.append)
    status = ReceiverStatus()
    fs = 4e6

    def block(k: int) -> None:
        monitor.block(BlockReport(k * 400_000, (k + 1) * 400_000, 0.0, None, ()), status, fs)

    block(0)
    assert lines == []
    status.problem("the reader's carrier left the captured band (channel 927.25 MHz): centre the radio on the band")
    block(1)
    status.problem("the reader's carrier left the captured band (channel 927.25 MHz): centre the radio on the band")
    block(2)
    status.problem("a second reader's carrier is in the band")
    block(3)
    assert lines == ["the reader's carrier left the captured band (channel 927.25 MHz): centre the radio on the band",
                     "a second reader's carrier is in the band"]
    assert monitor.problems_emitted == 2

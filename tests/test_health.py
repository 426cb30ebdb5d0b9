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


def test_no_switching_is_a_line_when_it_lasts_not_for_one_block() -> None:
    lines: list[str] = []
    monitor = HealthMonitor(lines.append)
    status = ReceiverStatus()
    fs, block_n = 4e6, 48_000  # 12 ms blocks

    def block(k: int, switching: bool) -> None:
        status.blocks += 1
        status.no_switching_blocks += 0 if switching else 1
        monitor.block(BlockReport(k * block_n, (k + 1) * block_n, 0.0, None, ()), status, fs)

    for k, switching in enumerate([True, False, True, False, True]):
        block(k, switching)
    assert not any("switching" in line for line in lines)
    for k in range(5, 15):  # 120 ms without switching
        block(k, False)
    assert sum("no slot switching" in line for line in lines) == 1
    block(15, True)
    assert lines[-1] == "ok: switching recovered"

"""The one interface every IQ source implements: the USRP, a SigMF recording, the emulator."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Chunk:
    """Consecutive complex64 samples from a source.

    ``start_sample`` is the index of ``samples[0]`` on the source's own sample clock (it jumps forward
    when samples were dropped); ``overflow_before`` says samples were lost just before this chunk, so
    anything spanning the gap is invalid; ``timeout`` says the source delivered fewer samples than asked
    because none arrived in time; ``end_of_stream`` says no more samples will come (end of a recording).
    """

    samples: np.ndarray
    start_sample: int
    overflow_before: bool = False
    timeout: bool = False
    end_of_stream: bool = False
    dropped: int = field(default=0)

    @property
    def end_sample(self) -> int:
        return self.start_sample + int(self.samples.size)


@runtime_checkable
class SampleSource(Protocol):
    """A stream of complex baseband samples around ``center_freq_hz``."""

    @property
    def sample_rate_hz(self) -> float: ...

    @property
    def center_freq_hz(self) -> float: ...

    @property
    def metadata(self) -> dict[str, Any]: ...

    def read(self, n: int) -> Chunk:
        """Up to ``n`` samples; fewer only on a timeout or at the end of the stream."""
        ...

"""A source read on its own thread into a bounded queue, so a radio's receive loop never waits for processing.

UHD's host buffers hold a fraction of a second; a receive loop that waits for signal processing overflows
them, and the radio drops samples wherever it must. Here the radio thread only reads and enqueues. When the
processing falls behind by more than the queue holds, whole chunks are dropped at the queue, counted, and the
next chunk delivered is flagged ``overflow_before`` (its ``start_sample`` jumps by the gap), so the receiver
re-aligns as after a radio overflow: never a silent stall, never unbounded memory.
"""

from __future__ import annotations

import bisect
import collections
import queue
import threading
import time
from dataclasses import replace
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np

from polo.sdr.sources.base import Chunk, SampleSource


class ThreadedSource:
    """``source`` read on a thread in chunks of ``read_samples`` (default ``READ_S`` of samples: a chunk's first
    sample waits for the rest of it, which adds to a fix's latency, and every chunk costs a hand-over between
    the threads, which adds CPU); at most ``queue_s`` seconds are queued.

    ``lossless``: block the radio thread instead of dropping when the queue is full (a source with no real-time
    pace, such as the emulator delivering as fast as it is processed). The wall time each chunk arrived is kept
    for the last ``ARRIVALS`` chunks (:meth:`arrival_s`: latency
    from a sample's arrival to a fix). Errors raised by the source's ``read`` reach the consumer's
    :meth:`read`. Use as a context manager, or call :meth:`start` and :meth:`close`.
    """

    ARRIVALS = 4096
    READ_S = 4e-3

    def __init__(self, source: SampleSource, *, read_samples: int | None = None, queue_s: float = 1.0,
                 poll_s: float = 0.5, lossless: bool = False) -> None:
        self.source = source
        self.read_samples = (max(1024, int(self.READ_S * source.sample_rate_hz)) if read_samples is None
                             else int(read_samples))
        # Bounded in samples, whatever the sizes of the chunks the source delivers.
        self._max_samples = max(2 * self.read_samples, int(queue_s * source.sample_rate_hz))
        self._queued = 0
        self._count_lock = threading.Lock()
        self._queue: queue.Queue[Chunk | BaseException | None] = queue.Queue()
        self._stop = threading.Event()
        self._poll_s = poll_s
        self._lossless = lossless
        self._thread = threading.Thread(target=self._loop, name="polo-radio", daemon=True)
        self._dropping = False
        self._ended = False
        self._started = False
        self.counters = {"queue_drops": 0, "queue_dropped_samples": 0}
        # UTC of the stream's first sample: the first chunk's arrival less its own length.
        self.first_sample_utc: datetime | None = None
        self._arrivals: collections.deque[tuple[int, float]] = collections.deque(maxlen=self.ARRIVALS)

    @property
    def sample_rate_hz(self) -> float:
        return self.source.sample_rate_hz

    @property
    def center_freq_hz(self) -> float:
        return self.source.center_freq_hz

    @property
    def metadata(self) -> dict[str, Any]:
        return {**self.source.metadata, "queue": dict(self.counters)}

    def start(self) -> ThreadedSource:
        if not self._started and not self._stop.is_set():
            self._started = True
            self._thread.start()
        return self

    def __enter__(self) -> ThreadedSource:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the radio thread (it finishes its current read) and drop what is queued."""
        self._stop.set()
        self._drain()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        self._drain()

    def _drain(self) -> None:
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                with self._count_lock:
                    self._queued = 0
                return

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                chunk = self.source.read(self.read_samples)
                if chunk.samples.size:
                    self._arrivals.append((chunk.end_sample, time.perf_counter()))
                    if self.first_sample_utc is None:
                        self.first_sample_utc = datetime.now(UTC) - timedelta(
                            seconds=chunk.samples.size / self.source.sample_rate_hz)
                if chunk.samples.size == 0 and not chunk.end_of_stream:
                    self._put(chunk)  # a timeout: the consumer counts it
                    continue
                self._put(chunk)
                if chunk.end_of_stream:
                    return
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer, who raises it
            self._put_blocking(exc)
            return
        self._put_blocking(None)

    def _put(self, chunk: Chunk) -> None:
        n = int(chunk.samples.size)
        while self._lossless and not self._stop.is_set() and self._queued + n > self._max_samples:
            time.sleep(0.002)
        if self._dropping and n:
            chunk = replace(chunk, overflow_before=True)
        with self._count_lock:
            if self._queued + n > self._max_samples and not chunk.end_of_stream:
                self.counters["queue_drops"] += 1
                self.counters["queue_dropped_samples"] += n
                self._dropping = True
                return
            self._queued += n
        self._queue.put(chunk)
        if n:
            self._dropping = False

    def _put_blocking(self, item: Chunk | BaseException | None) -> None:
        self._queue.put(item)

    def read(self, n: int) -> Chunk:
        """The next chunk the radio delivered (its own size, not ``n``); a timeout chunk if none came within
        ``poll_s``; an end-of-stream chunk after the source ended or the thread stopped."""
        if self._ended:
            return Chunk(np.zeros(0, np.complex64), 0, end_of_stream=True)
        self.start()
        try:
            item = self._queue.get(timeout=self._poll_s)
        except queue.Empty:
            return Chunk(np.zeros(0, np.complex64), 0, timeout=True)
        if isinstance(item, Chunk):
            with self._count_lock:
                self._queued -= int(item.samples.size)
        if isinstance(item, BaseException):
            self._ended = True
            raise item
        if item is None:
            self._ended = True
            return Chunk(np.zeros(0, np.complex64), 0, end_of_stream=True)
        if item.end_of_stream:
            self._ended = True
        return item

    def arrival_s(self, sample: int) -> float | None:
        """``time.perf_counter()`` when the chunk holding sample index ``sample`` arrived from the source (None
        when it is older than the kept history)."""
        arrivals = list(self._arrivals)
        k = bisect.bisect_right([end for end, _ in arrivals], sample)
        return arrivals[k][1] if k < len(arrivals) else None

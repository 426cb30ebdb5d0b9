"""The radio thread's bounded queue: a slow consumer makes it drop whole chunks, counted and flagged, never
stall; a source with no real-time pace is waited for instead (nothing dropped)."""

from __future__ import annotations

import time

import numpy as np

from polo.sdr.emulator.radio import EmulatedSource
from polo.sdr.sources.threaded import ThreadedSource

FS = 1e6


def _drain(src: ThreadedSource, pause_s: float) -> list:
    chunks = []
    while True:
        chunk = src.read(1000)
        if chunk.end_of_stream and chunk.samples.size == 0:
            return chunks
        if chunk.samples.size:
            chunks.append(chunk)
            time.sleep(pause_s)


def test_a_slow_consumer_loses_whole_chunks_counted_and_flagged() -> None:
    x = np.arange(200_000).astype(np.complex64)
    with ThreadedSource(EmulatedSource(x, sample_rate_hz=FS, center_freq_hz=0.0, chunk_samples=1000),
                        read_samples=1000, queue_s=0.005) as src:
        time.sleep(0.3)  # the radio runs on while nothing is read
        chunks = _drain(src, 0.0)
        counters = dict(src.counters)
    delivered = sum(c.samples.size for c in chunks)
    assert counters["queue_drops"] > 0 and delivered + counters["queue_dropped_samples"] == x.size
    for prev, chunk in zip(chunks, chunks[1:], strict=False):
        gap = chunk.start_sample - prev.end_sample
        assert gap >= 0 and (gap > 0) == chunk.overflow_before
        assert np.array_equal(chunk.samples.real, np.arange(chunk.start_sample, chunk.end_sample))


def test_a_lossless_queue_waits_for_the_consumer() -> None:
    x = np.arange(50_000).astype(np.complex64)
    with ThreadedSource(EmulatedSource(x, sample_rate_hz=FS, center_freq_hz=0.0, chunk_samples=1000),
                        read_samples=1000, queue_s=0.003, lossless=True) as src:
        chunks = _drain(src, 0.001)
        assert src.counters["queue_drops"] == 0
    assert np.array_equal(np.concatenate([c.samples for c in chunks]).real, np.arange(x.size))
    assert not any(c.overflow_before for c in chunks)

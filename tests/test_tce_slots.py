"""Slot alignment from the carrier steps, per-slot LS and the TCE average (POLO eq. 6-8) on synthetic data."""

import numpy as np
import pytest

from polo.sdr.emulator.signal import frame_timeline
from polo.sdr.slots import NoSwitchingError, SlotPlan, align_slots
from polo.sdr.tce import SlotFits, TceAccumulator, fit_slots

FS = 2e6
N = 11


def _levels(rng: np.random.Generator) -> np.ndarray:
    """Carrier per state: t_0, single-element steps, and the all-open marker as their sum (superposition)."""
    steps = 0.03 * (rng.standard_normal(N) + 1j * rng.standard_normal(N))
    base = 1.0 + 0.2j
    return np.concatenate([[base], base + steps, [base + steps.sum() * 1.1]])


def _stream(rng, n, *, ppm=2500.0, offset_s=-0.21e-3, marker=True, tag=None, noise=1e-3):
    tl = frame_timeline(N, n / FS, marker=marker, clock_ppm=ppm, start_offset_s=offset_s)
    t = np.arange(n) / FS
    row = np.clip(tl.states_at(t), 0, None)
    state = np.where(tl.slot_index[row] < 0, 0, tl.slot_index[row])
    levels = _levels(rng)
    x = levels[state]
    if tag is not None:
        x = x + tag[0][state] * tag[1]
    x = x * np.exp(1j * 2 * np.pi * 0.3 * t)  # a slow residual phase the alignment must not mind
    x = x + noise * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    return x.astype(np.complex64), tl, state


def test_slot_period_boundaries_and_states_recovered() -> None:
    rng = np.random.default_rng(4)
    x, tl, state = _stream(rng, 200_000)
    al = align_slots(x, SlotPlan(), FS, np.zeros(x.size, bool))
    true_period = 50e-6 * (1 + 2500e-6) * FS
    assert al.period_samples == pytest.approx(true_period, rel=2e-5)
    assert al.flags == ()
    # Every valid slot's label equals the board's slot index at its middle (the receiver never read it).
    mid = (al.starts[:-1] + al.starts[1:]) // 2
    ok = al.valid & (mid < x.size)
    assert np.array_equal(al.state[ok], state[mid[ok]])
    true_edges = tl.change_times_s[tl.change_times_s > 0] * FS
    nearest = np.min(np.abs(al.starts[:, None] - true_edges[None, :]), axis=1)
    assert np.max(nearest[1:-1]) <= 1.0


def test_without_marker_the_alignment_is_flagged() -> None:
    rng = np.random.default_rng(5)
    x, _, _ = _stream(rng, 200_000, marker=False)
    al = align_slots(x, SlotPlan(marker=False), FS, np.zeros(x.size, bool))
    assert "frame-unmarked" in al.flags


@pytest.mark.parametrize("marker", [True, False])
def test_frame_marker_detected_from_the_stream(marker: bool) -> None:
    rng = np.random.default_rng(8)
    x, _, state = _stream(rng, 200_000, marker=marker)
    al = align_slots(x, SlotPlan(marker=None), FS, np.zeros(x.size, bool))
    assert ("frame-unmarked" in al.flags) == (not marker)
    if marker:
        mid = (al.starts[:-1] + al.starts[1:]) // 2
        ok = al.valid & (mid < x.size)
        assert np.array_equal(al.state[ok], state[mid[ok]])


def test_no_switching_is_reported() -> None:
    rng = np.random.default_rng(6)
    x = (1.0 + 1e-3 * (rng.standard_normal(200_000) + 1j * rng.standard_normal(200_000))).astype(np.complex64)
    with pytest.raises(NoSwitchingError, match="switching"):
        align_slots(x, SlotPlan(), FS, np.zeros(x.size, bool))


def test_ls_per_slot_and_state_average_give_eq7() -> None:
    rng = np.random.default_rng(7)
    n = 200_000
    h_state = 0.01 * np.exp(1j * rng.uniform(0, 2 * np.pi)) * (1 + 0.3 * (rng.standard_normal(N + 2)
                                                                          + 1j * rng.standard_normal(N + 2)))
    w = np.sign(np.sin(2 * np.pi * 125e3 * np.arange(n) / FS + 0.1))
    x, _, _ = _stream(rng, n, tag=(h_state, w), noise=2e-3)
    al = align_slots(x, SlotPlan(), FS, np.zeros(x.size, bool))
    acc = TceAccumulator(N, "TAG")
    for start in range(0, n - 8000, 9000):
        acc.add(fit_slots(x, w[start : start + 8000], start, al, sample_rate_hz=FS))
    snap = acc.snapshot()
    # The slow residual phase is common to the carrier and the tag: it is removed per slot, so the estimate
    # equals eq. 7 up to the carrier's (fixed) reference phase.
    want = h_state[1 : N + 1] - h_state[0]
    ratio = snap.h / want
    assert np.allclose(ratio / ratio.mean(), 1.0, atol=0.1)
    assert np.angle(ratio.mean()) == pytest.approx(-np.angle(1.0 + 0.2j), abs=0.03)
    assert snap.valid and snap.packets == acc.packets
    err = np.abs(snap.h / ratio.mean() - want)
    assert np.all(err < 5 * snap.noise_std / abs(ratio.mean()))


def test_missing_states_make_an_invalid_snapshot_not_nans() -> None:
    acc = TceAccumulator(N, "TAG")
    snap = acc.snapshot()
    assert not snap.valid and "invalid" in snap.flags
    assert not np.any(np.isnan(snap.h))


def test_a_snapshot_names_the_elements_no_packet_tied_to_t0() -> None:
    """Packets that only ever cover t_0 and elements 1-3 (replies locked to the same slots): the snapshot says
    which elements it lacks, and is invalid as a whole, every element zero with infinite noise."""
    rng = np.random.default_rng(4)
    acc = TceAccumulator(N, "TAG")
    for _ in range(20):
        state = np.array([0, 1, 2, 3])
        b = 1.0 + 0.1 * state + 1e-3 * (rng.standard_normal(4) + 1j * rng.standard_normal(4))
        acc.add(SlotFits(state=state, b=b, var=np.full(4, 1e-6), time_s=0.0))
    snap = acc.snapshot()
    assert not snap.valid and not acc.complete
    assert f"missing-states:{','.join(map(str, range(4, N + 1)))}" in snap.flags
    assert np.all(snap.h == 0) and np.all(np.isinf(snap.noise_std))
    # The same packets with the rest of the frame: every element tied, the snapshot valid.
    acc.add(SlotFits(state=np.arange(N + 1), b=np.ones(N + 1, dtype=complex), var=np.full(N + 1, 1e-6), time_s=0.0))
    assert acc.snapshot().valid and acc.complete

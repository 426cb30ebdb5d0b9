"""Slot alignment from the stream itself: the switching steps the unmodulated carrier level.

Every slot boundary is a step of the carrier level (opening one element changes the reader's CW reflected by
the array), so the edge energy ``|mean(right window) - mean(left window)|^2`` is a pulse train at the slot rate.
Its zoom spectrum gives the slot period (the MCU clock's ppm error) and phase; the edge positions, fitted by
weighted least squares against the slot number, refine both. In the next block of a stream only that fit runs,
on the edges near the grid carried over (:func:`track_slot_grid`). The per-slot settled carrier levels, folded
over the frame, label the slots: with a frame marker (a state the frame repeats, e.g. a double t_0 slot) the
cyclic shift is the one under which the repeated slots agree; without one the base state t_0 is taken as the
level closest to all others, which is a guess: the alignment is flagged "frame-unmarked".
With the firmware's frame marker (every element open) the shift is the one under which the marker's step
from t_0 equals the sum of the single-element steps (superposition of one-element load changes, exact to
first order in the coupling; measured on the default array: mismatch 0.13-0.22 of the step for the right
shift against more than 3.7 for every wrong one).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np
from scipy import signal

from polo.errors import PoloError
from polo.sdr.gen2.chips import block_any, block_mean


class NoSwitchingError(PoloError):
    """The capture shows no slot switching."""


@dataclass(frozen=True)
class SlotPlan:
    """What the receiver knows of the board's configuration (the switch configuration the host set).

    The firmware's frame: slot 0 = t_0 (all shorted), then element ``order[k]`` open alone, then, with
    ``marker``, one slot with every element open (state ``elements + 1``); ``marker=None``: find out from the
    stream (the frame length whose folded levels scatter least). ``order`` empty means 1..N.
    ``clock_tolerance``: relative slot-clock error searched. ``guard_us``: switching transient dropped at the
    start of every slot (receiver side; the firmware's own guard option is not used by this receiver): the
    switch settles within about 1 us and the channel filter's half length adds 4 us, as measure.py's 5 us.
    """

    elements: int = 11
    slot_us: float = 50.0
    order: tuple[int, ...] = ()
    marker: bool | None = True
    clock_tolerance: float = 0.03
    guard_us: float = 5.0

    @property
    def marker_state(self) -> int:
        return self.elements + 1

    @property
    def frame(self) -> tuple[int, ...]:
        order = self.order or tuple(range(1, self.elements + 1))
        return (0, *order) + ((self.marker_state,) if self.marker else ())


@dataclass(frozen=True)
class SlotAlignment:
    """Slots found in one contiguous block of samples.

    Slot k starts at sample ``starts[k]`` (integer, rounded) and ends at ``starts[k + 1]``; ``state[k]`` is
    its TCE state, ``valid[k]`` is False for slots that leave the block or that the reader's commands cover
    for more than three quarters.
    ``levels[k]`` is the settled carrier level (``guard_samples`` after the start and ``tail_samples`` before
    the end excluded: the channel filter smears each step over its length on both sides),
    ``carrier_phase[k]`` the unit phasor of the carrier's deviation from that state's mean level: the common
    phase (residual CFO, phase noise) of everything received in that slot.
    """

    period_samples: float
    first_start: float
    starts: np.ndarray
    state: np.ndarray
    valid: np.ndarray
    levels: np.ndarray
    carrier_phase: np.ndarray
    state_levels: np.ndarray
    guard_samples: int
    tail_samples: int = 0
    flags: tuple[str, ...] = field(default=())

    @property
    def n_slots(self) -> int:
        return int(self.state.size)

    def slot_of(self, samples: np.ndarray) -> np.ndarray:
        """Slot index of each sample index (-1 before the first slot)."""
        return np.searchsorted(self.starts, samples, side="right") - 1


def carrier_model(al: SlotAlignment, y: np.ndarray, span: int, phases: int = 16) -> np.ndarray:
    """The carrier's per-slot levels with their measured switching transients (complex, like ``y``).

    The transient of every step (switch settling, the channel filter's smear on both sides) has one shape
    scaled by the step, so it is learnt from the block itself: the least-squares mean of
    (y - piecewise levels) / step over all clean boundaries, per sample offset within ``span`` of the edge
    and per 1/16-sample phase of the fractional boundary. Subtracting the model leaves the tag's signal.
    """
    n = y.size
    lengths = np.diff(al.starts)
    a = int(al.starts[0])
    b = min(a + int(lengths.sum()), n)
    model = np.empty(n, dtype=np.complex64)
    model[a:b] = np.repeat(al.levels.astype(np.complex64), lengths)[: b - a]
    model[:a] = al.levels[0]
    model[b:] = al.levels[-1]
    if al.levels.size < 3:
        return model
    delta = np.diff(al.levels).astype(np.complex64)
    exact = al.first_start + np.arange(1, al.levels.size) * al.period_samples
    hard = al.starts[1:-1]
    inside = np.flatnonzero((hard >= span) & (hard + span < n))
    delta, hard = delta[inside], hard[inside]
    frac = np.clip(((exact[inside] - hard + 0.5) * phases).astype(np.int64), 0, phases - 1)
    rows = hard[:, None] + np.arange(-span, span + 1)[None, :]
    # The LS mean of (y - m) / step with weights |step|^2 is sum conj(step) (y - m) / sum |step|^2 (no
    # division per sample); boundaries between two valid slots only.
    both = (al.valid[:-1] & al.valid[1:])[inside]
    weight = np.where(both, np.conj(delta), 0).astype(np.complex64)
    weighted = (y[rows] - model[rows]) * weight[:, None]
    # Sums per (phase, offset) cell: a one-hot (phase x boundary) matrix times the boundaries' windows.
    onehot = np.zeros((phases, frac.size), dtype=np.float32)
    onehot[frac, np.arange(frac.size)] = 1.0
    sums = (onehot @ weighted.view(np.float32)).view(np.complex64)
    total = onehot @ (np.abs(delta) ** 2 * both).astype(np.float32)
    shape = sums / np.where(total > 0, total, 1)[:, None]
    corr = delta[:, None] * shape[frac]
    if np.all(np.diff(hard) > 2 * span):
        # Boundaries further apart than the transient's window (always, for slots of many samples): no
        # index repeats, so a plain indexed add does what np.add.at does, many times faster.
        model[rows] += corr
    else:
        np.add.at(model, rows.ravel(), corr.ravel())
    return model


def _window_means(x: np.ndarray, width: int) -> np.ndarray:
    """Mean of x[n : n + width] for every n with a full window (length x.size - width + 1)."""
    c = np.concatenate([[0], np.cumsum(x, dtype=np.complex128)])
    return (c[width:] - c[:-width]) / width


def edge_energy(x: np.ndarray, width: int) -> np.ndarray:
    """|mean(x[n:n+w]) - mean(x[n-w:n])|^2 at every n (zero where a window leaves the block)."""
    m = _window_means(x, width)
    e = np.zeros(x.size)
    e[width : x.size - width + 1] = np.abs(m[width:] - m[: m.size - width]) ** 2
    return e


def reader_activity(x: np.ndarray, max_gap: int, margin: int = 8) -> np.ndarray:
    """True over the reader's commands: from the first to the last PIE low pulse of each command.

    Low pulses closer than ``max_gap`` samples (the longest PIE symbol, TRcal) belong to one command; the
    mask stops ``margin`` samples after a command's last rising edge, so the tag's reply (T1 later) is kept.
    """
    power = x.real**2 + x.imag**2
    # PIE depth is 80-100 %: a low pulse is below half the median amplitude (the median from a subsample:
    # the carrier is on most of the time).
    low = np.flatnonzero(power < 0.25 * float(np.median(power[::7])))
    if low.size == 0:
        return np.zeros(x.size, dtype=bool)
    breaks = np.flatnonzero(np.diff(low) > max_gap)
    first = np.clip(low[np.concatenate([[0], breaks + 1])] - margin, 0, x.size)
    last = np.clip(low[np.concatenate([breaks, [low.size - 1]])] + margin + 1, 0, x.size)
    # Commands whose margins touch are one; then the mask is runs of False, True, False, ...
    apart = first[1:] > last[:-1]
    first, last = first[np.concatenate([[True], apart])], last[np.concatenate([apart, [True]])]
    runs = np.diff(np.concatenate([[0], np.column_stack([first, last]).ravel(), [x.size]]))
    return np.repeat(np.arange(runs.size) % 2 == 1, runs)


def _segment_sums(v: np.ndarray, a: np.ndarray, b: np.ndarray, dtype: type) -> np.ndarray:
    """Sums of v[a[k] : b[k]] (0 where empty) over ordered segments inside [0, v.size] (b[k] <= a[k + 1])."""
    idx = np.stack([a, b], axis=1).ravel()
    # reduceat sums from each index to the next and from the last to the end of v, so an index at v.size
    # is left out (its segment then runs to the end); empty segments get v[a] and are zeroed.
    keep = idx < v.size
    sums: np.ndarray = np.zeros(idx.size, dtype=dtype)
    if keep.any():
        sums[keep] = np.add.reduceat(v, idx[keep], dtype=dtype)
    out = sums[0::2]
    out[b <= a] = 0
    return out


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    c = np.concatenate([[0], np.cumsum(mask, dtype=np.int64)])
    idx = np.arange(mask.size)
    return (c[np.clip(idx + radius + 1, 0, mask.size)] - c[np.clip(idx - radius, 0, mask.size)]) > 0


def align_slots(x: np.ndarray, plan: SlotPlan, sample_rate_hz: float, busy: np.ndarray,
                tail_samples: int = 0, grid: tuple[float, float] | None = None,
                track: tuple[float, float] | None = None) -> SlotAlignment:
    """Find slot boundaries and states in a block of front-end output ``x`` (carrier at 0 Hz).

    ``busy`` marks samples to ignore (reader commands). ``grid`` = (period, first start) skips the timing
    search (re-levelling after a correction of ``x``); ``track`` = (period, first start) predicted from the
    previous block only refines it on the edges near the predicted boundaries (:func:`track_slot_grid`).
    Raises :class:`NoSwitchingError` when the block holds no slot structure.
    """
    nominal = plan.slot_us * 1e-6 * sample_rate_hz
    frame = plan.frame
    n_frame = len(frame)
    if x.size < 4 * n_frame * nominal:
        raise NoSwitchingError(f"block of {x.size} samples is shorter than 4 TCE frames: capture longer")
    if grid is not None:
        period, first = grid
    elif track is not None:
        period, first = track_slot_grid(x, busy, nominal, track)
    else:
        period, first = _slot_grid(x, busy, nominal, plan.clock_tolerance)
    guard = int(np.ceil(plan.guard_us * 1e-6 * sample_rate_hz))
    k0 = int(np.ceil(-first / period))
    n_slots = int(np.floor((x.size - first) / period)) - k0
    k = k0 + np.arange(n_slots + 1)
    starts = np.round(first + k * period).astype(np.int64)
    # Levels from the settled samples the reader's commands leave free; the frame statistics use only
    # slots with no command at all.
    free = ~busy
    a = np.clip(starts[:-1] + guard, 0, x.size)
    b = np.clip(starts[1:] - tail_samples, 0, x.size)
    n_free = _segment_sums(free.view(np.int8), a, b, np.int32)
    # x times the 0/1 mask (faster than np.where; the front end's samples are finite), summed in single
    # precision: a slot's hundred samples lose nothing there, and reduceat does not convert on the fly.
    levels = _segment_sums(x * free.astype(np.float32), a, b, np.complex64) / np.maximum(n_free, 1)
    inside = (starts[:-1] >= 0) & (starts[1:] <= x.size) & (b - a > guard)
    clean = inside & (n_free == b - a)
    valid = inside & (n_free >= 0.25 * (b - a))
    if plan.marker is None:
        plan = replace(plan, marker=_has_marker(levels, clean, k[:-1], plan.elements))
        frame = plan.frame
        n_frame = len(frame)
    position = np.mod(k[:-1], n_frame)
    common = _frame_average(levels, clean, n_frame)
    folded, noise = _fold(levels * np.conj(common), clean, position, n_frame)
    shift, flags = _frame_shift(folded, frame, plan)
    _check_switching(folded, noise)
    state = np.asarray(frame)[np.mod(position + shift, n_frame)]
    n_states = plan.elements + 2
    state_levels = np.zeros(n_states, dtype=np.complex128)
    for s in range(n_states):
        sel = np.asarray(frame)[np.mod(np.arange(n_frame) + shift, n_frame)] == s
        state_levels[s] = folded[sel].mean() if np.any(sel) else np.nan
    if not np.all(np.isfinite(state_levels[: plan.elements + 1])):
        raise NoSwitchingError(f"the frame {frame} does not visit every TCE state 0..{plan.elements}")
    # Slots the reader's commands mostly cover: the state's level times the carrier's common factor, the
    # state-free ratio level / state level averaged over the clean slots of the surrounding frame.
    ratio = levels / state_levels[state]
    w = clean.astype(float)
    cr = np.concatenate([[0], np.cumsum(ratio * w)])
    cw = np.concatenate([[0], np.cumsum(w)])
    lo = np.clip(np.arange(levels.size) - n_frame // 2, 0, max(levels.size - n_frame, 0))
    hi = np.minimum(lo + n_frame, levels.size)
    local = (cr[hi] - cr[lo]) / np.maximum(cw[hi] - cw[lo], 1)
    mostly_free = inside & (n_free >= 0.5 * (b - a))
    levels = np.where(mostly_free, levels, state_levels[state] * local)
    ratio = levels / state_levels[state]
    phase = np.where(valid, ratio / np.maximum(np.abs(ratio), 1e-30), 1.0)
    return SlotAlignment(
        period_samples=period,
        first_start=first + k0 * period,
        starts=starts,
        state=state,
        valid=valid,
        levels=levels,
        carrier_phase=phase.astype(np.complex64),
        state_levels=state_levels,
        guard_samples=guard,
        tail_samples=int(tail_samples),
        flags=flags,
    )


def _edge_decimation(nominal: float) -> int:
    # Edges are found on block means of 4 samples when a slot spans at least 64 samples (a quarter of the
    # work; the centroid fit keeps sub-sample precision).
    return 4 if nominal >= 64 else 1


def _slot_grid(x: np.ndarray, busy: np.ndarray, nominal: float, tolerance: float) -> tuple[float, float]:
    """(period, first boundary) in samples of ``x``, searched over the clock ``tolerance``."""
    dec = _edge_decimation(nominal)
    xd = block_mean(x, dec)
    bd = block_any(busy, dec)
    width = max(4, int(nominal / dec // 8))
    e = edge_energy(xd, width)
    e[_dilate(bd, width + 2)] = 0.0
    period, first = _periodicity(e, nominal / dec, tolerance)
    offsets = np.arange(-width, width + 1)
    period, first, _ = _refine_edges(lambda centre, mid: (e[centre[:, None] + offsets], e[mid]), e.size,
                                     period, first, width)
    # Block d covers samples d*dec .. d*dec + dec - 1: a boundary between blocks d-1 and d is at d*dec - 0.5.
    return period * dec, first * dec - 0.5 * (dec > 1)


def track_slot_grid(x: np.ndarray, busy: np.ndarray, nominal: float,
                    predicted: tuple[float, float]) -> tuple[float, float]:
    """(period, first boundary) refined from a prediction (the previous block's grid carried over: the
    board's clock is steady). The edge energy is computed only in short windows around a subset of the
    predicted boundaries and midpoints, a window that touches the reader's commands left out, instead of
    over the whole block for the periodicity search. Raises :class:`NoSwitchingError` when the edges are not
    where predicted."""
    period, first, contrast = _track(x, busy, nominal, predicted)
    # A steady clock stays within a small fraction of a sample of its prediction, with the windows on the
    # edges (the search's peak stands 6 times over the spectrum's median; edges 4 times over the midpoints
    # here); otherwise (the board restarted, its clock changed) the slots are searched for again.
    if contrast < 4.0 or _moved(period, first, predicted):
        raise NoSwitchingError("the slots moved from the previous block's grid: searching again")
    return period, first


def grid_moved(x: np.ndarray, busy: np.ndarray, nominal: float, predicted: tuple[float, float]) -> bool:
    """Whether the slot edges in ``x`` stand clear (as :func:`track_slot_grid` wants them) but off the
    predicted grid: the board restarted. Edges a strong tag's modulation blurs, or too few to fit (the reader
    stopped), do not count as moved."""
    try:
        period, first, contrast = _track(x, busy, nominal, predicted)
    except NoSwitchingError:
        return False
    return contrast >= 4.0 and _moved(period, first, predicted)


def _moved(period: float, first: float, predicted: tuple[float, float]) -> bool:
    return abs(period - predicted[0]) > 1e-3 * predicted[0] or abs(first - predicted[1]) > 1.0


def _track(x: np.ndarray, busy: np.ndarray, nominal: float,
           predicted: tuple[float, float]) -> tuple[float, float, float]:
    """(period, first boundary, edge contrast) refined from a prediction."""
    dec = _edge_decimation(nominal)
    xd = block_mean(x, dec)
    bd = block_any(busy, dec)
    width = max(4, int(nominal / dec // 8))
    n = xd.size

    def local(at: np.ndarray, reach: int) -> tuple[np.ndarray, np.ndarray]:
        # Running sums of xd over [at - reach, at + reach] (a leading zero), and whether that window lies
        # inside the block, away from the reader's commands (by the margin _slot_grid dilates them with).
        lo = np.clip(at - reach, 0, n - 2 * reach)
        c = np.zeros((at.size, 2 * reach + 1), dtype=np.complex128)
        c[:, 1:] = xd[lo[:, None] + np.arange(2 * reach)]
        np.cumsum(c, axis=1, out=c)
        quiet = ~bd[np.clip(lo[:, None] + np.arange(-2, 2 * reach + 3), 0, n - 1)].any(axis=1)
        return c, quiet & (at - reach >= 0) & (at + reach <= n)

    def energy(centre: np.ndarray, mid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # |mean(right) - mean(left)|^2 as a second difference of running sums (edge_energy's definition).
        c, ok = local(centre, 2 * width)
        win = np.abs(c[:, 2 * width :] - 2 * c[:, width : 3 * width + 1] + c[:, : 2 * width + 1]) ** 2
        cm, ok_m = local(mid, width)
        floor = np.abs(cm[:, 2 * width] - 2 * cm[:, width] + cm[:, 0]) ** 2
        return win * (ok / width**2)[:, None], floor * (ok_m / width**2)

    period, first = predicted[0] / dec, (predicted[1] + 0.5 * (dec > 1)) / dec
    # A thousand edges pin the grid far below a sample; the search's own fit uses all of them.
    period, first, contrast = _refine_edges(energy, n, period, first, width,
                                            every=max(1, int(n / period) // 1024))
    return period * dec, first * dec - 0.5 * (dec > 1), contrast


@lru_cache(maxsize=8)
def _zoom(n: int, lo: float, hi: float, m: int) -> signal.ZoomFFT:
    return signal.ZoomFFT(n, [lo, hi], m=m, fs=1.0, endpoint=True)


def _periodicity(e: np.ndarray, nominal: float, tolerance: float) -> tuple[float, float]:
    """Slot period and the first boundary from the zoom spectrum of the edge pulse train."""
    dec = 4
    n = (e.size // dec) * dec
    ed = e[:n].reshape(-1, dec).sum(axis=1)
    # A lone step far above the slots' (the carrier jumping at a restart, a reader's power step) would spread
    # over the whole spectrum and drown the slot rate: the pulse train is capped at its 99.5th percentile
    # (the slot edges fill about a quarter of it, so they stay whole).
    np.minimum(ed, np.percentile(ed, 99.5), out=ed)
    ed = ed - ed.mean()
    f0 = dec / nominal
    lo, hi = f0 / (1 + tolerance), f0 / (1 - tolerance)
    m = 2048
    spec = _zoom(ed.size, lo, hi, m)(ed)
    mag = np.abs(spec)
    j = int(np.argmax(mag))
    if mag[j] < 6.0 * float(np.median(mag)):
        raise NoSwitchingError(
            "no slot switching in the capture: check the board is started and its switches are wired"
        )
    freqs = np.linspace(lo, hi, m)
    f = freqs[j]
    # zoom_fft's sum runs from index 0 of ed, whose sample d covers e[d*dec : d*dec+dec] (centre + 1.5).
    first = np.mod(-np.angle(spec[j]) / (2 * np.pi * f), 1.0 / f) * dec + (dec - 1) / 2
    return float(dec / f), float(first)


EdgeEnergy = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def _refine_edges(energy: EdgeEnergy, size: int, period: float, first: float, width: int,
                  every: int = 1) -> tuple[float, float, float]:
    """Weighted LS fit of measured edge centroids against the slot number (two passes, on every
    ``every``-th boundary). ``energy(centre, mid)`` gives the edge energy within ``width`` of each
    predicted boundary, (boundaries, 2 width + 1), and at the midpoints between them (the floor), in a
    stream of ``size``. Returns (period, first, contrast): the contrast is the edge energy per sample of
    the windows over that at the midpoints in the last pass (near 1 when the windows miss the edges)."""
    offsets = np.arange(-width, width + 1)
    for _ in range(2):
        k = np.arange(int(np.ceil((width - first) / period)), int((size - width - 1 - first) // period), every)
        centre = np.round(first + k * period).astype(np.int64)
        win, mid = energy(centre, np.clip(np.round(centre + period / 2).astype(np.int64), 0, size - 1))
        floor = float(np.median(mid)) * win.shape[1]
        strength = win.sum(axis=1)
        weight = np.clip(strength - floor, 0, None)
        if np.count_nonzero(weight) < 3:
            raise NoSwitchingError("too few slot edges in the capture: check the board is switching")
        measured = centre + (win * offsets).sum(axis=1) / np.maximum(strength, 1e-300)
        sw = np.sqrt(weight)
        design = np.stack([np.ones_like(k, dtype=float), k.astype(float)], axis=1) * sw[:, None]
        coef = np.linalg.lstsq(design, measured * sw, rcond=None)[0]
        first, period = float(coef[0]), float(coef[1])
    contrast = float(np.mean(strength)) / max(float(np.mean(mid)) * win.shape[1], 1e-300)
    return period, first, contrast


def _has_marker(levels: np.ndarray, clean: np.ndarray, k: np.ndarray, elements: int) -> bool:
    """Whether the frame has the marker slot: the frame length (N + 2 or N + 1) whose fold scatters least."""
    noise = []
    for n_frame in (elements + 2, elements + 1):
        common = _frame_average(levels, clean, n_frame)
        try:
            noise.append(_fold(levels * np.conj(common), clean, np.mod(k, n_frame), n_frame)[1])
        except NoSwitchingError:
            noise.append(np.inf)
    return bool(noise[0] <= noise[1])


def _frame_average(levels: np.ndarray, valid: np.ndarray, n_frame: int) -> np.ndarray:
    """Unit phasor of the mean level over the frame centred on each slot: every state once, so it follows the
    carrier's common phase (residual CFO, phase noise, drift) and not the switching."""
    w = valid.astype(float)
    c = np.concatenate([[0], np.cumsum(levels * w)])
    cw = np.concatenate([[0], np.cumsum(w)])
    lo = np.clip(np.arange(levels.size) - n_frame // 2, 0, levels.size - n_frame)
    lo = np.clip(lo, 0, None)
    hi = np.minimum(lo + n_frame, levels.size)
    mean = (c[hi] - c[lo]) / np.maximum(cw[hi] - cw[lo], 1)
    return mean / np.maximum(np.abs(mean), 1e-300)


def grouped_mean(index: np.ndarray, values: np.ndarray, weights: np.ndarray, size: int) -> tuple[np.ndarray,
                                                                                              np.ndarray]:
    """Weighted mean of complex ``values`` per ``index`` (0 where a group has no weight), and each group's
    total weight; ``size`` groups."""
    total = np.bincount(index, weights=weights, minlength=size)
    sums = (np.bincount(index, weights=weights * values.real, minlength=size)
            + 1j * np.bincount(index, weights=weights * values.imag, minlength=size))
    return sums / np.maximum(total, 1e-300), total


def _fold(levels: np.ndarray, valid: np.ndarray, position: np.ndarray, n_frame: int) -> tuple[np.ndarray, float]:
    """Mean level per frame position, and the standard error of those means.

    The spread is measured between consecutive frames (same position, one frame apart), so that the
    background's slow drift (people walking through the reader's field move the carrier over a capture)
    does not count as noise; with the wrong frame length the pairs mix states and the spread is large. It is
    the median of the squared differences (scaled to their mean for Gaussian noise: an exponential's median
    is ln 2 of its mean), so the few frames a board restart shifts within the block do not make the
    switching look like noise.
    """
    w = valid.astype(float)
    mean, cnt = grouped_mean(position, levels, w, n_frame)
    if np.any(cnt == 0):
        raise NoSwitchingError("no clean carrier in some slot positions: capture longer or check the reader")
    paired = (w[n_frame:] * w[:-n_frame]) > 0
    d2 = np.abs(levels[n_frame:] - levels[:-n_frame]) ** 2
    first = position[:-n_frame]
    var = np.full(n_frame, np.inf)
    for p in range(n_frame):
        at = d2[paired & (first == p)]
        if at.size:
            var[p] = np.median(at) / (2 * np.log(2))
    return mean, float(np.sqrt(np.max(var / cnt)))


def _frame_shift(folded: np.ndarray, frame: tuple[int, ...], plan: SlotPlan) -> tuple[int, tuple[str, ...]]:
    """The cyclic shift r such that frame position p holds state ``frame[(p + r) % F]``."""
    n = len(frame)
    states = np.asarray(frame)
    if plan.marker:
        cost = np.empty(n)
        for r in range(n):
            by_state = np.empty(plan.elements + 2, dtype=complex)
            by_state[states[np.mod(np.arange(n) + r, n)]] = folded
            single = by_state[1 : plan.elements + 1] - by_state[0]
            marker_step = by_state[plan.marker_state] - by_state[0]
            cost[r] = abs(marker_step - single.sum()) / max(abs(marker_step), 1e-300)
        order = np.argsort(cost)
        flags: tuple[str, ...] = () if cost[order[0]] < 0.5 * cost[order[1]] else ("frame-ambiguous",)
        return int(order[0]), flags
    spread = np.sum(np.abs(folded[:, None] - folded[None, :]) ** 2, axis=1)
    p0 = int(np.argmin(spread))
    return int(np.mod(frame.index(0) - p0, n)), ("frame-unmarked",)


def _check_switching(folded: np.ndarray, level_noise: float) -> None:
    step = float(np.max(np.abs(folded - folded.mean())))
    if step < 8.0 * level_noise or step < 1e-6 * float(np.abs(folded.mean())):
        raise NoSwitchingError(
            "the carrier level does not step with the slots: no switching (check the board is started)"
        )

"""Tag-array-assisted channel estimation (POLO section III-B, eq. 6-8).

Per slot k of a decoded reply, the front-end output is ``y[n] = a_k + b_k w[n] + noise`` where w is the
re-encoded reply (the tag's two reflection states, through the same channel filter) and a_k the slot's
carrier level; the least-squares ``b_k`` is the combined channel h_hat(t) of eq. 6 in that slot, after
removing the slot's common carrier phase (residual CFO and phase noise hit the carrier and the backscatter
alike). Within each packet the slots of a state are averaged with inverse-variance weights and
``h_i = h_hat(t_i) - h_hat(t_0)`` (eq. 7) is formed; the packets' differences are averaged (eq. 8); the
per-element noise is the standard error of that mean from the packets' scatter (from the LS residuals for
an element seen in one packet only).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from polo.sdr.kernels import tce as kernels
from polo.sdr.numeric import grouped_mean
from polo.sdr.slots import SlotAlignment
from polo.sdr.snapshot import ChannelSnapshot


@dataclass(frozen=True)
class SlotFits:
    """LS estimates of one reply: state per fitted slot, b (complex) and its variance E|b - b_true|^2."""

    state: np.ndarray
    b: np.ndarray
    var: np.ndarray
    time_s: float

    @property
    def n(self) -> int:
        return int(self.state.size)


def fit_slots(
    y: np.ndarray,
    w: np.ndarray,
    start: int,
    alignment: SlotAlignment,
    *,
    sample_rate_hz: float,
    min_fraction: float = 0.3,
    noise_excess: float = 1.0,
) -> SlotFits:
    """Least-squares modulation amplitude per slot for the reply ``w`` placed at ``y[start:]``.

    Slots with fewer than ``min_fraction`` of their samples inside the reply (after the guard and before the
    tail), or marked invalid by the alignment, are not fitted. ``noise_excess``: the variance of b over the
    white-noise formula sigma^2 / sum w^2, for noise the channel filter coloured
    (:attr:`polo.sdr.frontend.FrontEnd.noise_excess`).
    """
    return fit_slots_many(y, [w], [start], alignment, sample_rate_hz=sample_rate_hz, min_fraction=min_fraction,
                          noise_excess=noise_excess)[0]


def fit_slots_many(
    y: np.ndarray,
    waves: list[np.ndarray],
    starts: list[int],
    alignment: SlotAlignment,
    *,
    sample_rate_hz: float,
    min_fraction: float = 0.3,
    noise_excess: float = 1.0,
) -> list[SlotFits]:
    """:func:`fit_slots` of every reply ``waves[i]`` at ``y[starts[i]:]``, all in one pass.

    The states' reference levels for the slots' carrier phase are pooled over all the replies given (the
    fits' intercepts are carrier levels with the tag removed, so every reply in a block serves, whichever
    tag sent it): one call per block, not per reply.

    Parameters
    ----------
    y
        The block's baseband, complex, shape (n,).
    waves
        Each reply's re-encoded modulation (+1/-1 chips on the sample grid), real, shape (m_i,).
    starts
        Each reply's first sample in ``y`` (may be negative or run past the end: the slots outside are not fitted).
    alignment
        The block's slot grid (slot starts and lengths in samples, the switch state of each slot).
    sample_rate_hz
        The sample rate of ``y``, Hz.
    min_fraction
        Slots with fewer than this share of their settled samples inside a reply (after the guard and before the
        tail), or marked invalid by the alignment, are not fitted.
    noise_excess
        The variance of b over the white-noise formula sigma^2 / sum w^2, for noise the channel filter
        coloured (:attr:`polo.sdr.frontend.FrontEnd.noise_excess`).

    Returns
    -------
    list of SlotFits
        One per reply: the fitted slots' switch states (k,), the modulation amplitude b per slot (complex, in
        units of ``y``), its variance E|b - b_true|^2 (k,), and the reply's start in seconds from the first
        sample of ``y``.
    """
    if not waves:
        return []
    al = alignment
    start = np.asarray(starts, dtype=np.int64).reshape(-1)
    wave_size = np.array([w.size for w in waves], dtype=np.int64)
    lo, hi = np.maximum(start, 0), np.minimum(start + wave_size, y.size)
    # The settled part of each slot a reply touches, [first, stop): slots are contiguous runs of samples,
    # so the per-slot sums are segment sums (no per-sample slot lookup), for all replies at once.
    k_lo = np.maximum(al.slot_of(lo), 0)
    k_hi = np.minimum(al.slot_of(hi - 1), al.n_slots - 1)
    count = np.where(hi > lo, np.maximum(k_hi - k_lo + 1, 0), 0)
    reply = np.repeat(np.arange(start.size), count)
    k = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count - k_lo, count)
    first = np.maximum(al.starts[k] + al.guard_samples, lo[reply])
    stop = np.minimum(al.starts[k + 1] - al.tail_samples, hi[reply])
    use = al.valid[k] & (stop > first)
    k, first, lengths, reply = k[use], first[use], (stop - first)[use], reply[use]
    # Sample n of reply r is waves[r][n - starts[r]]: an index into all the waves end to end.
    offset = (np.cumsum(wave_size) - wave_size - start)[reply]
    # On y less the slot's carrier level: what is left is the tag and the noise, of one size, so the residual
    # energy below does not cancel the carrier's power.
    waves_end_to_end = np.concatenate([np.asarray(w, dtype=np.float32) for w in waves])
    w_mean, y_sum, sww, swy, yy = kernels.segment_moments(y, al.levels[k].astype(np.complex128), waves_end_to_end,
                                                          first, lengths, offset)
    cnt = lengths.astype(float)
    b = swy / np.maximum(sww, 1e-30)
    # Residual energy without a second pass: sum |y - mean|^2 - |b|^2 sww.
    resid2 = np.maximum(yy - np.abs(y_sum) ** 2 / cnt - np.abs(b) ** 2 * sww, 0.0)
    sigma2 = resid2 / np.maximum(cnt - 2, 1)
    var = noise_excess * sigma2 / np.maximum(sww, 1e-30)
    # The slot's carrier level with the tag's share removed: the fit's intercept.
    level = al.levels[k] + y_sum / cnt - b * w_mean
    full = np.round(al.period_samples) - al.guard_samples - al.tail_samples
    keep = (cnt >= min_fraction * full) & (sww > 0)
    k, b, var, reply, cnt, level = k[keep], b[keep], var[keep], reply[keep], cnt[keep], level[keep]
    # The slot's common carrier phase (residual CFO, phase noise) is one constant per slot: undo it on the
    # estimate. It is measured on the intercepts alone, the carrier with the tag removed (the alignment's
    # levels hold each reply's mean over the slot, and anything derived from them, state levels or a frame
    # average, carries that into every slot of a state): each intercept against its state's mean gives the
    # phase up to that state's share of the drift; the drift, smoothed over a frame within each reply, is
    # taken out of the state means; the intercepts against those are the slots' phases.
    # The phase that is left common to all states is set against the alignment's state levels, which
    # refer to the carrier's mean over the frame (each state's bias there averages out over the states).
    state = al.state[k]
    present = np.unique(state)
    n_states = al.state_levels.size
    drift = _moving_phasor(level / grouped_mean(state, level, cnt, n_states)[0][state], reply, present.size // 2)
    ref = grouped_mean(state, level * np.conj(drift), cnt, n_states)[0]
    common = np.sum(ref[present] * np.conj(al.state_levels[present]))
    ratio = level / ref[state] * (common / max(abs(common), 1e-300))
    b = b * np.conj(ratio / np.maximum(np.abs(ratio), 1e-300))
    bounds = np.searchsorted(reply, np.arange(start.size + 1))
    return [
        SlotFits(state=state[i:j], b=b[i:j], var=var[i:j], time_s=float(s / sample_rate_hz))
        for s, i, j in zip(starts, bounds[:-1].tolist(), bounds[1:].tolist(), strict=True)
    ]


def _moving_phasor(z: np.ndarray, group: np.ndarray, half: int) -> np.ndarray:
    """Unit phasor of the mean of ``z`` over the ``2 half + 1`` entries around each one, within its group
    (``group`` sorted: a reply's slots in time order)."""
    c = np.concatenate([[0], np.cumsum(z / np.maximum(np.abs(z), 1e-300))])
    idx = np.arange(z.size)
    lo = np.searchsorted(group, group, side="left")
    hi = np.searchsorted(group, group, side="right")
    a, e = np.maximum(idx - half, lo), np.minimum(idx + half + 1, hi)
    mean = c[e] - c[a]
    return mean / np.maximum(np.abs(mean), 1e-300)


def packet_differences(fits: list[SlotFits], elements: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inside each packet: the inverse-variance means of its slots per state, relative to its reference state
    (t_0 when it fitted a t_0 slot, else its lowest state): eq. 7's h_hat(t_i) - h_hat(t_0) when t_0 is there.

    Returns (diff, var, seen), each (packets, elements + 1) over the states 0..N: the differences (0 at the
    reference), each state mean's own variance, and which states the packet fitted (the reference is the
    first True). One pass over all packets' slots.
    """
    rows = len(fits)
    if rows == 0:
        return (np.zeros((0, elements + 1), dtype=complex), np.zeros((0, elements + 1)),
                np.zeros((0, elements + 1), dtype=bool))
    size = elements + 2
    cell = np.repeat(np.arange(rows), [f.n for f in fits]) * size + np.concatenate([f.state for f in fits])
    b = np.concatenate([f.b for f in fits])
    wgt = 1.0 / np.maximum(np.concatenate([f.var for f in fits]), 1e-300)

    mean, den = (v.reshape(rows, size)[:, : elements + 1] for v in grouped_mean(cell, b, wgt, rows * size))
    seen = den > 0
    ref = mean[np.arange(rows), np.argmax(seen, axis=1)]
    diff = np.where(seen, mean - ref[:, None], 0)
    var = np.where(seen, 1.0 / np.maximum(den, 1e-300), 0.0)
    return diff, var, seen


@dataclass
class TceAccumulator:
    """Eq. 7 per packet, then the average over packets (eq. 8) for one object tag.

    Within a packet every slot shares the packet's complex scale (tag modulation depth, reader power, the
    residual timing of the re-encoded reply), so h_hat(t_i) - h_hat(t_0) is formed inside each packet from
    the inverse-variance means of its slots, and those differences are averaged over packets. Averaging the
    states over all packets first would mix different packet weights into t_i and t_0, and the difference
    (a few percent of h_hat) would inherit the packets' scale spread many times over.

    A reply shorter than the frame (FM0 640 kHz: 0.2 ms, 4 of the 13 slots) may miss t_0, and the elements
    furthest from t_0 in the frame (5-8) are then never in a packet with it. Once a packet without t_0 came,
    every packet's state means are solved together instead: the weighted LS of diff[p, s] = a_p + h_s (h_0 =
    0), each packet with its own offset a_p (its h_hat(t_r)), so that h_i - h_0 is still formed only from
    differences inside packets, chained through the states the packets share; the noise is the LS
    propagation scaled by the fit's reduced chi-square (when over 1: the packets scatter more than their
    slots' fits say, e.g. phase noise at the BLF).
    """

    elements: int
    epc: str
    packets: int = 0
    first_time_s: float | None = None
    end_sample: int | None = None  # one past the last sample of the last packet, on the source's clock
    # Every counted packet's row of packet_differences, reduced when an estimate is asked for (a few
    # array operations per packet on 9-element rows cost more than the stacked rows' once per snapshot).
    _rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(init=False, default_factory=list)

    def add(self, fits: SlotFits) -> None:
        """One packet's slot fits (see :func:`packet_differences` for many at once)."""
        diff, var, seen = packet_differences([fits], self.elements)
        self.add_packet(diff[0], var[0], seen[0], fits.time_s)

    def add_packet(self, diff: np.ndarray, var: np.ndarray, seen: np.ndarray, time_s: float,
                   end_sample: int | None = None) -> None:
        """One packet's row of :func:`packet_differences` (``end_sample``: where the packet's reply ends); a
        packet that saw fewer than two states contributes nothing and is not counted either."""
        if np.count_nonzero(seen) < 2:
            return
        self.packets += 1
        self.end_sample = end_sample
        if self.first_time_s is None:
            self.first_time_s = time_s
        self._rows.append((diff, var, seen))

    def _stacked(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(diff, var, seen) of every counted packet, (packets, elements + 1) each."""
        diff, var, seen = zip(*self._rows, strict=True)
        return np.stack(diff), np.stack(var), np.stack(seen)

    def _joint(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(h, noise std, which elements are estimated) from all packets' state means: the weighted LS of
        diff[p, s] = a_p + h_s with h_0 = 0, a_p eliminated per packet (P = W - w w^T / sum w)."""
        d, var, seen_rows = self._stacked()
        d = d.astype(np.complex128)
        w = np.where(seen_rows, 1.0 / np.maximum(var, 1e-300), 0.0)
        h = np.zeros(self.elements, dtype=np.complex128)
        noise = np.full(self.elements, np.inf)
        # The states a chain of packets ties to t_0: those of every packet that shares one with them.
        seen = np.zeros(self.elements + 1, dtype=bool)
        seen[0] = True
        touched = w > 0
        for _ in range(self.elements + 1):
            more = touched[(touched & seen).any(axis=1)].any(axis=0) | seen
            if np.array_equal(more, seen):
                break
            seen = more
        seen = seen[1:]
        unknown = np.flatnonzero(seen) + 1
        total = w.sum(axis=1)
        wu = w[:, unknown]
        normal = np.diag(wu.sum(axis=0)) - (wu / total[:, None]).T @ wu
        rhs = (wu * d[:, unknown]).sum(axis=0) - (wu / total[:, None]).T @ (w * d).sum(axis=1)
        if unknown.size == 0 or np.linalg.matrix_rank(normal) < unknown.size:
            return h, noise, np.zeros(self.elements, dtype=bool)
        cov = np.linalg.inv(normal)
        h[unknown - 1] = cov @ rhs
        # Residuals about each packet's fitted offset: chi-square with sum (states - 1) - N degrees of freedom.
        full = np.concatenate([[0.0], h])
        r = np.where(w > 0, d - full, 0)
        r -= ((w * r).sum(axis=1) / total)[:, None]
        dof = int(np.count_nonzero(w)) - len(self._rows) - unknown.size
        chi2 = float((w * np.abs(r) ** 2).sum()) / max(dof, 1)
        noise[unknown - 1] = np.sqrt(np.diag(cov).real * max(chi2, 1.0))
        return h, noise, seen

    def _estimate(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(h, noise std, which elements are estimated)."""
        if not self._rows:
            return (np.zeros(self.elements, dtype=np.complex128), np.full(self.elements, np.inf),
                    np.zeros(self.elements, dtype=bool))
        diff, var, seen_rows = self._stacked()
        if not seen_rows[:, 0].all():
            return self._joint()
        at = seen_rows[:, 1:]
        n = at.sum(axis=0)
        seen = n > 0
        d = np.where(at, diff[:, 1:], 0).astype(np.complex128)
        h = d.sum(axis=0) / np.maximum(n, 1)
        # The scatter of the packets' differences, as the channel-level model reports it: it holds every
        # error that varies from packet to packet (phase noise at the BLF, which the LS residual cannot tell
        # from the tag's modulation, as much as white noise); the LS propagation where a state was seen only
        # once.
        power = (np.abs(d) ** 2).sum(axis=0)
        scatter = np.maximum(power / np.maximum(n, 1) - np.abs(h) ** 2, 0.0) / np.maximum(n - 1, 1)
        ls_var = np.where(at, var[:, 1:] + var[:, :1], 0.0).sum(axis=0)
        return h, np.where(n >= 2, np.sqrt(scatter), np.sqrt(ls_var)), seen

    @property
    def complete(self) -> bool:
        return bool(np.all(self._estimate()[2]))

    def snapshot(self, extra_flags: tuple[str, ...] = ()) -> ChannelSnapshot:
        """h_i = mean over packets of h_hat(t_i) - h_hat(t_0) (eq. 8), or the joint solution.

        When any element is tied to t_0 by no packets, the whole snapshot is invalid (a localizer needs every
        element): all of h is zero and all of ``noise_std`` infinite (never NaN), and the flags are "invalid" and
        "missing-states:i,j,..." naming the elements that were not tied (1-based, as the board's states)."""
        flags = list(extra_flags)
        h, noise, seen = self._estimate()
        if not seen.all():
            missing = (np.flatnonzero(~seen) + 1).tolist()
            flags += ["invalid", f"missing-states:{','.join(map(str, missing))}"]
            h = np.zeros(self.elements, dtype=np.complex128)
            noise = np.full(self.elements, np.inf)
        return ChannelSnapshot(
            epc=self.epc,
            h=h,
            time_s=float(self.first_time_s or 0.0),
            packets=self.packets,
            noise_std=noise,
            flags=tuple(flags),
            end_sample=self.end_sample,
        )

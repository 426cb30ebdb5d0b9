"""Tag-array-assisted channel estimation (POLO section III-B, eq. 6-8).

Per slot k of a decoded reply, the front-end output is ``y[n] = a_k + b_k w[n] + noise`` where w is the
re-encoded reply (the tag's two reflection states, through the same channel filter) and a_k the slot's
carrier level; the least-squares ``b_k`` is the combined channel h_hat(t) of eq. 6 in that slot, after
removing the slot's common carrier phase (residual CFO and phase noise hit the carrier and the backscatter
alike). Within each packet the slots of a state are averaged with inverse-variance weights and
``h_i = h_hat(t_i) - h_hat(t_0)`` (eq. 7) is formed; the packets' differences are averaged (eq. 8); the
per-element noise is propagated from the LS residuals.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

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
) -> SlotFits:
    """Least-squares modulation amplitude per slot for the reply ``w`` placed at ``y[start:]``.

    Slots with fewer than ``min_fraction`` of their samples inside the reply (after the guard and before the
    tail), or marked invalid by the alignment, are not fitted.
    """
    n = np.arange(max(start, 0), min(start + w.size, y.size))
    if n.size == 0:
        return SlotFits(np.zeros(0, np.int64), np.zeros(0, complex), np.zeros(0), start / sample_rate_hz)
    k = alignment.slot_of(n)
    inside = k >= 0
    inside[inside] &= k[inside] < alignment.n_slots
    kk = np.where(inside, k, 0)
    settled = (n - alignment.starts[kk] >= alignment.guard_samples) & (
        alignment.starts[kk + 1] - n > alignment.tail_samples)
    use = inside & settled & alignment.valid[kk]
    n, k = n[use], k[use]
    if n.size == 0:
        return SlotFits(np.zeros(0, np.int64), np.zeros(0, complex), np.zeros(0), start / sample_rate_hz)
    # n is increasing, so the slot numbers are sorted: offsets from the first are the bin index.
    inv = k - k[0]
    uk = np.arange(k[0], k[-1] + 1)
    ws = w[n - start]
    ys = y[n].astype(np.complex128)
    cnt = np.bincount(inv).astype(float)
    safe = np.maximum(cnt, 1)

    def csum(v: np.ndarray) -> np.ndarray:
        return np.bincount(inv, weights=v.real) + 1j * np.bincount(inv, weights=v.imag)

    w_mean = np.bincount(inv, weights=ws) / safe
    y_sum = csum(ys)
    wc = ws - w_mean[inv]
    sww = np.bincount(inv, weights=wc * wc)
    b = csum(wc * ys) / np.maximum(sww, 1e-30)
    # Residual energy without a second pass: sum |y - mean|^2 - |b|^2 sww.
    yy = np.bincount(inv, weights=ys.real**2 + ys.imag**2)
    resid2 = np.maximum(yy - np.abs(y_sum) ** 2 / safe - np.abs(b) ** 2 * sww, 0.0)
    sigma2 = resid2 / np.maximum(cnt - 2, 1)
    var = sigma2 / np.maximum(sww, 1e-30)
    # The slot's common carrier phase is one constant per slot: undo it on the estimate.
    b = b * np.conj(alignment.carrier_phase[uk]).astype(np.complex128)
    full = np.round(alignment.period_samples) - alignment.guard_samples - alignment.tail_samples
    keep = (cnt >= min_fraction * full) & (sww > 0)
    return SlotFits(
        state=alignment.state[uk[keep]],
        b=b[keep],
        var=var[keep],
        time_s=float(start / sample_rate_hz),
    )


@dataclass
class TceAccumulator:
    """Eq. 7 per packet, then the average over packets (eq. 8) for one object tag.

    Within a packet every slot shares the packet's complex scale (tag modulation depth, reader power, the
    residual timing of the re-encoded reply), so h_hat(t_i) - h_hat(t_0) is formed inside each packet from
    the inverse-variance means of its slots, and those differences are averaged over packets. Averaging the
    states over all packets first would mix different packet weights into t_i and t_0, and the difference
    (a few percent of h_hat) would inherit the packets' scale spread many times over.
    """

    elements: int
    epc: str
    packets: int = 0
    first_time_s: float | None = None
    _sum: np.ndarray = field(init=False)
    _var: np.ndarray = field(init=False)
    _count: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self._sum = np.zeros(self.elements, dtype=np.complex128)
        self._var = np.zeros(self.elements)
        self._count = np.zeros(self.elements, dtype=np.int64)

    def add(self, fits: SlotFits) -> None:
        if fits.n == 0:
            return
        size = self.elements + 2
        wgt = 1.0 / np.maximum(fits.var, 1e-300)
        den = np.bincount(fits.state, weights=wgt, minlength=size)[: self.elements + 1]
        num = (np.bincount(fits.state, weights=wgt * fits.b.real, minlength=size)
               + 1j * np.bincount(fits.state, weights=wgt * fits.b.imag, minlength=size))[: self.elements + 1]
        self.packets += 1
        if self.first_time_s is None:
            self.first_time_s = fits.time_s
        if den[0] <= 0:
            return
        seen = den[1:] > 0
        mean = num / np.maximum(den, 1e-300)
        self._sum[seen] += mean[1:][seen] - mean[0]
        self._var[seen] += 1.0 / den[1:][seen] + 1.0 / den[0]
        self._count[seen] += 1

    @property
    def complete(self) -> bool:
        return bool(np.all(self._count > 0))

    def snapshot(self, extra_flags: tuple[str, ...] = ()) -> ChannelSnapshot:
        """h_i = mean over packets of h_hat(t_i) - h_hat(t_0); an element never observed together with t_0
        gives zeros and the "invalid" flag (never NaN)."""
        flags = list(extra_flags)
        if not self.complete:
            missing = (np.flatnonzero(self._count == 0) + 1).tolist()
            flags += ["invalid", f"missing-states:{','.join(map(str, missing))}"]
            h = np.zeros(self.elements, dtype=np.complex128)
            noise = np.full(self.elements, np.inf)
        else:
            h = self._sum / self._count
            noise = np.sqrt(self._var) / self._count
        return ChannelSnapshot(
            epc=self.epc,
            h=h,
            time_s=float(self.first_time_s or 0.0),
            packets=self.packets,
            noise_std=noise,
            flags=tuple(flags),
        )

"""The TCE output every localizer consumes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ChannelSnapshot:
    """Per-element channel estimate of one object tag (POLO eq. 7-8).

    ``h`` has shape (N,): h_hat_i = h_hat(t_i) - h_hat(t_0), complex, in the receiver's arbitrary units.
    ``noise_std`` has shape (N,): the estimated standard deviation of each h_hat_i (complex, per
    component sqrt(1/2) of it), from the scatter over slots and packets. ``end_sample``: one past the last
    sample of the last packet on the source's sample clock (None when not measured from a stream);
    ``channel_hz``: the reader carrier's frequency the packets were received on (None when unknown).
    """

    epc: str
    h: np.ndarray
    time_s: float
    packets: int
    noise_std: np.ndarray
    flags: tuple[str, ...] = field(default=())
    end_sample: int | None = None
    channel_hz: float | None = None

    @property
    def snr_db(self) -> np.ndarray:
        """Per-element SNR of the estimate, in dB."""
        return 20.0 * np.log10(np.abs(self.h) / np.maximum(self.noise_std, 1e-30))

    @property
    def valid(self) -> bool:
        return bool(np.all(np.isfinite(self.h))) and "invalid" not in self.flags

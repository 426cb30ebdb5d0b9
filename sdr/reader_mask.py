"""The reader's commands in a block: where its PIE low pulses are, so that the slot levels, the TCE and the decoder
leave them out."""

from __future__ import annotations

import numpy as np

from polo.sdr.kernels import reader_mask as kernels


def reader_activity(x: np.ndarray, max_gap: int, margin: int = 8) -> np.ndarray:
    """True over the reader's commands: from the first to the last PIE low pulse of each command.

    Low pulses closer than ``max_gap`` samples (the longest PIE symbol, TRcal) belong to one command; the
    mask stops ``margin`` samples after a command's last rising edge, so the tag's reply (T1 later) is kept.

    Parameters
    ----------
    x : ndarray, complex, shape (n,)
        Front-end output, the reader's carrier on most of the time.
    max_gap : int
        The longest gap between low pulses of one command, in samples.
    margin : int
        Samples masked before a command's first and after its last low pulse.

    Returns
    -------
    ndarray, bool, shape (n,)
        True over the commands.
    """
    # PIE depth is 80-100 %: a low pulse is below half the median amplitude (the median from a subsample:
    # the carrier is on most of the time; compared in the samples' precision).
    sub = x[::7]
    threshold = 0.25 * float(np.median(sub.real**2 + sub.imag**2))
    return kernels.command_mask(x, x.real.dtype.type(threshold), max_gap, margin)

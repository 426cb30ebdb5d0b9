"""The carrier's model over a block: its per-slot levels with the switching transient at every boundary, learnt from
the block itself (what the decoder subtracts to leave the tag's signal)."""

from __future__ import annotations

import numpy as np

from polo.sdr.kernels import carrier_transient as kernels
from polo.sdr.slots import SlotAlignment


def carrier_model(al: SlotAlignment, y: np.ndarray, span: int, phases: int = 16) -> np.ndarray:
    """The carrier's per-slot levels with their measured switching transients (complex, like ``y``).

    The transient of every step (switch settling, the channel filter's smear on both sides) has one shape
    scaled by the step, so it is learnt from the block itself: the least-squares mean of
    (y - piecewise levels) / step over all clean boundaries, per sample offset within ``span`` of the edge
    and per 1/16-sample phase of the fractional boundary. Subtracting the model leaves the tag's signal.

    Parameters
    ----------
    al : SlotAlignment
        The block's slots (:func:`polo.sdr.slots.align_slots`).
    y : ndarray, complex64, shape (n,)
        The block the alignment was found in.
    span : int
        Samples either side of a boundary the transient is modelled over.
    phases : int
        Fractional-boundary phases the transient is learnt for.

    Returns
    -------
    ndarray, complex64, shape (n,)
        The modelled carrier at every sample of ``y``.
    """
    n = y.size
    model = kernels.piecewise_levels(al.starts, al.levels.astype(np.complex64), n)
    if al.levels.size < 3:
        return model
    delta = np.diff(al.levels).astype(np.complex64)
    exact = al.first_start + np.arange(1, al.levels.size) * al.period_samples
    hard = al.starts[1:-1]
    inside = np.flatnonzero((hard >= span) & (hard + span < n))
    delta, hard = delta[inside], hard[inside]
    frac = np.clip(((exact[inside] - hard + 0.5) * phases).astype(np.int64), 0, phases - 1)
    # The LS mean of (y - m) / step with weights |step|^2 is sum conj(step) (y - m) / sum |step|^2 (no
    # division per sample); boundaries between two valid slots only.
    both = (al.valid[:-1] & al.valid[1:])[inside]
    weight = np.where(both, np.conj(delta), 0).astype(np.complex64)
    shape = kernels.transient_shape(y, model, hard, frac, weight, span, phases)
    kernels.add_transients(model, hard, frac, delta, shape, span)
    return model

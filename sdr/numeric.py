"""Numeric helpers shared by the receiver's stages."""

from __future__ import annotations

import numpy as np


def grouped_mean(index: np.ndarray, values: np.ndarray, weights: np.ndarray, size: int) -> tuple[np.ndarray,
                                                                                              np.ndarray]:
    """Weighted mean of complex ``values`` per group, and each group's total weight.

    Parameters
    ----------
    index : ndarray, int, shape (n,)
        Each value's group, 0 .. size - 1.
    values : ndarray, complex, shape (n,)
    weights : ndarray, float, shape (n,)
    size : int
        The number of groups.

    Returns
    -------
    mean : ndarray, complex, shape (size,)
        The weighted mean per group (0 where a group has no weight).
    total : ndarray, float, shape (size,)
        Each group's total weight.
    """
    total = np.bincount(index, weights=weights, minlength=size)
    sums = (np.bincount(index, weights=weights * values.real, minlength=size)
            + 1j * np.bincount(index, weights=weights * values.imag, minlength=size))
    return sums / np.maximum(total, 1e-300), total

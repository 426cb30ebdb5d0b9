"""The array's switch state over time, as the board produces it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SwitchTimeline:
    """Piecewise-constant switch states on the radio's time axis.

    ``change_times_s`` has shape (K,), strictly increasing: state ``open[k]`` holds from
    ``change_times_s[k]`` until ``change_times_s[k + 1]``. ``open`` has shape (K, N), True where
    element i's switch is open (the TCE state t_i opens element i alone; t_0 has none open).
    ``slot_index`` has shape (K,): the firmware's slot number within its frame (0 = t_0), so tests can
    check alignment; the receiver must not read it.
    """

    change_times_s: np.ndarray
    open: np.ndarray
    slot_index: np.ndarray

    def states_at(self, times_s: np.ndarray) -> np.ndarray:
        """Row index into ``open`` for every time, shape like ``times_s``; -1 before the first change."""
        return np.searchsorted(self.change_times_s, np.asarray(times_s), side="right") - 1

"""Near/far range decision (POLO III-G) with its threshold chosen from labelled calibration measurements."""

from __future__ import annotations

import numpy as np

from polo.calibration.model import NearFarRule
from polo.errors import EstimationError

PAPER_GAMMA_LEVEL = 0.95


def gamma_count(gamma: np.ndarray, level: float = PAPER_GAMMA_LEVEL) -> int:
    """Number of reference points whose similarity Gamma exceeds ``level``."""
    return int(np.count_nonzero(gamma > level))


def choose_rule(
    near_gammas: list[np.ndarray], far_gammas: list[np.ndarray], level: float = PAPER_GAMMA_LEVEL
) -> NearFarRule:
    """The count threshold that best separates labelled near and far measurements (balanced accuracy).

    The threshold is put midway between the neighbouring counts that bound the best split, so it does not
    sit on a training sample.
    """
    if not near_gammas or not far_gammas:
        raise EstimationError("near/far training needs measurements of both near and far objects")
    near = np.array([gamma_count(g, level) for g in near_gammas], dtype=float)
    far = np.array([gamma_count(g, level) for g in far_gammas], dtype=float)
    values = np.unique(np.concatenate([near, far]))
    cuts = np.concatenate([[values[0] - 0.5], 0.5 * (values[1:] + values[:-1]), [values[-1] + 0.5]])
    accuracy = np.array([0.5 * (np.mean(near > c) + np.mean(far <= c)) for c in cuts])
    best = int(np.argmax(accuracy))
    return NearFarRule(gamma_level=level, count_threshold=float(cuts[best]), training_accuracy=float(accuracy[best]))

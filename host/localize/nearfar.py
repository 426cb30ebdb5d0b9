"""Near/far range decision (POLO III-G) with its threshold chosen from labelled calibration measurements, and a
multipath-tolerant fit comparison beside it.

Indoors the paper's Gamma count fails on near objects: wall and floor reflections perturb the phases that Gamma
(eq. 19) matches, so a near object's Gamma falls below 0.95 everywhere (emulated corridor, 400 near objects:
median peak Gamma 0.977, lowest 5 % below 0.89; outdoors 0.997 and 0.991) and it is counted far. Far objects stay
right. The fit comparison is a generalised likelihood ratio with the same number of paths on both sides: near,
h^c = s_0 b(x_l, y_l) + sum_m s_m a(theta_m); far, h^c = sum_m s_m a(theta_m) with one path more; b the CIM near
vectors, a the calibrated far manifold, the strongest reflections fitted in both, so multipath moves it less.
"""

from __future__ import annotations

import numpy as np

from polo.calibration.model import NearFarRule
from polo.errors import EstimationError
from polo.localize.doa import projected_beam_power
from polo.localize.nrp import Nrp

PAPER_GAMMA_LEVEL = 0.95
# Reflections fitted besides the near source (the far side fits one more). Measured with the trained threshold
# (default array, 10 corridors x 40 near + 40 far objects, seeds 1000-1009): 2 and 3 give 94.1 and 94.5 %; 2 costs
# less (about 6.5 ms of CPU per snapshot).
FIT_PATHS = 2
# The far training placements' fit statistic quantile the near decision must exceed: multipath lowers a near
# object's statistic (outdoors its lowest is about 3.7, indoors it reaches 0), hardly a far object's, so the
# threshold sits on the far population's upper tail rather than midway between the two outdoor populations.
FAR_QUANTILE = 0.95
_NEAR_CANDIDATES = 20


def gamma_count(gamma: np.ndarray, level: float = PAPER_GAMMA_LEVEL) -> int:
    """Number of reference points whose similarity Gamma exceeds ``level``."""
    return int(np.count_nonzero(gamma > level))


def choose_rule(
    near_gammas: list[np.ndarray], far_gammas: list[np.ndarray], level: float = PAPER_GAMMA_LEVEL,
    near_fits: list[float] | None = None, far_fits: list[float] | None = None,
) -> NearFarRule:
    """The count threshold that best separates labelled near and far measurements (balanced accuracy), and, given
    the training placements' fit statistics (:func:`fit_log_ratio`), the fit threshold: the far placements'
    ``FAR_QUANTILE`` quantile.

    The count threshold is put midway between the neighbouring counts that bound the best split, so it does not
    sit on a training sample. The training accuracy is the count rule's, or the combined rule's with fits.
    """
    if not near_gammas or not far_gammas:
        raise EstimationError("near/far training needs measurements of both near and far objects")
    near = np.array([gamma_count(g, level) for g in near_gammas], dtype=float)
    far = np.array([gamma_count(g, level) for g in far_gammas], dtype=float)
    values = np.unique(np.concatenate([near, far]))
    cuts = np.concatenate([[values[0] - 0.5], 0.5 * (values[1:] + values[:-1]), [values[-1] + 0.5]])
    accuracy = np.array([0.5 * (np.mean(near > c) + np.mean(far <= c)) for c in cuts])
    best = int(np.argmax(accuracy))
    count_rule = NearFarRule(gamma_level=level, count_threshold=float(cuts[best]),
                             training_accuracy=float(accuracy[best]))
    if near_fits is None or far_fits is None:
        return count_rule
    if len(near_fits) != near.size or len(far_fits) != far.size:
        raise EstimationError("near/far training needs one fit statistic per training measurement")
    threshold = float(np.quantile(np.asarray(far_fits, dtype=float), FAR_QUANTILE))
    rule = NearFarRule(level, count_rule.count_threshold, 0.0, fit_paths=FIT_PATHS, fit_log_ratio=threshold)
    said_near = [rule.is_near(g, f) for g, f in zip(near_gammas, near_fits, strict=True)]
    said_far = [not rule.is_near(g, f) for g, f in zip(far_gammas, far_fits, strict=True)]
    return NearFarRule(level, count_rule.count_threshold, float(0.5 * (np.mean(said_near) + np.mean(said_far))),
                       fit_paths=FIT_PATHS, fit_log_ratio=threshold)


def _residual_power(h: np.ndarray, far: np.ndarray, q: np.ndarray, paths: int) -> float:
    """||h||^2 left once ``paths`` far vectors are added greedily to the orthonormal columns ``q`` (N, k)."""
    for _ in range(paths):
        r = h - q @ (q.conj().T @ h)
        k = int(np.argmax(projected_beam_power(far, r, q)))
        q, _r = np.linalg.qr(np.concatenate([q, far[k][:, None]], axis=1))
    r = h - q @ (q.conj().T @ h)
    return float(np.vdot(r, r).real)


def fit_log_ratio(hc: np.ndarray, near_vectors: np.ndarray, far_vectors: np.ndarray, paths: int = FIT_PATHS) -> float:
    """ln(far residual / near residual) of a calibrated channel ``hc`` (N,): the far fit uses ``paths`` + 1 vectors
    of ``far_vectors`` (F, N), the near fit the best of the ``near_vectors`` (G, N, the CIM near model at its valid
    reference points) most aligned with ``hc`` plus ``paths`` far vectors (greedy orthogonal matching). Positive
    when the near model explains the channel better."""
    h = np.asarray(hc, dtype=complex)
    if not np.all(np.isfinite(h)) or not np.any(h):
        raise EstimationError("channel vector is zero or not finite; discard this snapshot and measure again")
    h = h / np.linalg.norm(h)
    top = np.argsort(projected_beam_power(near_vectors, h, None))[::-1][:_NEAR_CANDIDATES]
    near_res = min(_residual_power(h, far_vectors, np.linalg.qr(near_vectors[g][:, None])[0], paths) for g in top)
    far_res = _residual_power(h, far_vectors, np.zeros((h.size, 0), dtype=complex), paths + 1)
    return float(np.log(max(far_res, 1e-15) / max(near_res, 1e-15)))


def decide_near(rule: NearFarRule, gamma: np.ndarray, hc: np.ndarray, near_vectors: np.ndarray,
                far_vectors: np.ndarray | None) -> bool:
    """POLO III-G's count rule, or, for a rule with a fit threshold, near when either the count or the fit
    statistic says near (the count never calls a far object near in the emulated scenes; the fit rescues the near
    objects multipath took the count from)."""
    if rule.fit_paths == 0 or far_vectors is None:
        return rule.is_near(gamma)
    if rule.is_near(gamma):
        return True
    return rule.is_near(gamma, fit_log_ratio(hc, near_vectors, far_vectors, rule.fit_paths))


def nrp_fit_log_ratio(nrp: Nrp, hc: np.ndarray, paths: int = FIT_PATHS) -> float:
    """:func:`fit_log_ratio` on an NRP's near model (its valid reference points) and far manifold."""
    if nrp.far_vectors is None:
        raise EstimationError("the near/far fit statistic needs the far-field manifold (CIM far)")
    return fit_log_ratio(hc, nrp.cim.h[nrp.cim.valid], nrp.far_vectors, paths)


def is_near(rule: NearFarRule, nrp: Nrp, hc: np.ndarray) -> bool:
    """:func:`decide_near` for a calibrated channel ``hc`` with the models of ``nrp``, what the locator and the
    evaluation ask."""
    return decide_near(rule, nrp.similarity(hc), hc, nrp.cim.h[nrp.cim.valid], nrp.far_vectors)

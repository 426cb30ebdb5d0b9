"""The uncertainty of one fix: a noise part from the snapshot's own noise (a Cramer-Rao bound) and a model
floor for what the bound does not see (multipath, drift, calibration error), measured on the emulator.

The far fix gets a direction standard deviation, the near fix a 2-D covariance in the world (array) frame
(x along the array, y broadside). Both are cheap: they evaluate the array model at a handful of points.
"""

from __future__ import annotations

import numpy as np

from polo.array import paper_to_world
from polo.localize.crb import direction_crb_rad
from polo.localize.doa import DirectionFix, calibrated_noise_power
from polo.localize.locator import Locator
from polo.localize.nrp import LocationFix
from polo.sdr.snapshot import ChannelSnapshot

# Multipath floors, measured as sqrt(max(mean(error^2) - mean(CRB^2), 0)) over the room scene, seeds 1-5,
# 60 objects each, 8 packets: `.venv/bin/python -m polo.localize.uncertainty` prints far_floor_deg 6.13
# (RMS error 6.14 deg, CRB part 0.25 deg RMS; the median error is only 1.60 deg, p90 4.15 deg: the RMS is
# set by a few gross errors, wrong paths taken as the strongest), near_floor_x_m 0.0197, near_floor_y_m 0.0480
# (CRB part 0.0027 m). Not fitted to the approach results: the approach only reads them.
FAR_FLOOR_RAD = float(np.deg2rad(6.13))
# The core of the same errors, the fixes that took the right path: a Gaussian with the measured median error
# (1.60 deg) has sigma 1.60 / 0.6745 = 2.37 deg, 2.36 deg once the CRB part is taken out (`far_core_floor_deg`
# of the same command). A robust fit (`polo.localize.fusion`) weights by this core and lets its loss and gate
# deal with the gross errors, which the RMS floor above spreads over every fix.
FAR_CORE_FLOOR_RAD = float(np.deg2rad(2.36))
NEAR_FLOOR_X_M = 0.0197  # world x: along the array
NEAR_FLOOR_Y_M = 0.0480  # world y: broadside (range)

_STEP_M = 1e-4  # finite-difference step of the near-range Jacobian


def direction_crb_part_rad(locator: Locator, snapshot: ChannelSnapshot, fix: DirectionFix) -> float:
    """The noise part of a far fix's uncertainty: the single-path CRB on SSDE's full-aperture manifold for
    the strongest path's amplitude and the snapshot's calibrated noise power (Stoica & Nehorai 1989)."""
    n = locator.array.count
    equivalent = locator.ssde.equivalent
    return direction_crb_rad(lambda t: equivalent.steering(t, n), fix.theta_rad, complex(fix.paths_amplitude[0]),
                             calibrated_noise_power(snapshot, locator.calibration.ccc))


def direction_std_rad(locator: Locator, snapshot: ChannelSnapshot, fix: DirectionFix) -> float:
    """Standard deviation (radians) of a far fix's strongest direction: CRB and multipath floor in quadrature."""
    return float(np.hypot(direction_crb_part_rad(locator, snapshot, fix), FAR_FLOOR_RAD))


def core_std_rad(stated_std_rad: float) -> float:
    """The core std of a far fix from its stated std (`direction_std_rad`, e.g. a fix line's theta_std_deg):
    the same CRB part with the core floor in place of the RMS floor."""
    crb_var = max(float(stated_std_rad) ** 2 - FAR_FLOOR_RAD**2, 0.0)
    return float(np.sqrt(crb_var + FAR_CORE_FLOOR_RAD**2))


def direction_core_std_rad(locator: Locator, snapshot: ChannelSnapshot, fix: DirectionFix) -> float:
    """The core std (radians) of a far fix's strongest direction, for robust fusion: CRB and core floor."""
    return float(np.hypot(direction_crb_part_rad(locator, snapshot, fix), FAR_CORE_FLOOR_RAD))


def location_crb_part_m2(locator: Locator, snapshot: ChannelSnapshot, fix: LocationFix) -> np.ndarray:
    """The noise part of a near fix's covariance (2, 2), world frame: the CRB on (x, y) for
    h^c = s b(x, y) + w with b the ideal spherical-wave channel (eq. 22's model) and s an unknown complex gain.

    Fisher information J = 2 |s|^2 / sigma^2 Re(D^H P_b^perp D), D = [db/dx, db/dy]; the coupling only
    scales amplitudes and offsets phases per element, so it is left out of the derivatives.
    """
    array = locator.array
    p = fix.array_xy_m
    pts = np.array([p, p + [_STEP_M, 0.0], p - [_STEP_M, 0.0], p + [0.0, _STEP_M], p - [0.0, _STEP_M]])
    b = array.ideal_channel(pts)
    d = np.column_stack([(b[1] - b[2]) / (2 * _STEP_M), (b[3] - b[4]) / (2 * _STEP_M)])
    b0 = b[0]
    hc = locator.calibration.ccc.calibrate(snapshot)
    gain = complex(b0.conj() @ hc) / float(np.real(b0.conj() @ b0))
    projected = d - np.outer(b0, b0.conj() @ d) / float(np.real(b0.conj() @ b0))
    noise = calibrated_noise_power(snapshot, locator.calibration.ccc)
    fisher = 2.0 * abs(gain) ** 2 / noise * np.real(projected.conj().T @ projected)
    return np.asarray(np.linalg.inv(fisher))


def location_cov_m2(locator: Locator, snapshot: ChannelSnapshot, fix: LocationFix) -> np.ndarray:
    """Covariance (2, 2) of a near fix in the WORLD frame (x along the array, y broadside): CRB plus floor."""
    return location_crb_part_m2(locator, snapshot, fix) + np.diag([NEAR_FLOOR_X_M**2, NEAR_FLOOR_Y_M**2])


def _floor_samples(seed: int, points: int, packets: int) -> tuple[list[float], list[float], list[np.ndarray],
                                                                   list[np.ndarray]]:
    """Squared far errors and CRB parts, squared near errors and CRB diagonals (world x, y) in one room."""
    from polo.array import load_array
    from polo.calibration.procedure import far_position_m, near_position_m
    from polo.evaluation import measure_answering, place_far_objects, place_near_objects, prepare

    setup = prepare(load_array(), "room", seed)
    locator = Locator(setup.array, setup.calibration)
    rng = np.random.default_rng([seed, 77])
    (theta, _), snaps, _ = measure_answering(setup, lambda n: place_far_objects(setup.scene, rng, n),
                                             lambda q: far_position_m(*q), points, packets, rng)
    far_sq, crb_sq = [], []
    for t, s in zip(theta, snaps, strict=True):
        fix = locator.ssde.estimate(s)
        far_sq.append(float(fix.theta_rad - t) ** 2)
        crb_sq.append(direction_crb_part_rad(locator, s, fix) ** 2)
    pts, snaps, _ = measure_answering(setup, lambda n: place_near_objects(setup.scene, rng, n),
                                      lambda q: near_position_m(q[:, 0], q[:, 1]), points, packets, rng)
    near_sq, near_crb = [], []
    for q, s in zip(pts, snaps, strict=True):
        loc = locator.nrp.estimate(s)
        near_sq.append((loc.array_xy_m - paper_to_world(q[0], q[1])) ** 2)
        near_crb.append(np.diag(location_crb_part_m2(locator, s, loc)))
    return far_sq, crb_sq, near_sq, near_crb


def measure_floors(seeds: tuple[int, ...] = (1, 2, 3, 4, 5), points: int = 60, packets: int = 8) -> dict[str, float]:
    """The floors above, measured against the emulator's ground truth in the room (evaluation code only)."""
    far_sq, crb_sq, near_sq, near_crb = [], [], [], []
    for seed in seeds:
        f, c, n, nc = _floor_samples(seed, points, packets)
        far_sq += f
        crb_sq += c
        near_sq += n
        near_crb += nc
    far_floor = np.sqrt(max(float(np.mean(far_sq) - np.mean(crb_sq)), 0.0))
    near_floor = np.sqrt(np.maximum(np.mean(near_sq, axis=0) - np.mean(near_crb, axis=0), 0.0))
    err = np.sqrt(far_sq)
    core = np.sqrt(max(float((np.median(err) / 0.6745) ** 2 - np.mean(crb_sq)), 0.0))  # Gaussian median |e|
    return {"far_floor_deg": float(np.rad2deg(far_floor)), "far_rms_deg": float(np.rad2deg(np.sqrt(np.mean(far_sq)))),
            "far_median_error_deg": float(np.rad2deg(np.median(err))),
            "far_core_floor_deg": float(np.rad2deg(core)),
            "far_p90_error_deg": float(np.rad2deg(np.percentile(err, 90))),
            "far_crb_rms_deg": float(np.rad2deg(np.sqrt(np.mean(crb_sq)))),
            "near_floor_x_m": float(near_floor[0]), "near_floor_y_m": float(near_floor[1]),
            "near_crb_rms_m": float(np.sqrt(np.mean(np.sum(near_crb, axis=1))))}


if __name__ == "__main__":
    print(measure_floors())

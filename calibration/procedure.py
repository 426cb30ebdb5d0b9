"""The one-time outdoor calibration (POLO III-C, III-D2): CCC reference, CIM far and near models, and the
labelled measurements that set the near/far threshold.

The procedure only needs something that measures channel snapshots of a tag placed at known positions: the
emulator at channel level (:class:`polo.sdr.emulator.measure.ChannelLevelTce`), the emulator through the
full signal chain, or, on hardware, an operator placing the tag and the receiver measuring it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Protocol

import numpy as np

from polo import __version__
from polo.array import ArrayDefinition, paper_to_world
from polo.calibration.model import (
    Calibration,
    CalibrationMetadata,
    CccReference,
    CimFar,
    CimNear,
)
from polo.errors import CalibrationError
from polo.localize.nearfar import choose_rule
from polo.localize.nrp import Nrp, NrpConfig
from polo.sdr.snapshot import ChannelSnapshot


class SnapshotMeter(Protocol):
    """Measures TCE snapshots of a tag at known world positions (P, 3)."""

    def snapshots(self, tag_positions_m: np.ndarray, packets: int, rng: np.random.Generator) -> list[ChannelSnapshot]:
        ...


@dataclass(frozen=True)
class CalibrationPlan:
    """Where the operator puts the tag. Defaults follow POLO III-C and III-D2 (Fig. 9, Fig. 11)."""

    # 3 m: the farthest distance at which the reader's 66-degree panel still powers the tag out to +-75 deg
    # (at 3.5 m the emulated tag stops answering beyond about +-71 deg).
    ccc_distance_m: float = 3.0
    far_theta_min_deg: float = -75.0
    far_theta_max_deg: float = 75.0
    far_theta_step_deg: float = 1.0
    far_distance_m: float = 3.0
    near_x_max_m: float = 1.0
    near_y_half_m: float = 0.5
    near_step_m: float = 0.05
    # Reference points closer than this to the array line are not measured: there the tag's own dipole
    # overlaps the elements' near fields and it becomes one more element of the array.
    near_min_x_m: float = 0.10
    packets: int = 200  # a one-time measurement: 1.3 s per placement at 150 reads/s
    near_far_training_points: int = 80
    # The near/far rule judges operating snapshots, so it is trained on snapshots of the same quality.
    near_far_training_packets: int = 8

    def far_theta_rad(self) -> np.ndarray:
        n = int(round((self.far_theta_max_deg - self.far_theta_min_deg) / self.far_theta_step_deg)) + 1
        return np.deg2rad(np.linspace(self.far_theta_min_deg, self.far_theta_max_deg, n))

    def near_axes_m(self) -> tuple[np.ndarray, np.ndarray]:
        nx = int(round(self.near_x_max_m / self.near_step_m)) + 1
        ny = int(round(2 * self.near_y_half_m / self.near_step_m)) + 1
        return np.linspace(0.0, self.near_x_max_m, nx), np.linspace(-self.near_y_half_m, self.near_y_half_m, ny)


def far_position_m(theta_rad: np.ndarray, distance_m: np.ndarray | float) -> np.ndarray:
    """World positions (..., 3) of objects at direction theta and distance L from the array centre."""
    theta = np.asarray(theta_rad, dtype=float)
    dist = np.broadcast_to(np.asarray(distance_m, dtype=float), theta.shape)
    return np.stack([dist * np.sin(theta), dist * np.cos(theta), np.zeros_like(theta)], axis=-1)


def near_position_m(x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
    """World positions (..., 3) of paper-frame near-range points."""
    xy = paper_to_world(x_m, y_m)
    return np.concatenate([xy, np.zeros(xy.shape[:-1] + (1,))], axis=-1)


def sample_near_points(rng: np.random.Generator, count: int, min_m: float = 0.4, max_m: float = 1.0,
                       y_half_m: float = 0.5, min_x_m: float = CalibrationPlan.near_min_x_m) -> np.ndarray:
    """Paper-frame points (count, 2) uniform over the near area at distance [min_m, max_m] from the array
    centre, no closer than ``min_x_m`` to the array line (where the near model starts)."""
    out = np.empty((0, 2))
    while out.shape[0] < count:
        cand = np.column_stack([rng.uniform(min_x_m, max_m, 4 * count), rng.uniform(-y_half_m, y_half_m, 4 * count)])
        r = np.hypot(cand[:, 0], cand[:, 1])
        out = np.vstack([out, cand[(r >= min_m) & (r <= max_m)]])
    return out[:count]


def sample_far_points(rng: np.random.Generator, count: int, theta_max_deg: float = 70.0, min_m: float = 2.0,
                      max_m: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
    """Directions (rad) and distances (m) of far-range objects, uniform in both."""
    return (np.deg2rad(rng.uniform(-theta_max_deg, theta_max_deg, count)), rng.uniform(min_m, max_m, count))


Progress = Callable[[str], None]


def run_calibration(
    array: ArrayDefinition,
    meter: SnapshotMeter,
    rng: np.random.Generator,
    plan: CalibrationPlan = CalibrationPlan(),
    *,
    scene: str = "outdoor",
    method: str = "channel-level emulator",
    progress: Progress | None = None,
) -> Calibration:
    """Measure the CCC reference, CIM far and near models and the near/far rule, in that order."""
    say = progress or (lambda _msg: None)

    def measure(positions: np.ndarray, *, skip_silent: bool = False, packets: int = plan.packets) -> np.ndarray:
        pts = positions.reshape(-1, 3)
        snaps = meter.snapshots(pts, packets, rng)
        silent = [p for p, s in zip(pts, snaps, strict=True) if not s.valid]
        if skip_silent:
            answered = [s.h for s in snaps if s.valid]
            if not answered:
                raise CalibrationError("no training placement answered the reader; check the reader and the tag")
            return np.stack(answered)
        if silent:
            where = ", ".join(f"({p[0]:+.2f}, {p[1]:.2f}) m" for p in silent[:3])
            raise CalibrationError(
                f"the tag did not answer at {len(silent)} of {len(snaps)} calibration placements (e.g. {where}); "
                "bring it closer to the reader or raise the reader's power, then calibrate again"
            )
        return np.stack([s.h for s in snaps])

    say("CCC: tag at 0 deg, far")
    h0 = measure(far_position_m(np.array([0.0]), plan.ccc_distance_m))[0]
    ccc = CccReference(h0=h0, distance_m=plan.ccc_distance_m)

    theta = plan.far_theta_rad()
    say(f"CIM far: {theta.size} directions at {plan.far_distance_m} m")
    cim_far = CimFar(theta, ccc.apply(measure(far_position_m(theta, plan.far_distance_m))), plan.far_distance_m)

    xs, ys = plan.near_axes_m()
    xx, yy = np.meshgrid(xs, ys, indexing="ij")
    valid = xx >= plan.near_min_x_m - 1e-9
    say(f"CIM near: {int(valid.sum())} reference points on a {xs.size} x {ys.size} grid")
    h_near = np.ones(xx.shape + (array.count,), dtype=complex)
    h_near[valid] = ccc.apply(measure(near_position_m(xx[valid], yy[valid])))
    cim_near = CimNear(xs, ys, h_near, valid)

    say(f"near/far rule: {plan.near_far_training_points} near and far training placements")
    nrp = Nrp(array, ccc, cim_near, NrpConfig(cancel_paths=0))
    near_pts = sample_near_points(rng, plan.near_far_training_points)
    far_theta, far_dist = sample_far_points(rng, plan.near_far_training_points)
    # Training placements are random; one the reader cannot power simply gives no reads and is left out.
    packets = plan.near_far_training_packets
    h_train_near = ccc.apply(measure(near_position_m(near_pts[:, 0], near_pts[:, 1]), skip_silent=True,
                                     packets=packets))
    h_train_far = ccc.apply(measure(far_position_m(far_theta, far_dist), skip_silent=True, packets=packets))
    rule = choose_rule([nrp.similarity(h) for h in h_train_near], [nrp.similarity(h) for h in h_train_far])

    metadata = CalibrationMetadata(
        array_name=array.name,
        array_sha256=array.sha256,
        frequency_hz=array.frequency_hz,
        n_elements=array.count,
        packets=plan.packets,
        created_utc=datetime.now(UTC).isoformat(timespec="seconds"),
        software_version=__version__,
        scene=scene,
        method=method,
    )
    return Calibration(metadata, ccc, cim_far, cim_near, rule)

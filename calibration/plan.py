"""Where the tag goes during the calibration (POLO III-C, III-D2, Fig. 9, Fig. 11), in the order a person walks.

The plan is fixed by its parameters alone: the CCC reference, a monotone sweep of the far arc, a serpentine
over the near grid (each placement next to the previous one), and the near/far training placements on a
regular layout a person with a tag on a pole can reproduce.

With several reader channels (``channels_hz``, beyond the paper's one), the CCC reference and every far
placement are measured on each channel before the tag moves on (one placement per position and channel, so a
journal resumes at the very channel it stopped on); the near grid and the training stay on the plan's own
channel ``frequency_hz`` (the near grid on every channel too with ``near_on_channels``).
"""

from __future__ import annotations

import csv
import dataclasses
import io
from dataclasses import dataclass

import numpy as np

from polo.array import ArrayDefinition, paper_to_world
from polo.errors import CalibrationError

STEPS = ("ccc", "far", "near", "nearfar")


@dataclass(frozen=True)
class CalibrationPlan:
    """The calibration's parameters. Defaults follow POLO III-C and III-D2 (Fig. 9, Fig. 11)."""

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
    # Near/far training: a square lattice over the near area 0.4-1 m from the array centre, offset by half a
    # reference cell so that no training point sits on a reference point, and a polar grid over the far range
    # the localizers serve (2-6 m, +-70 deg).
    near_far_near_step_m: float = 0.10
    near_far_near_min_m: float = 0.4
    near_far_near_max_m: float = 1.0
    near_far_far_theta_max_deg: float = 70.0
    near_far_far_theta_step_deg: float = 10.0
    near_far_far_distances_m: tuple[float, ...] = (2.0, 3.0, 4.0, 5.0, 6.0)
    # The near/far rule judges operating snapshots, so it is trained on snapshots of the same quality.
    near_far_training_packets: int = 8
    frequency_hz: float | None = None  # the reader's channel; None: the array definition's frequency
    # The channels a hopping reader visits (increasing); the CCC and the far arc are measured on each. Empty: one
    # channel. When given, ``frequency_hz`` must be one of them (the near grid's and the training's channel).
    channels_hz: tuple[float, ...] = ()
    # The near grid on every channel too (its coupling changes over a band as the far arc's does); False: on
    # ``frequency_hz`` only.
    near_on_channels: bool = False

    def __post_init__(self) -> None:
        ch = np.asarray(self.channels_hz, dtype=float)
        if ch.size == 0:
            if self.near_on_channels:
                raise CalibrationError("the near grid on every channel needs the channels (--channels)")
            return
        if np.any(np.diff(ch) <= 0) or not np.all((ch >= 1e8) & (ch <= 6e9)):
            raise CalibrationError("the calibration channels must be distinct carriers of 100 MHz..6 GHz in "
                                   "increasing order; give them as a list of MHz or a plan of hw/regions.toml")
        if self.frequency_hz is None or float(self.frequency_hz) not in self.channels_hz:
            raise CalibrationError(f"the near grid's channel {self.frequency_hz} is not one of the calibration "
                                   "channels; pick --channel-mhz among --channels")

    @property
    def far_channels_hz(self) -> tuple[float | None, ...]:
        """The channel of each CCC and far placement at one position (None: the one channel of the plan)."""
        return tuple(self.channels_hz) if self.channels_hz else (None,)

    @property
    def near_channel_hz(self) -> float | None:
        """The channel the training (and, without ``near_on_channels``, the near grid) is measured on (None: the
        one channel of the plan)."""
        return self.frequency_hz if self.channels_hz else None

    @property
    def near_channels_hz(self) -> tuple[float | None, ...]:
        """The channel of each near placement at one position."""
        return self.far_channels_hz if self.near_on_channels else (self.near_channel_hz,)

    def far_theta_rad(self) -> np.ndarray:
        n = int(round((self.far_theta_max_deg - self.far_theta_min_deg) / self.far_theta_step_deg)) + 1
        return np.deg2rad(np.linspace(self.far_theta_min_deg, self.far_theta_max_deg, n))

    def near_axes_m(self) -> tuple[np.ndarray, np.ndarray]:
        nx = int(round(self.near_x_max_m / self.near_step_m)) + 1
        ny = int(round(2 * self.near_y_half_m / self.near_step_m)) + 1
        return np.linspace(0.0, self.near_x_max_m, nx), np.linspace(-self.near_y_half_m, self.near_y_half_m, ny)

    def near_valid(self) -> np.ndarray:
        """(Gx, Gy) mask of the reference points that are measured."""
        xs, ys = self.near_axes_m()
        return np.repeat((xs >= self.near_min_x_m - 1e-9)[:, None], ys.size, axis=1)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["near_far_far_distances_m"] = list(self.near_far_far_distances_m)
        d["channels_hz"] = list(self.channels_hz)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> CalibrationPlan:
        d = dict(d)
        d["near_far_far_distances_m"] = tuple(d["near_far_far_distances_m"])
        d["channels_hz"] = tuple(float(f) for f in d.get("channels_hz", ()))  # journals before channels: one
        return cls(**d)


@dataclass(frozen=True)
class Placement:
    """One position of the tag: ``step`` is one of STEPS; ``role`` says which range a near/far training
    placement stands for ("near", "far"), empty otherwise; ``grid`` indexes the model it feeds: (l,) on the
    far arc, (ix, iy) on the near grid; ``channel_hz`` is the reader channel it is measured on (None: the plan
    has one channel)."""

    index: int
    step: str
    role: str
    position_m: tuple[float, float, float]
    packets: int
    theta_deg: float | None = None
    distance_m: float | None = None
    near_x_m: float | None = None
    near_y_m: float | None = None
    grid: tuple[int, ...] = ()
    channel_hz: float | None = None

    @property
    def position(self) -> np.ndarray:
        return np.array(self.position_m)

    def describe(self) -> str:
        """Where to put the tag, in the operator's words and the paper's frames (degrees, metres)."""
        on = "" if self.channel_hz is None else f", channel {self.channel_hz / 1e6:.3f} MHz"
        if self.theta_deg is not None:
            return f"θ = {self.theta_deg:+.1f}°, {self.distance_m:.2f} m from the array centre{on}"
        return f"x = {self.near_x_m:.3f} m out from the array, y = {self.near_y_m:+.3f} m along it{on}"


def far_position_m(theta_rad: np.ndarray, distance_m: np.ndarray | float) -> np.ndarray:
    """World positions (..., 3) of objects at direction theta and distance L from the array centre."""
    theta = np.asarray(theta_rad, dtype=float)
    dist = np.broadcast_to(np.asarray(distance_m, dtype=float), theta.shape)
    return np.stack([dist * np.sin(theta), dist * np.cos(theta), np.zeros_like(theta)], axis=-1)


def near_position_m(x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
    """World positions (..., 3) of paper-frame near-range points."""
    xy = paper_to_world(x_m, y_m)
    return np.concatenate([xy, np.zeros(xy.shape[:-1] + (1,))], axis=-1)


def _far(index: int, step: str, role: str, theta_deg: float, distance_m: float, packets: int,
         grid: tuple[int, ...] = (), channel_hz: float | None = None) -> Placement:
    pos = far_position_m(np.deg2rad(theta_deg), distance_m)
    return Placement(index, step, role, (float(pos[0]), float(pos[1]), 0.0), packets, float(theta_deg),
                     float(distance_m), grid=grid, channel_hz=channel_hz)


def _near(index: int, step: str, role: str, x_m: float, y_m: float, packets: int,
          grid: tuple[int, ...] = (), channel_hz: float | None = None) -> Placement:
    pos = near_position_m(np.asarray(x_m), np.asarray(y_m))
    return Placement(index, step, role, (float(pos[0]), float(pos[1]), 0.0), packets, near_x_m=float(x_m),
                     near_y_m=float(y_m), grid=grid, channel_hz=channel_hz)


def serpentine(rows: int, cols: int) -> list[tuple[int, int]]:
    """(row, col) pairs row by row, every other row backwards: each one next to the one before."""
    return [(r, c if r % 2 == 0 else cols - 1 - c) for r in range(rows) for c in range(cols)]


def near_far_training_points(plan: CalibrationPlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reproducible near/far training layout: paper-frame near points (K, 2) in walking order, and far
    directions (rad) and distances (m), ring by ring with the sweep direction alternating."""
    half = plan.near_step_m / 2.0
    step = plan.near_far_near_step_m
    xs = np.arange(plan.near_min_x_m + half, plan.near_far_near_max_m, step)
    ys = np.arange(-plan.near_y_half_m + half, plan.near_y_half_m, step)
    near = []
    for i, j in serpentine(xs.size, ys.size):
        r = np.hypot(xs[i], ys[j])
        if plan.near_far_near_min_m - 1e-9 <= r <= plan.near_far_near_max_m + 1e-9:
            near.append((xs[i], ys[j]))
    t_max, t_step = plan.near_far_far_theta_max_deg, plan.near_far_far_theta_step_deg
    thetas = np.deg2rad(np.linspace(-t_max, t_max, int(round(2 * t_max / t_step)) + 1))
    dists = np.asarray(plan.near_far_far_distances_m, dtype=float)
    order = serpentine(dists.size, thetas.size)
    return (np.array(near).reshape(-1, 2), np.array([thetas[c] for _, c in order]),
            np.array([dists[r] for r, _ in order]))


def make_plan(plan: CalibrationPlan) -> list[Placement]:
    """Every placement of the calibration, in measuring order: CCC, far arc, near grid, near/far training;
    the CCC and each far direction once per channel, one after the other."""
    channels = plan.far_channels_hz
    out: list[Placement] = [_far(c, "ccc", "", 0.0, plan.ccc_distance_m, plan.packets, channel_hz=f)
                            for c, f in enumerate(channels)]
    for k, theta in enumerate(np.rad2deg(plan.far_theta_rad())):
        for f in channels:
            out.append(_far(len(out), "far", "", float(theta), plan.far_distance_m, plan.packets, (k,), f))
    xs, ys = plan.near_axes_m()
    valid = plan.near_valid()
    near_f = plan.near_channel_hz
    for ix, iy in serpentine(xs.size, ys.size):
        if valid[ix, iy]:
            for f in plan.near_channels_hz:
                out.append(_near(len(out), "near", "", float(xs[ix]), float(ys[iy]), plan.packets, (ix, iy), f))
    near_pts, far_theta, far_dist = near_far_training_points(plan)
    packets = plan.near_far_training_packets
    for x, y in near_pts:
        out.append(_near(len(out), "nearfar", "near", float(x), float(y), packets, channel_hz=near_f))
    for theta, dist in zip(np.rad2deg(far_theta), far_dist, strict=True):
        out.append(_far(len(out), "nearfar", "far", float(theta), float(dist), packets, channel_hz=near_f))
    return out


CSV_FIELDS = ("index", "step", "role", "x_m", "y_m", "z_m", "theta_deg", "distance_m", "near_x_m", "near_y_m",
              "packets", "channel_mhz")


def plan_csv(placements: list[Placement]) -> str:
    """The plan as CSV: world position (x along the array, y broadside), and the paper's coordinates."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_FIELDS)

    def fmt(v: float | None) -> str:
        return "" if v is None else f"{v:.4f}"

    for p in placements:
        writer.writerow([p.index, p.step, p.role, *(f"{v:.4f}" for v in p.position_m), fmt(p.theta_deg),
                         fmt(p.distance_m), fmt(p.near_x_m), fmt(p.near_y_m), p.packets,
                         "" if p.channel_hz is None else f"{p.channel_hz / 1e6:.4f}"])
    return buffer.getvalue()


def channel_frequency_hz(plan: CalibrationPlan, array: ArrayDefinition) -> float:
    return array.frequency_hz if plan.frequency_hz is None else float(plan.frequency_hz)


def resolve_channels(spec: str, near_channel_mhz: float | None, array: ArrayDefinition) -> tuple[tuple[float, ...],
                                                                                                 float]:
    """``--channels``: a plan key of ``hw/regions.toml`` (``fcc``) or a comma-separated list of MHz, as the
    increasing channels (Hz) and the near grid's channel: ``near_channel_mhz`` if given, else the channel
    nearest the array's design frequency."""
    from polo.sdr.gen2.regions import channel_plans

    plans = channel_plans()
    if spec in plans:
        channels = np.asarray(plans[spec].centres_hz, dtype=float)
    else:
        try:
            channels = np.array([float(v) * 1e6 for v in spec.split(",") if v.strip()])
        except ValueError:
            raise CalibrationError(f"--channels {spec!r} is neither a channel plan ({', '.join(sorted(plans))}) "
                                   "nor a comma-separated list of MHz such as 915.25,920.25") from None
        if channels.size == 0:
            raise CalibrationError("--channels is empty; give a channel plan such as fcc or a list of MHz")
        channels = np.unique(channels)
    if near_channel_mhz is not None:
        near = float(near_channel_mhz) * 1e6
        match = np.flatnonzero(np.abs(channels - near) < 1.0)
        if match.size == 0:
            raise CalibrationError(f"--channel-mhz {near_channel_mhz:g} is not one of the --channels; pick one "
                                   "of them for the near grid")
        near = float(channels[match[0]])
    else:
        near = float(channels[int(np.argmin(np.abs(channels - array.frequency_hz)))])
    return tuple(float(f) for f in channels), near

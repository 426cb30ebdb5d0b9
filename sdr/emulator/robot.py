"""The robot's motion in the emulator: scenes are defined around the array, so moving the robot moves the
world the other way. Translation only: the array keeps its heading (a holonomic base, or the array on a turret
held to the base's heading), so the true heading is always 0 and `scene_seen_from` only shifts the world.

`EmulatedRobot` drives the array centre (the robot's reference point) by commands, on a trapezoidal speed
profile (`Drive`: accelerate, cruise, brake), stopping short of the scene's walls, and reports wheel odometry
with the errors of a real base: a per-run scale error, Gaussian per-step noise, and a heading that drifts
although the robot never turns (wheel slip on a holonomic base integrates into the believed heading). The
believed heading turns every bearing the robot converts to the world and every displacement it integrates.
Only the evaluation reads the true pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from polo.errors import PoloError
from polo.sdr.emulator.nec import WireDipole
from polo.sdr.emulator.scene import Body, Scene


@dataclass(frozen=True)
class RobotBody:
    """The robot's metal front face behind the array, as a grid of vertical wires in the MoM model.

    The locator is used mounted: the array and the receiver's antenna on a support in front of the robot's body
    (a sheet-metal chassis). For the z-polarised fields of the scene a grid of parallel z-wires spaced well below
    lambda / 2 is a conducting sheet; the wire radius follows the equal-area rule (radius = spacing / 2 pi:
    A. C. Ludwig, "Wire grid modeling of surfaces", IEEE TAP 35(9), 1987), so 5 cm spacing gives 8 mm wires.
    Defaults: a face 0.9 m wide (the array's support), from 5 cm above the floor to 0.25 m above the array,
    0.15 m behind the array plane (5 cm behind the receiver's antenna, the depth of the support). Placed 0.20 m
    behind, the body's standing wave puts one element's channel 32 dB below the median at theta = -28 deg outdoors
    and the calibration procedure stops there (element SNR < 10 dB); 0.15 m keeps every element within 17 dB.
    Horizontal currents on the real sheet (excited by the little cross-polarised field) and the floor's image of
    the body are left out.
    """

    offset_y_m: float = -0.15
    width_m: float = 0.9
    bottom_z_m: float = -0.45
    top_z_m: float = 0.25
    spacing_m: float = 0.05
    segment_m: float = 0.04

    def wires(self) -> tuple[WireDipole, ...]:
        count = int(round(self.width_m / self.spacing_m)) + 1
        xs = np.linspace(-self.width_m / 2, self.width_m / 2, count)
        height = self.top_z_m - self.bottom_z_m
        segments = max(int(round(height / self.segment_m)), 1)
        zc = (self.top_z_m + self.bottom_z_m) / 2
        radius = self.spacing_m / (2 * np.pi)
        return tuple(WireDipole((float(x), self.offset_y_m, zc), height, radius, segments) for x in xs)


def _shift(point: tuple[float, float, float], offset: np.ndarray) -> tuple[float, float, float]:
    p = np.asarray(point, dtype=float) - offset
    return (float(p[0]), float(p[1]), float(p[2]))


def scene_seen_from(scene: Scene, robot_xy_m: np.ndarray) -> Scene:
    """The scene in the frame of an array that has moved by ``robot_xy_m`` (world x, y) from the origin."""
    offset = np.array([robot_xy_m[0], robot_xy_m[1], 0.0])
    (x0, x1), (y0, y1) = scene.bounds_m
    return replace(
        scene,
        walls=tuple(replace(w, point_m=_shift(w.point_m, offset)) for w in scene.walls),
        scatterers=tuple(replace(b, center_m=_shift(b.center_m, offset)) for b in scene.scatterers),
        people=tuple(replace(p, start_m=_shift(p.start_m, offset)) for p in scene.people),
        blocker=None if scene.blocker is None else replace(
            scene.blocker, anchor_m=(scene.blocker.anchor_m[0] - offset[0], scene.blocker.anchor_m[1] - offset[1])),
        bounds_m=((x0 - offset[0], x1 - offset[0]), (y0 - offset[1], y1 - offset[1])),
    )


BOUNDARY_M = 1e-9  # far below a drive's 5 cm integration step, far above the rounding of the poses it sums


def _entry_m(body: Body, start_xy_m: np.ndarray, u: np.ndarray, margins_m: np.ndarray) -> float:
    """Distance along the unit ray u from start to the body's footprint grown by the robot's (world x, y margins,
    `RobotConfig.margins_m`) (inf: never); the slab test on the axes of both rectangles, the body's and the world's
    (the robot's: its heading is truly 0), each slab the sum of the two rectangles' extents along its axis. By the
    separating axis theorem two rectangles overlap only if their extents overlap on each of these four axes
    (S. Gottschalk, M. C. Lin, D. Manocha, "OBBTree", SIGGRAPH 1996), so the four slabs cut out the grown footprint
    exactly, also for a turned body (the body's two slabs alone held the robot up to 0.45 m off the corners of a
    turned nlos screen). A start already inside does not block (it may drive out). A robot the body stopped stands
    on the boundary: within ``BOUNDARY_M`` of it, it is outside and its entry distance 0, so that rounding never
    lets its next move through (it did: after a stop, the next move towards the nlos screen went through it)."""
    front = np.array([np.sin(body.facing_rad), np.cos(body.facing_rad)])
    body_axes = np.array([front, [front[1], -front[0]]])
    axes = np.vstack([body_axes, np.eye(2)])
    half = np.abs(axes @ body_axes.T) @ np.array([body.depth_m / 2, body.width_m / 2]) + np.abs(axes) @ margins_m
    rel = axes @ (start_xy_m - np.asarray(body.center_m[:2]))
    dirs = axes @ u
    if np.all(np.abs(rel) < half - BOUNDARY_M):
        return np.inf
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - rel) / dirs, (half - rel) / dirs
    t_in = np.where(np.abs(dirs) > 1e-12, np.minimum(t1, t2), np.where(np.abs(rel) < half, -np.inf, np.inf))
    t_out = np.where(np.abs(dirs) > 1e-12, np.maximum(t1, t2), np.where(np.abs(rel) < half, np.inf, -np.inf))
    enter, leave = float(t_in.max()), float(t_out.min())
    return max(enter, 0.0) if enter <= leave + BOUNDARY_M and enter >= -BOUNDARY_M else np.inf


@dataclass(frozen=True)
class RobotConfig:
    """Motion and odometry error of the emulated base.

    Speed: 0.4 m/s, the cruise speed of indoor service bases (TurtleBot 2 0.7 m/s max, Pioneer 3-DX 1.2 m/s
    max, both run at 0.3-0.5 m/s among people and furniture). Acceleration (and braking): 1.0 m/s^2, the
    TurtleBot 2's navigation limit (``acc_lim_x: 1.0``, "maximum is theoretically 2.0", in turtlebot_navigation's
    ``dwa_local_planner_params.yaml`` for the Kobuki base); a drive reaches cruise after 0.2 s and 8 cm.
    Scale error: wheel-diameter and wheelbase uncertainty make systematic odometry errors of 1-5 % of the
    distance travelled on uncalibrated bases (Borenstein & Feng, UMBmark, IEEE T-RA 12(6), 1996); 2 % std
    per run here, drawn once. Random part: wheel slip and floor roughness, independent per step, a 1 cm/sqrt(m)
    random walk in position. Heading: a systematic rate (std 1 deg per metre, the order UMBmark reports for
    uncalibrated bases, a few degrees over a 4 m square) plus a 0.5 deg/sqrt(m) random walk.
    Footprint: the array's support (`RobotBody`, 0.9 m wide) is the robot's widest part and its front face, so
    the robot keeps ``clearance_m`` from every wall and body with the support's ends across its heading and with
    the array plane along it (`margins_m`): with the centre alone kept clear, the ends of the array went 0.3 m
    into a corridor's side wall. The body behind the support does not collide.
    """

    speed_m_s: float = 0.4
    accel_m_s2: float = 1.0
    scale_std: float = 0.02
    step_noise_m_per_sqrt_m: float = 0.01
    heading_rate_std_rad_per_m: float = float(np.deg2rad(1.0))
    heading_walk_rad_per_sqrt_m: float = float(np.deg2rad(0.5))
    clearance_m: float = 0.15
    half_width_m: float = RobotBody().width_m / 2
    integration_step_m: float = 0.05

    def margins_m(self) -> np.ndarray:
        """How far the array centre stays from a wall or body, world x (across the heading, which is truly 0) and
        y (along it)."""
        return np.array([self.half_width_m + self.clearance_m, self.clearance_m])


@dataclass(frozen=True)
class Drive:
    """One straight drive of the robot (the array centre, world x, y): from ``start_xy_m`` at stream time
    ``start_s`` to ``end_xy_m`` on a trapezoidal speed profile, accelerating at ``accel_m_s2`` up to
    ``speed_m_s``, cruising, and braking at the same rate to a stop (a triangle when the drive is too short to
    reach cruise)."""

    start_s: float
    start_xy_m: tuple[float, float]
    end_xy_m: tuple[float, float]
    speed_m_s: float = RobotConfig.speed_m_s
    accel_m_s2: float = RobotConfig.accel_m_s2

    def __post_init__(self) -> None:
        if not (self.speed_m_s > 0 and self.accel_m_s2 > 0):
            raise PoloError(f"a drive needs a positive speed and acceleration, got {self.speed_m_s} m/s and "
                            f"{self.accel_m_s2} m/s^2")

    @property
    def length_m(self) -> float:
        return float(np.hypot(self.end_xy_m[0] - self.start_xy_m[0], self.end_xy_m[1] - self.start_xy_m[1]))

    @property
    def _peak_m_s(self) -> float:
        return min(self.speed_m_s, float(np.sqrt(self.accel_m_s2 * self.length_m)))

    @property
    def duration_s(self) -> float:
        v, a = self._peak_m_s, self.accel_m_s2
        return 0.0 if v <= 0 else self.length_m / v + v / a

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def distance_m(self, time_s: np.ndarray) -> np.ndarray:
        """Distance driven (m) at stream times ``time_s``: 0 before the start, the length after the end."""
        v, a, length = self._peak_m_s, self.accel_m_s2, self.length_m
        t = np.clip(np.asarray(time_s, dtype=float) - self.start_s, 0.0, self.duration_s)
        ramp = v / a
        rising = 0.5 * a * np.minimum(t, ramp) ** 2
        cruise = v * np.clip(t - ramp, 0.0, None)
        braking = np.clip(t - (self.duration_s - ramp), 0.0, None)
        return np.minimum(rising + cruise - 0.5 * a * braking**2, length)

    def xy_m(self, time_s: np.ndarray) -> np.ndarray:
        """The robot's position (T, 2) at stream times ``time_s`` (T,)."""
        start, end = np.asarray(self.start_xy_m, dtype=float), np.asarray(self.end_xy_m, dtype=float)
        length = self.length_m
        frac = self.distance_m(time_s) / length if length > 0 else np.zeros(np.shape(time_s))
        return start + np.asarray(frac)[..., None] * (end - start)


@dataclass(frozen=True)
class Odometry:
    """What the base reports: believed pose of the array centre and its covariance from the error model."""

    xy_m: np.ndarray          # (2,) world x, y
    heading_rad: float        # believed heading (world bearing of broadside); truly 0
    cov_m2: np.ndarray        # (2, 2)
    heading_std_rad: float
    travelled_m: float


@dataclass(frozen=True)
class Move:
    """One executed command: how far the robot really went (less if a wall stopped it) and how long it took."""

    distance_m: float
    duration_s: float
    blocked: bool


@dataclass
class EmulatedRobot:
    """A robot in ``scene`` starting at the origin; ``rng`` draws its odometry errors. ``obstacles``: bodies it
    must not drive through besides the scene's furniture (the nlos screen in front of the tag of a trial,
    `Scene.obstacles_for`: the evaluation knows the object, the controller never sees them)."""

    scene: Scene
    rng: np.random.Generator
    config: RobotConfig = RobotConfig()
    obstacles: tuple[Body, ...] = ()
    true_xy_m: np.ndarray = field(default_factory=lambda: np.zeros(2))
    _odo_xy: np.ndarray = field(default_factory=lambda: np.zeros(2))
    _odo_heading: float = 0.0
    _travelled: float = 0.0
    _displacement_var: float = 0.0
    _scale: float = field(init=False)
    _heading_rate: float = field(init=False)

    def __post_init__(self) -> None:
        if not self.scene.inside(self.true_xy_m):
            raise PoloError("the robot must start inside the scene")
        self._scale = float(self.rng.normal(0.0, self.config.scale_std))
        self._heading_rate = float(self.rng.normal(0.0, self.config.heading_rate_std_rad_per_m))

    def view(self) -> Scene:
        """The scene as the array sees it from where the robot truly is."""
        return scene_seen_from(self.scene, self.true_xy_m)

    def reach_m(self, direction_rad: float) -> float:
        """How far the robot can go along a true-frame bearing before the clearance to a wall or to a piece of
        furniture (a scene body's footprint) or an obstacle stops it."""
        u = np.array([np.sin(direction_rad), np.cos(direction_rad)])
        margins = self.config.margins_m()
        limit = np.inf
        for axis, (lo, hi) in enumerate(self.scene.bounds_m):
            if u[axis] > 1e-12:
                limit = min(limit, (hi - margins[axis] - self.true_xy_m[axis]) / u[axis])
            elif u[axis] < -1e-12:
                limit = min(limit, (lo + margins[axis] - self.true_xy_m[axis]) / u[axis])
        for body in self.scene.scatterers + self.obstacles:
            limit = min(limit, _entry_m(body, self.true_xy_m, u, margins))
        return max(float(limit), 0.0)

    def drive(self, body_direction_rad: float, distance_m: float) -> Move:
        """Drive ``distance_m`` along ``body_direction_rad`` (bearing in the robot's frame, from broadside
        towards +x); the true heading is 0, so this is also the true world bearing."""
        if distance_m < 0:
            raise PoloError(f"a move must be forward along its direction, got {distance_m} m")
        reach = self.reach_m(body_direction_rad)
        go = min(distance_m, reach)
        u = np.array([np.sin(body_direction_rad), np.cos(body_direction_rad)])
        cfg = self.config
        steps = int(np.ceil(go / cfg.integration_step_m)) if go > 0 else 0
        for _ in range(steps):
            d = go / steps
            self.true_xy_m = self.true_xy_m + d * u
            c, s = np.cos(self._odo_heading), np.sin(self._odo_heading)
            believed = (1.0 + self._scale) * d * np.array([c * u[0] + s * u[1], -s * u[0] + c * u[1]])
            self._odo_xy = self._odo_xy + believed + cfg.step_noise_m_per_sqrt_m * np.sqrt(d) * self.rng.normal(size=2)
            self._odo_heading += self._heading_rate * d + cfg.heading_walk_rad_per_sqrt_m * np.sqrt(d) * float(
                self.rng.normal())
            self._travelled += d
            self._displacement_var += cfg.step_noise_m_per_sqrt_m**2 * d
        duration = Drive(0.0, (0.0, 0.0), (float(go), 0.0), cfg.speed_m_s, cfg.accel_m_s2).duration_s
        return Move(float(go), duration, bool(go < distance_m - 1e-9))

    def odometry(self) -> Odometry:
        """The believed pose with the covariance the error model implies (scale and heading errors act on the
        displacement from the start, the random walk on the distance travelled)."""
        cfg = self.config
        s = self._travelled
        heading_var = (cfg.heading_rate_std_rad_per_m * s) ** 2 + cfg.heading_walk_rad_per_sqrt_m**2 * s
        d = self._odo_xy
        across = np.array([d[1], -d[0]])
        cov = cfg.scale_std**2 * np.outer(d, d) + heading_var * np.outer(across, across) \
            + self._displacement_var * np.eye(2)
        return Odometry(self._odo_xy.copy(), float(self._odo_heading), cov, float(np.sqrt(heading_var)), float(s))

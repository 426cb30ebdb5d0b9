"""The robot's approach to an object (POLO III-E3, III-G, Fig. 3 and Fig. 24), and its scenario runner on
the emulator.

`ApproachController` turns each fix (from `Locator.locate`, live or emulated) and the robot's odometry into
the next move; it never sees where the object is. Far: it drives along the object's direction in steps,
weaving +-``weave_rad`` off it so the rays from successive poses cross (bearing-only range is unobservable
along a straight line), with a sideways detour when the fused covariance is still long along the bearing
(`ApproachController._detour`), and uses the fused position (`polo.localize.fusion`) once the rays pin it down, else
the single-shot bearing. Every path of every fix takes part: the paths' rays over the recent poses meet at
their static sources, the tag and its mirror images (POLO's NLOS paths), and the nearest source is the tag,
the direct path being the shortest (`ApproachController.nearest_source`). Until a source is pinned down the
bearing is the path recognised as LOS over the recent fixes (`polo.localize.losnlos.recognise_los`); while
only a reflection is seen it is followed (POLO Fig. 24) to its wall, where the robot is stopped, and from
there the next path is followed instead; a path that leads out of the tag's reach (no reply) is treated like one
a wall stopped, from the pose of the last reply, where the robot goes back, and a recognised path beyond
``follow_max_rad`` off broadside is followed only when no other is seen. Near (the locator's near/far decision, III-G,
or NRP fixes that agree from two poses): NRP's position, paper frame converted to the world (x = y_paper, y = x_paper),
brings the robot towards a probe point ``probe_m`` in front of the object, centred on it; from ``look_span_m``
before it the robot takes ``near_looks`` looks on its way there (zig-zagging ``look_lateral_m`` across the line),
fuses their NRP fixes over the poses, mapped by odometry (`polo.localize.diversity.NearFusion`: a look's multipath
bias depends on its pose, their geometric median much less), drives to ``close_m`` in front of the fused position
for ``close_looks`` closing looks (there the direct path dominates the wall's image, `ApproachController._close`),
and drives blind (odometry) to ``standoff_m`` in front of the closing looks' fused position and stops.

"Reached": the array centre (the robot's reference point) within 10 cm of the tag in the plane, with the tag
in front of the array line (the robot did not run through it). `evaluate_approach` is the only code that
compares with the truth.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from polo.array import ArrayDefinition, load_array
from polo.calibration.model import Calibration
from polo.errors import PoloError
from polo.evaluation import EvaluationSetup, channel_meter, place_far_objects, prepare
from polo.localize.diversity import Look, NearFusion
from polo.localize.doa import DirectionFix
from polo.localize.fusion import (
    Bearing,
    FusedPosition,
    FusionConfig,
    PathBearings,
    SourceConfig,
    fuse_bearings,
    path_sources,
    wrap_rad,
)
from polo.localize.locator import Fix, Locator
from polo.localize.losnlos import recognise_los
from polo.localize.nrp import LocationFix
from polo.localize.uncertainty import direction_core_std_rad, location_cov_m2
from polo.sdr.emulator.physics import MIN_SOURCE_DISTANCE_M
from polo.sdr.emulator.robot import EmulatedRobot, RobotConfig
from polo.sdr.snapshot import ChannelSnapshot

REACHED_M = 0.10
FAR_RANGE_M = 2.0  # the far-range accuracy figures count poses at least this far from the object (POLO: 2-6 m)


class OdometryPose(Protocol):
    """What the controller needs from the base's odometry (world = the odometry frame)."""

    @property
    def xy_m(self) -> np.ndarray: ...  # (2,) array centre

    @property
    def heading_rad(self) -> float: ...  # world bearing of the array's broadside

    @property
    def cov_m2(self) -> np.ndarray: ...  # (2, 2)

    @property
    def heading_std_rad(self) -> float: ...


def _rotation(heading_rad: float) -> np.ndarray:
    """Body -> world for bearings measured from +y towards +x: world bearing = body bearing + heading."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    return np.array([[c, s], [-s, c]])


def sidestep_length_m(robot: RobotConfig, obstacle_width_m: float = 1.0, spare_m: float = 0.05) -> float:
    """The sideways move that takes the robot, held centred on an obstacle, past its side: half the obstacle
    (default a 1000 x 500 mm storage cupboard's front, the common catalogue size) plus the robot's margin across
    its heading (half its widest part and its clearance, as in `RobotConfig.margins_m`), ``spare_m`` to spare."""
    return obstacle_width_m / 2 + robot.half_width_m + robot.clearance_m + spare_m


def pass_length_m(robot: RobotConfig, obstacle_depth_m: float = 0.5, spare_m: float = 0.05) -> float:
    """The move along the bearing, after a sidestep, that takes the robot past the obstacle that held it: from
    its clearance in front of the obstacle's face through the obstacle's depth (default a 1000 x 500 mm storage
    cupboard's, the common catalogue size) to its clearance behind it (`RobotConfig.margins_m` along the heading),
    ``spare_m`` to spare; the sidestep's backing-off (`ApproachConfig.sidestep_back_rad`) comes on top."""
    return obstacle_depth_m + 2 * robot.clearance_m + spare_m


@dataclass(frozen=True)
class ApproachConfig:
    """Controller parameters (metres, radians).

    ``far_step_m``: far-range move between fixes while the range is unknown, short enough that an object
    the near/far decision missed still lands inside NRP's model (0.1-1 m) at some pose; with a fused range
    the step is range - ``handover_m``, within [``min_step_m``, ``far_step_max_m``]. ``weave_rad``:
    offset of far moves from the bearing while the fused position is not yet usable, its side switched every
    ``weave_period`` far moves and whenever a move was blocked (a wall): the rays need a sideways baseline
    (bearing-only range along a straight line is unobservable); it costs 1 - cos(weave) of path, 6 % at 20 deg.
    Beyond ``steep_rad`` off broadside the weave goes outwards, bringing the object in front of the array.
    Once the fused position is usable the robot heads for the hand-over point ``handover_m`` in front of it.
    ``fused_max_relative_std``: the fused position steers only when its major-axis std is below this share of
    its range (early bearing-only fits are biased short). ``cap_step_by_fused``: while the fused position is
    observable but not tight enough to steer by, the weave step is still cut to its range - ``handover_m``
    (at least ``min_step_m``): measured, without it the robot sometimes drove a full step through an object
    0.4-0.5 m ahead that the near/far decision had not flagged. ``los_window``: recent far fixes over which the LOS
    path is recognised; ``fusion_window``: recent bearings fused (old ones carry the most odometry drift).
    Near: ``nrp_min_peak`` / ``nrp_sure_peak`` / ``nrp_bearing_gate_rad``: an NRP fix on a snapshot the
    near/far rule called far is taken as near only with a clean spectrum peak and, below the sure peak, a
    bearing matching SSDE's (measured on seed 1: NRP's peak is 0.98-1.00 for tags 0.2-0.5 m away, 0.86-0.98
    for tags 2-4 m away); ``nrp_consistent_peak`` / ``nrp_consistent_gate_m`` / ``nrp_consistent_move_m``: the
    other way in, NRP fixes that agree from two poses (`ApproachController._confirmed_near`);
    ``nrp_run_over_peak``: a far move that would run over NRP's fix goes to the probe point in front of it
    instead (`ApproachController._runs_over`, `ApproachController._probe_move`);
    ``near_gate_m``: successive near estimates (world frame) must agree this well, else the near hypothesis is
    dropped; ``probe_m``: where the near looks end in front of the tag, reached in moves of at most
    ``near_step_max_m``; the looks start once the tag is within ``look_span_m`` of range from the probe point
    (and ``look_span_m`` across), ``near_looks`` of them, evenly on the way to the probe point and ``look_lateral_m``
    to either side of it in turn, as `NearFusion` was measured (issue 11: 9 poses within 0.3 m towards the object,
    2.0-2.8 cm); ``close_m`` / ``close_looks``: the closing looks (`ApproachController._close`), 0 looks: none;
    ``standoff_m``: where the array centre stops in front of the tag. ``detour``: a lateral move
    when the fused covariance is long along the bearing (`ApproachController._detour` gives the ``detour_*``
    rules). ``wall_memory_m`` / ``wall_gate_rad``: a bearing a wall stopped, or that led out of the tag's reach
    (no reply), is not followed again within this distance of where it was taken. ``follow_max_rad``: a path
    recognised (not triangulated) beyond this angle off broadside is followed only when the latest fix has no
    path inside it (an NLOS path from a side wall, measured in the nlos scene, leads the robot along the wall
    and out of reach). ``look_misses``: no replies in a row during the near looks after which the robot goes
    on to the next look's pose (after the last, the looks taken are fused). ``stuck_moves`` / ``stuck_max_rad`` /
    ``sidestep_m``: after this many moves in a row within this angle of what they headed for that an obstacle
    stopped (`ApproachController._count_stuck`), a sideways move of this length (`ApproachController._sidestep`,
    `sidestep_length_m`): from the obstacle's centre line past half a 1 m wide cupboard's front (a common storage
    cupboard, 1000 x 500 mm) with the robot's own half-width (its widest part, the array's 0.9 m support) and its
    0.15 m clearance (`RobotConfig.margins_m`), 5 cm to spare: 1.15 m (0.7 m, derived for a point robot, left the
    support's ends behind the obstacle).
    ``source_support_slack``: of the static sources, the nearest is taken among those whose bearing count is within
    this of the best-supported (the plain nearest picked chance crossings of two or three bearings, 1.5 m away from a
    tag 5.4 m off).
    ``sidestep_back_rad``: the sidestep goes this far back from square to the bearing, so that it moves away from
    an obstacle face turned up to this angle from square to the bearing (measured in the nlos scene: square to the
    bearing, the sidestep ran into a screen turned 13-20 deg from it and did not move at all); its length is
    ``sidestep_m`` / cos of it, ``sidestep_m`` across. ``pass_m``: after the sidestep, the move along the bearing
    past the obstacle (`pass_length_m`, plus the sidestep's backing-off), before the robot turns in towards the
    tag (measured: turned in straight after the sidestep, the robot ran back into the screen's footprint, held
    1.9-2.1 m from the tag until the steps ran out); a pass the obstacle stops calls for the next sidestep at once.
    """

    far_step_m: float = 0.4
    far_step_max_m: float = 0.6
    handover_m: float = 0.7
    min_step_m: float = 0.15
    weave_rad: float = float(np.deg2rad(20.0))
    weave_period: int = 3
    steep_rad: float = float(np.deg2rad(25.0))
    fused_max_relative_std: float = 0.35
    los_window: int = 6
    fusion_window: int = 8
    nrp_min_peak: float = 0.95
    nrp_bearing_gate_rad: float = float(np.deg2rad(10.0))
    near_gate_m: float = 0.25
    nrp_sure_peak: float = 0.985
    nrp_consistent_peak: float = 0.8
    nrp_consistent_gate_m: float = 0.1
    nrp_consistent_move_m: float = 0.1
    nrp_run_over_peak: float = 0.7
    probe_m: float = 0.25
    near_step_max_m: float = 0.3
    look_span_m: float = 0.2
    near_looks: int = 9
    look_lateral_m: float = 0.03
    close_m: float = 0.12
    close_looks: int = 3
    standoff_m: float = 0.05
    cap_step_by_fused: bool = True
    detour: bool = True
    detour_alignment_rad: float = float(np.deg2rad(30.0))
    detour_relative_std: float = 0.15
    detour_elongation: float = 3.0
    detour_min_range_m: float = 1.5
    detour_spacing_m: float = 1.0
    detour_min_m: float = 0.2
    detour_max_m: float = 0.6
    wall_memory_m: float = 0.6
    wall_gate_rad: float = float(np.deg2rad(15.0))
    follow_max_rad: float = float(np.deg2rad(60.0))
    look_misses: int = 2
    stuck_moves: int = 2
    stuck_max_rad: float = float(np.deg2rad(45.0))
    sidestep_m: float = sidestep_length_m(RobotConfig())
    fusion: FusionConfig = FusionConfig()
    sources: SourceConfig = SourceConfig()
    source_support_slack: int = 1
    sidestep_back_rad: float = float(np.deg2rad(20.0))
    pass_m: float = pass_length_m(RobotConfig())


@dataclass(frozen=True)
class ApproachCommand:
    """The next move, in the odometry (world) frame: drive ``distance_m`` along world bearing ``direction_rad``
    (0 = measure again here). ``done``: make this move, then stop (the object is reached).
    ``phase``: "far", "near", "final" or "no-reply". ``estimate_m`` / ``estimate_cov_m2``: the object's current
    world estimate (fused far position or NRP), None while only a bearing is known; ``bearing_rad``: the far
    fix's world bearing used (the path recognised as LOS); ``fused``: the latest bearing fusion."""

    direction_rad: float
    distance_m: float
    done: bool
    phase: str
    estimate_m: np.ndarray | None = None
    estimate_cov_m2: np.ndarray | None = None
    bearing_rad: float | None = None
    fused: FusedPosition | None = None

    def body_direction_rad(self, heading_rad: float) -> float:
        """The move's bearing in the robot's own frame, for a base commanded in body coordinates."""
        return float(self.direction_rad - heading_rad)


@dataclass(frozen=True)
class NearLook:
    """One near look: the snapshot and the odometry pose it was taken at (world frame)."""

    snapshot: ChannelSnapshot
    xy_m: np.ndarray
    heading_rad: float
    cov_m2: np.ndarray


class ApproachController:
    """The approach, step by step; feed it every fix (None when the tag did not answer) with the snapshot it
    came from and the odometry pose it was measured at, then execute the returned command."""

    def __init__(self, locator: Locator, config: ApproachConfig = ApproachConfig()) -> None:
        self.locator = locator
        self.config = config
        self.far_fixes: list[DirectionFix] = []
        self.far_headings: list[float] = []
        self.bearings: list[Bearing] = []
        self.path_fixes: list[PathBearings] = []
        self.fused: FusedPosition | None = None
        self.near_m: np.ndarray | None = None
        self.near_cov_m2: np.ndarray | None = None
        self._weave = 1.0
        self._far_moves = 0
        self._last_bearing: float | None = None
        self._last_move: tuple[np.ndarray, float] | None = None  # (odometry xy, commanded distance)
        self._nrp_candidate: tuple[np.ndarray, np.ndarray] | None = None  # (world estimate, odometry xy)
        self._walls: list[tuple[np.ndarray, float]] = []  # (odometry xy, world bearing) of far moves a wall stopped
        self.looks: list[NearLook] = []
        self._look_targets: list[np.ndarray] | None = None  # world poses of the near looks still to take
        self._wall_beside = False  # a wall stopped one of the looks' moves
        self._round_start = 0  # index in `looks` of the first look of the round under way (the closing looks')
        self._near_fusion: NearFusion | None = None
        self._last_detour: np.ndarray | None = None  # odometry xy of the last lateral detour
        self.detours = 0
        self._near_from: np.ndarray | None = None  # odometry xy of the near estimate the next one confirms
        self._answered_xy: np.ndarray | None = None  # odometry xy of the last far fix
        self._misses = 0  # no replies in a row
        self._retreat = False  # going back to where the tag last answered (the path followed led out of reach)
        self._last_direction: float | None = None  # world bearing of the last move commanded
        self._stuck = 0  # moves in a row an obstacle stopped on the way to the tag (`_count_stuck`)
        self._side = 0.0  # the side `_sidestep` goes round obstacles by (0: none yet)
        self._sidestepped = False  # the last move was a sidestep
        self._last_aim: float | None = None  # world bearing of what the last move headed for (`_aim_rad`)
        self._pass_rad: float | None = None  # the bearing of the pass past an obstacle due after a sidestep
        self._passed = False  # the last move was that pass (`_around`)

    def update(self, fix: Fix | None, snapshot: ChannelSnapshot | None, odometry: OdometryPose) -> ApproachCommand:
        """One step: the fix of ``snapshot`` (from ``Locator.locate``) measured at ``odometry``.

        Near range is entered when the locator's near/far rule says so (POLO III-G), or when NRP on a snapshot
        the rule called far has a clean peak in its model whose bearing matches SSDE's (measured: the rule
        misses most objects closer than 0.4 m and, in the corridor, most at 0.5-0.8 m, where NRP is within
        1-5 cm); it is kept while successive NRP estimates agree (hysteresis), and dropped when they do not.
        """
        self._count_stuck(np.asarray(odometry.xy_m, dtype=float))
        self._sidestepped = False
        command = self._decide(fix, snapshot, odometry)
        self._last_move = (np.asarray(odometry.xy_m, dtype=float).copy(), command.distance_m)
        self._last_direction = command.direction_rad
        self._last_aim = self._aim_rad(command, np.asarray(odometry.xy_m, dtype=float))
        return command

    def _aim_rad(self, command: ApproachCommand, xy_m: np.ndarray) -> float | None:
        """The world bearing of what ``command`` heads for: the bearing followed, or for a move towards a near
        estimate (not a near look's) that estimate's bearing; None when neither (`_count_stuck` then takes the
        last bearing followed). Measured in the nlos scene (seed 5): NRP fixes behind the screen drove near moves
        into it, 58 deg off the last far bearing, that no rule counted, until the steps ran out."""
        if command.bearing_rad is not None:
            return command.bearing_rad
        if command.phase != "near" or self._look_targets is not None or command.estimate_m is None:
            return None
        goal = command.estimate_m - xy_m
        return float(np.arctan2(goal[0], goal[1]))

    def _count_stuck(self, xy_m: np.ndarray) -> None:
        """Count the moves in a row that an obstacle stopped short on the way to the tag (within ``stuck_max_rad``
        of what they headed for, `_aim_rad`), not those that a wall beside the robot stopped (sideways moves)."""
        aim = self._last_aim if self._last_aim is not None else self._last_bearing
        towards = (aim is not None and self._last_direction is not None
                   and abs(float(wrap_rad(self._last_direction - aim))) < self.config.stuck_max_rad)
        if self._sidestepped and self._blocked(xy_m):
            self._side = -self._side  # a wall on that side: go round the obstacle by the other
            self._pass_rad = None
        self._stuck = self._stuck + 1 if towards and self._blocked(xy_m) else 0

    def _decide(self, fix: Fix | None, snapshot: ChannelSnapshot | None, odometry: OdometryPose) -> ApproachCommand:
        self._misses = self._misses + 1 if fix is None or snapshot is None else 0
        if self._look_targets is None and self._stuck >= self.config.stuck_moves:
            # Before the no-reply rules too (measured, nlos seed 5: a tag shadowed by the screen had the robot push
            # into it along the last bearing, no reply after no reply, until the steps ran out).
            return self._sidestep(odometry)
        around = self._around(odometry, fix)
        if around is not None:
            return around
        if fix is None or snapshot is None:
            return self._no_reply(odometry)
        location = fix.location if fix.near and fix.location is not None else self.locator.nrp.estimate(snapshot)
        if self._look_targets is not None:
            command = self._look(location, snapshot, odometry)
            if command is not None:
                return command
        confirmed = self._confirmed_near(location, odometry)
        if confirmed or self._acceptable_near(location, fix):
            command = self._near(location, snapshot, odometry)
            if command is not None:
                return command
        direction = fix.direction if fix.direction is not None else self.locator.ssde.estimate(snapshot)
        command = self._far(direction, snapshot, odometry)
        if fix.near and self._runs_over(location, command, odometry):
            probe = self._probe_move(location, command, odometry)
            if probe.distance_m >= self.config.nrp_consistent_move_m:
                return probe
            # At the probe point already (measured: a tag whose peaks stayed below nrp_consistent_peak had the
            # robot creep there until the steps ran out): the near range, which confirms it from here.
            near = self._near(location, snapshot, odometry)
            return probe if near is None else near
        if self._nrp_candidate is not None and command.distance_m > self.config.min_step_m:
            # A near candidate awaits its confirmation: creep, so that the tag is not driven through meanwhile.
            command = replace(command, distance_m=self.config.min_step_m)
        return command

    def _confirmed_near(self, location: LocationFix, odo: OdometryPose) -> bool:
        """Whether NRP fixes below the clean-peak thresholds (multipath next to a wall lowers the peak while
        the position stays within a few cm, measured in the corridor: peaks 0.83-0.91 with 2-7 cm errors) pin
        the tag: two successive ones, at least ``nrp_consistent_peak``, inside NRP's model, agreeing in the world
        frame within ``nrp_consistent_gate_m`` although the robot moved ``nrp_consistent_move_m`` between them
        or was stopped by a wall (a far tag's NRP estimate moves with the robot)."""
        cfg = self.config
        xy = np.asarray(odo.xy_m, dtype=float)
        previous, self._nrp_candidate = self._nrp_candidate, None
        if "outside_near_model" in location.flags or location.peak < cfg.nrp_consistent_peak:
            return False
        world = xy + _rotation(float(odo.heading_rad)) @ location.array_xy_m
        self._nrp_candidate = (world, xy)
        if previous is None:
            return False
        moved = float(np.hypot(*(xy - previous[1])))
        return bool(np.hypot(*(world - previous[0])) < cfg.nrp_consistent_gate_m
                    and (moved >= cfg.nrp_consistent_move_m or self._blocked(xy)))

    def _sidestep(self, odo: OdometryPose) -> ApproachCommand:
        """Around an obstacle that stopped ``stuck_moves`` moves in a row towards the tag (an NLOS blocker, POLO
        Fig. 24: the direct path appears once the robot leaves its shadow): ``sidestep_m`` across the bearing the
        stopped moves headed for, backing off by ``sidestep_back_rad`` from square to it, on the weave's side the
        first time, then on the same side until a sidestep is blocked (a wall there); then the pass along that
        bearing (`_around`). A near estimate beyond the obstacle is dropped (measured in the nlos scene: NRP fixes
        0.4-0.6 m ahead of a robot held at the blocker, 1.7 m from the tag, kept it pushing into the blocker until
        the steps ran out)."""
        cfg = self.config
        aim = self._last_aim if self._last_aim is not None else self._last_bearing
        assert aim is not None
        self._stuck = 0
        self.near_m = self.near_cov_m2 = None
        self._nrp_candidate = None
        self._side = self._side or self._weave
        self._sidestepped = True
        self._pass_rad, self._passed = aim, False
        return ApproachCommand(float(wrap_rad(aim + self._side * (np.pi / 2 + cfg.sidestep_back_rad))),
                               cfg.sidestep_m / float(np.cos(cfg.sidestep_back_rad)), False, "far", None, None, aim,
                               self.fused)

    def _around(self, odo: OdometryPose, fix: Fix | None) -> ApproachCommand | None:
        """After a sidestep that went through, the pass: ``pass_m`` plus the sidestep's backing-off along the
        bearing the robot was held on, which takes it past the obstacle's far side before it turns in towards the
        tag (a bug algorithm's boundary following, with contact alone: V. Lumelsky and A. Stepanov, "Path-planning
        strategies for a point mobile automaton moving amidst unknown obstacles of arbitrary shape", Algorithmica
        2, 1987). A pass the obstacle stopped short means it goes on on that side: the next sidestep at once. A pass
        that would run over the tag where the near/far rule and NRP put it (`_runs_over`) is dropped (measured in
        the corridor, seed 2: a wall reflection led the robot to the wall, and the pass after its sidestep drove it
        0.98 m past a tag 0.5 m away). None when no pass is due or it is done (the approach goes on from the fix)."""
        cfg = self.config
        if self._pass_rad is None:
            return None
        if not self._passed:
            length_m = cfg.pass_m + cfg.sidestep_m * float(np.tan(cfg.sidestep_back_rad))
            command = ApproachCommand(self._pass_rad, length_m, False, "far", None, None, self._pass_rad, self.fused)
            if fix is not None and fix.near and fix.location is not None and self._runs_over(fix.location, command,
                                                                                              odo):
                self._pass_rad = None
                return None
            self._passed = True
            return command
        self._passed = False
        if self._blocked(np.asarray(odo.xy_m, dtype=float)):
            return self._sidestep(odo)
        self._pass_rad = None
        return None

    def _runs_over(self, location: LocationFix, command: ApproachCommand, odo: OdometryPose) -> bool:
        """Whether ``command`` would bring the array line within ``probe_m`` of where NRP puts the tag, across the
        array's length (and the move's sideways part), for an NRP fix of at least ``nrp_run_over_peak`` whatever
        its flags (`_decide` asks it only when the near/far rule said near). Measured in the corridor (seeds 5-8):
        next to a wall, with the tag 0.08-0.45 m away, the rule said near and NRP's fix was within 1-6 cm with
        peaks of 0.73-0.99, below the thresholds to enter the near range (or closer than the near model's first
        row, so flagged outside it), and the far moves ran the array into the tag."""
        if location.peak < self.config.nrp_run_over_peak or command.distance_m <= 0:
            return False
        tag = location.array_xy_m
        move = command.distance_m * np.array([np.sin(command.body_direction_rad(float(odo.heading_rad))),
                                              np.cos(command.body_direction_rad(float(odo.heading_rad)))])
        half_length_m = float(np.max(np.abs(self.locator.array.element_x_m)))
        return bool(tag[1] > 0 and tag[1] - move[1] < self.config.probe_m
                    and abs(tag[0]) < half_length_m + abs(move[0]))

    def _probe_move(self, location: LocationFix, command: ApproachCommand, odo: OdometryPose) -> ApproachCommand:
        """``command`` turned into a move towards the probe point ``probe_m`` in front of NRP's fix, at most
        ``near_step_max_m`` (straight ahead if a wall stopped the last move), without taking the near range: from
        there a fix of the tag confirms itself (`_confirmed_near`) or enters the near range, while a spurious fix
        of a far tag (measured: peaks up to 0.87 with the near/far rule saying near, 4.3 m away) costs one move."""
        goal_body = location.array_xy_m - np.array([0.0, self.config.probe_m])
        if self._blocked(np.asarray(odo.xy_m, dtype=float)):
            goal_body[0] = 0.0
        goal = _rotation(float(odo.heading_rad)) @ goal_body
        return replace(command, direction_rad=float(np.arctan2(goal[0], goal[1])),
                       distance_m=min(float(np.hypot(*goal)), self.config.near_step_max_m))

    def _blocked(self, xy_m: np.ndarray) -> bool:
        """Whether the last move stopped short (a wall or furniture in the way), by odometry."""
        if self._last_move is None or self._last_move[1] <= 0:
            return False
        return bool(np.hypot(*(xy_m - self._last_move[0])) < 0.5 * self._last_move[1])

    def _acceptable_near(self, location: LocationFix, fix: Fix) -> bool:
        """Whether an NRP fix may steer. Once near, any fix inside NRP's model does (`_near` then checks it
        against the previous estimate). To enter the near range: the near/far rule's near with a clean fix, or,
        on a snapshot the rule called far, a clean fix with a peak of at least ``nrp_sure_peak``, or of
        ``nrp_min_peak`` with a bearing matching one of SSDE's paths."""
        cfg = self.config
        if "outside_near_model" in location.flags:
            return False
        if self.near_m is not None:
            return True
        if location.flags or location.peak < cfg.nrp_min_peak:
            return False
        if fix.near or location.peak >= cfg.nrp_sure_peak:
            return True
        if fix.direction is None:
            return False
        nrp_bearing = np.arctan2(*location.array_xy_m)
        return bool(np.min(np.abs(fix.direction.paths_theta_rad - nrp_bearing)) < cfg.nrp_bearing_gate_rad)

    def los_bearing_rad(self) -> float:
        """World bearing of the latest far fix's path recognised as LOS over the recent fixes (the strongest
        path while there is only one fix, or when the LOS track was not seen in the latest fix)."""
        w = self.config.los_window
        fixes, headings = self.far_fixes[-w:], np.array(self.far_headings[-w:])
        strongest = fixes[-1].theta_rad + headings[-1]
        if len(fixes) < 2:
            return float(strongest)
        track = recognise_los(fixes, headings)
        bearings = track.tracks[track.los].bearings_rad
        return float(bearings[-1]) if np.isfinite(bearings[-1]) else float(strongest)

    def nearest_source(self, xy_m: np.ndarray) -> tuple[float, FusedPosition] | None:
        """The latest fix's world bearing and fused position of the nearest static source its paths
        triangulate over the fusion window (`polo.localize.fusion.path_sources`), or None. The direct path is
        the shortest way from the tag to the array (a reflection's image source lies beyond its wall), so of
        the sources the rays pin down, the nearest is the tag, whether or not its path is the strongest."""
        sources = path_sources(self.path_fixes[-self.config.fusion_window:], self.config.sources, self.config.fusion)
        sources = [(j, f) for j, f in sources if not self._walled(xy_m, float(self.path_fixes[-1].bearings_rad[j]))]
        if not sources:
            return None
        most = max(len(f.used) for _, f in sources)
        sources = [(j, f) for j, f in sources if len(f.used) >= most - self.config.source_support_slack]
        j, fused = min(sources, key=lambda s: float(np.hypot(*(s[1].position_m - xy_m))))
        return float(self.path_fixes[-1].bearings_rad[j]), fused

    def _walled(self, xy_m: np.ndarray, bearing_rad: float) -> bool:
        """Whether a wall stopped the robot here on its way along ``bearing_rad``: the source of that path lies
        beyond the wall, a mirror image (an NLOS path, POLO Fig. 24), not the tag."""
        cfg = self.config
        return any(np.hypot(*(xy_m - spot)) < cfg.wall_memory_m
                   and abs(float(wrap_rad(bearing_rad - b))) < cfg.wall_gate_rad for spot, b in self._walls)

    def _open_bearing(self, bearing_rad: float, heading_rad: float) -> float:
        """``bearing_rad``, or, if a wall stopped the robot on it here (or it led out of reach) or it lies beyond
        ``follow_max_rad`` off broadside, the strongest path of the latest fix that is neither (the NLOS path
        followed to its wall; the next path is followed from there)."""
        xy = self.path_fixes[-1].pose_xy_m
        limit = self.config.follow_max_rad

        def open_path(b: float) -> bool:
            return not self._walled(xy, b) and abs(float(wrap_rad(b - heading_rad))) <= limit

        if open_path(bearing_rad):
            return bearing_rad
        open_paths = [float(b) for b in self.path_fixes[-1].bearings_rad if open_path(float(b))]
        if open_paths:
            return open_paths[0]
        unwalled = [float(b) for b in self.path_fixes[-1].bearings_rad if not self._walled(xy, float(b))]
        return bearing_rad if not self._walled(xy, bearing_rad) or not unwalled else unwalled[0]

    def _far(self, direction: DirectionFix, snapshot: ChannelSnapshot, odo: OdometryPose) -> ApproachCommand:
        cfg = self.config
        if self._blocked(np.asarray(odo.xy_m, dtype=float)) and self._last_bearing is not None:
            self._walls.append((np.asarray(odo.xy_m, dtype=float).copy(), self._last_bearing))
        xy = np.asarray(odo.xy_m, dtype=float)
        self.far_fixes.append(direction)
        self.far_headings.append(float(odo.heading_rad))
        std = direction_core_std_rad(self.locator, snapshot, direction)
        cov_m2 = np.asarray(odo.cov_m2, dtype=float)
        self.path_fixes.append(PathBearings(xy.copy(), cov_m2, direction.paths_theta_rad + float(odo.heading_rad), std,
                                            float(odo.heading_std_rad)))
        source = self.nearest_source(xy)
        bearing = self._open_bearing(self.los_bearing_rad(), float(odo.heading_rad)) if source is None else source[0]
        self._last_bearing = bearing
        self._answered_xy = xy.copy()
        self.bearings.append(Bearing(xy.copy(), cov_m2, bearing, std, float(odo.heading_std_rad)))
        self.fused = fuse_bearings(self.bearings[-cfg.fusion_window:], cfg.fusion) if source is None else source[1]
        estimate = cov = None
        if self.fused.observable:
            estimate, cov = self.fused.position_m, self.fused.cov_m2
        if self.fused_usable(xy):
            assert estimate is not None
            # Aim at the hand-over point straight in front of the object, so that NRP's model (+-0.5 m along
            # the array) covers it when the robot gets there.
            goal = estimate - _rotation(float(odo.heading_rad)) @ np.array([0.0, cfg.handover_m]) - xy
            step = float(np.clip(np.hypot(*goal), cfg.min_step_m, cfg.far_step_max_m))
            return ApproachCommand(float(np.arctan2(goal[0], goal[1])), step, False, "far", estimate, cov, bearing,
                                   self.fused)
        if self._blocked(xy):
            self._weave = -self._weave  # blocked by a wall: weave to the other side
            self._far_moves = 0
        detour = self._detour(xy, bearing)
        if detour is not None:
            return ApproachCommand(detour[0], detour[1], False, "far", estimate, cov, bearing, self.fused)
        elif abs(bearing - odo.heading_rad) > cfg.steep_rad:
            # Off to the side: weave outwards, which turns the object towards broadside as the robot nears it.
            self._weave = float(np.sign(bearing - odo.heading_rad))
        elif self._far_moves and self._far_moves % cfg.weave_period == 0:
            self._weave = -self._weave
        self._far_moves += 1
        step = cfg.far_step_m
        if estimate is not None and cfg.cap_step_by_fused:
            # Not tight enough to steer by, but a fused position this close says the object may be within a
            # step: creep, so that the near range is not driven through.
            step = float(np.clip(np.hypot(*(estimate - xy)) - cfg.handover_m, cfg.min_step_m, cfg.far_step_m))
        return ApproachCommand(bearing + self._weave * cfg.weave_rad, step, False, "far", estimate, cov,
                               bearing, self.fused)

    def _detour(self, xy_m: np.ndarray, bearing_rad: float) -> tuple[float, float] | None:
        """A sideways move (world bearing, distance) when the fused covariance is long along the bearing: bearings
        taken along one line leave the range unobservable, and only a baseline across the line of sight gives it.

        Taken when the latest fusion has a covariance (observable or not yet), its major axis within
        ``detour_alignment_rad`` of the bearing, its major-axis std over ``detour_relative_std`` of the range and
        ``detour_elongation`` times the minor one, at least ``detour_min_range_m`` away, and the robot has gone
        ``detour_spacing_m`` since the last detour. Length: two rays with across-ray std sigma from poses a
        baseline b apart meet with a range std of about sigma r / b (sigma the minor-axis std, already r times
        the bearings' std), so b = sigma / ``detour_relative_std`` gives a range std of that share of r; bounded
        to [``detour_min_m``, ``detour_max_m``]. Direction: the minor axis, on the side the weave is on (a wall
        that stops it flips the side, like any other move)."""
        cfg = self.config
        fused = self.fused
        if fused is None or not (np.all(np.isfinite(fused.cov_m2)) and np.all(np.isfinite(fused.position_m))):
            return None
        if not cfg.detour or (self._last_detour is not None
                              and np.hypot(*(xy_m - self._last_detour)) < cfg.detour_spacing_m):
            return None
        r = float(np.hypot(*(fused.position_m - xy_m)))
        var, axes = np.linalg.eigh(fused.cov_m2)
        minor, major = np.sqrt(np.maximum(var, 0.0))
        u = np.array([np.sin(bearing_rad), np.cos(bearing_rad)])
        if (r < cfg.detour_min_range_m or abs(float(axes[:, 1] @ u)) < np.cos(cfg.detour_alignment_rad)
                or major < cfg.detour_relative_std * r or major < cfg.detour_elongation * minor):
            return None
        self._last_detour = xy_m.copy()
        self.detours += 1
        side = axes[:, 0] * np.sign(float(axes[:, 0] @ np.array([u[1], -u[0]]))) * self._weave
        length = float(np.clip(minor / cfg.detour_relative_std, cfg.detour_min_m, cfg.detour_max_m))
        return float(np.arctan2(side[0], side[1])), length

    def fused_usable(self, xy_m: np.ndarray) -> bool:
        """Whether the fused position is tight enough (relative to its range from ``xy_m``) to steer by."""
        if self.fused is None or not self.fused.observable:
            return False
        distance = float(np.hypot(*(self.fused.position_m - np.asarray(xy_m, dtype=float))))
        major = float(np.sqrt(np.max(np.linalg.eigvalsh(self.fused.cov_m2))))
        return major < self.config.fused_max_relative_std * distance

    def _near(self, location: LocationFix, snapshot: ChannelSnapshot, odo: OdometryPose) -> ApproachCommand | None:
        """Towards the probe point, then the first near look (`_look`); None if this estimate contradicts the
        last."""
        cfg = self.config
        rot = _rotation(float(odo.heading_rad))
        rel_body = location.array_xy_m
        xy = np.asarray(odo.xy_m, dtype=float)
        estimate = xy + rot @ rel_body
        if self.near_m is not None and np.hypot(*(estimate - self.near_m)) > cfg.near_gate_m:
            self.near_m = self.near_cov_m2 = None
            return None
        goal_body = rel_body - np.array([0.0, cfg.probe_m])
        # Confirmed: the previous estimate agreed (the gate above) from a pose nrp_consistent_move_m away, or from
        # the probe point itself, where there is no step left to confirm it with.
        confirmed = self.near_m is not None and self._near_from is not None and bool(
            np.hypot(*(xy - self._near_from)) >= cfg.nrp_consistent_move_m
            or np.hypot(*goal_body) < cfg.nrp_consistent_move_m)
        if self.near_m is None or confirmed:
            self._near_from = xy.copy()
        cov_body = location_cov_m2(self.locator, snapshot, location)
        self.near_m = estimate
        self.near_cov_m2 = rot @ cov_body @ rot.T + np.asarray(odo.cov_m2, dtype=float)
        if confirmed and abs(goal_body[0]) <= cfg.look_span_m and goal_body[1] <= cfg.look_span_m:
            # Near estimates from two poses agree (a far tag's NRP estimate moves with the robot): the looks
            # start, evenly from here to the probe point, zig-zagging across the line: every look from its own pose.
            start, probe = xy, estimate - rot @ np.array([0.0, cfg.probe_m])
            across = rot @ np.array([cfg.look_lateral_m, 0.0])
            k = np.arange(1, cfg.near_looks)
            side = np.where(k < cfg.near_looks - 1, (-1.0) ** k, 0.0)
            self._look_targets = list(start + (k / (cfg.near_looks - 1))[:, None] * (probe - start)
                                      + side[:, None] * across)
            return self._look(location, snapshot, odo)
        if self._blocked(xy):
            # A wall beside the robot stopped the last move (a tag on the wall, the array at its clearance):
            # its lateral part cannot be driven, so go straight ahead, which the wall does not block.
            goal_body[0] = 0.0
        goal = rot @ goal_body
        # Towards the probe point in steps of at most near_step_max_m: NRP is surest close in (measured: a fix
        # 0.68 m away 0.2 m long, the next 0.07 m from the tag would have been driven through), and each
        # step's fix is checked against the last (near_gate_m).
        # Within the looks' span, only the step that confirms the estimate: the looks keep the rest of the way.
        step = cfg.nrp_consistent_move_m if goal_body[1] <= cfg.look_span_m else cfg.near_step_max_m
        distance = min(float(np.hypot(*goal)), step)
        return ApproachCommand(float(np.arctan2(goal[0], goal[1])), distance, False, "near", self.near_m,
                               self.near_cov_m2, None, self.fused)

    def _look(self, location: LocationFix, snapshot: ChannelSnapshot, odo: OdometryPose) -> ApproachCommand | None:
        """One near look: keep it, then drive to the next look's pose (a wall may stop a sideways move: that look
        is then taken where the robot stands); after the last, the fused position and the final move to
        ``standoff_m`` in front of it. None, the looks dropped, when this look's NRP fix is ``near_gate_m`` from
        the estimate they started from (a near hypothesis the motion contradicts)."""
        assert self._look_targets is not None and self.near_m is not None
        rel = _rotation(float(odo.heading_rad)) @ location.array_xy_m
        if np.hypot(*(np.asarray(odo.xy_m, dtype=float) + rel - self.near_m)) > self.config.near_gate_m:
            self._drop_looks()
            return None
        xy = np.asarray(odo.xy_m, dtype=float)
        self._wall_beside = self._wall_beside or self._blocked(xy)
        self.looks.append(NearLook(snapshot, xy.copy(), float(odo.heading_rad), np.asarray(odo.cov_m2, dtype=float)))
        if self._look_targets and self._round_start > 0:
            # A closing look re-aims the ones left: the closer to close_m, the smaller NRP's wall bias.
            self.near_m, self.near_cov_m2 = self.fused_near()
            self._look_targets = self._closing_targets(odo)
        if self._look_targets:
            return self._next_look(xy, "near")
        return self._end_round(odo)

    def _drop_looks(self) -> None:
        """Forget the near looks under way and the near estimate they started from."""
        self._look_targets, self.looks, self._wall_beside, self._round_start = None, [], False, 0
        self.near_m = self.near_cov_m2 = None

    def _end_round(self, odo: OdometryPose) -> ApproachCommand:
        """After the last look of a round: the closing looks if they are still to come, else the final move; a
        sidestep instead when an obstacle held the robot back (`_held_back`)."""
        if self._held_back(odo) and self._last_bearing is not None:
            self._drop_looks()
            return self._sidestep(odo)
        if self._round_start == 0 and self.config.close_looks > 0:
            return self._close(odo)
        return self._final(odo)

    def _held_back(self, odo: OdometryPose) -> bool:
        """Whether the round's last move was stopped short with the looks' fused position still more than
        ``nrp_consistent_move_m`` beyond where the round was to end (``probe_m`` in front of it, ``close_m`` for
        the closing looks): the position lies behind an obstacle, not where the tag can be approached (the robot
        can stand ``standoff_m`` in front of a tag). Measured in the nlos scene (seed 5): held at the screen 1.8 m
        from the tag, the robot took its looks and closing looks on an NRP fix 0.25-0.35 m ahead, behind the
        screen, and made its final move into it."""
        if not self.looks or not self._blocked(np.asarray(odo.xy_m, dtype=float)):
            return False
        position, _ = self.fused_near()
        ahead_m = float((_rotation(float(odo.heading_rad)).T @ (position - np.asarray(odo.xy_m, dtype=float)))[1])
        goal_m = self.config.close_m if self._round_start > 0 else self.config.probe_m
        return ahead_m - goal_m > self.config.nrp_consistent_move_m

    def _close(self, odo: OdometryPose) -> ApproachCommand:
        """The move to the first of ``close_looks`` closing looks (`_closing_targets`) from the position the near
        looks fuse to; each closing look re-aims the rest from the closing looks' fused position. Why: NRP's
        near-field model assumes mild multipath (POLO V-D); a wall a few tenths of a metre from the tag puts its
        image source about as far from the array as the tag from 0.25 m on, and the looks' fused range erred by
        5-8 cm (measured in the corridor, seed 5), while from 0.12-0.15 m the direct path dominates and single fixes
        erred by under 1 cm for most tags 0.3 m or more from the wall (corridor seed 5, 4 snapshots per pose)."""
        self.near_m, self.near_cov_m2 = self.fused_near()
        self._round_start = len(self.looks)
        self._look_targets = self._closing_targets(odo)
        return self._next_look(np.asarray(odo.xy_m, dtype=float), "near")

    def _closing_targets(self, odo: OdometryPose) -> list[np.ndarray]:
        """World poses of the closing looks still to take: ``close_m`` in front of the near estimate,
        ``look_lateral_m`` to either side of it in turn, the last centred; straight ahead if a wall stopped a
        sideways move (a move with a part into it would not move at all)."""
        cfg = self.config
        assert self.near_m is not None
        xy = np.asarray(odo.xy_m, dtype=float)
        rot = _rotation(float(odo.heading_rad))
        goal_body = rot.T @ (self.near_m - xy) - np.array([0.0, cfg.close_m])
        if self._wall_beside:
            goal_body[0] = 0.0
        k = np.arange(len(self.looks) - self._round_start, cfg.close_looks)
        side = 0.0 if self._wall_beside else cfg.look_lateral_m
        across = np.where(k < cfg.close_looks - 1, (-1.0) ** k, 0.0) * side
        return list(xy + (rot @ (goal_body[:, None] + np.stack([across, np.zeros_like(across)]))).T)

    def _next_look(self, xy: np.ndarray, phase: str) -> ApproachCommand:
        """The move to the next near look's pose (taken off the list)."""
        assert self._look_targets
        goal = self._look_targets.pop(0) - xy
        return ApproachCommand(float(np.arctan2(goal[0], goal[1])), float(np.hypot(*goal)), False, phase,
                               self.near_m, self.near_cov_m2, None, self.fused)

    def _final(self, odo: OdometryPose) -> ApproachCommand:
        """The final move, to ``standoff_m`` in front of the position the near looks fuse to."""
        xy = np.asarray(odo.xy_m, dtype=float)
        self.near_m, self.near_cov_m2 = self.fused_near()
        rot = _rotation(float(odo.heading_rad))
        goal_body = rot.T @ (self.near_m - xy) - np.array([0.0, self.config.standoff_m])
        if self._wall_beside:
            # A wall stopped a look's sideways move: a final move with a part into it would not move at all.
            goal_body[0] = 0.0
        goal = rot @ goal_body
        return ApproachCommand(float(np.arctan2(goal[0], goal[1])), float(np.hypot(*goal)), True, "final",
                               self.near_m, self.near_cov_m2, None, self.fused)

    def fused_near(self) -> tuple[np.ndarray, np.ndarray]:
        """The world position and covariance (2, 2) of the tag from the near looks: each look mapped into the
        first look's frame by the odometry between them and fused over the poses by `NearFusion` (geometric
        median of the looks' NRP fixes, each on its channel's near model). Covariance: the looks' own
        (`location_cov_m2`) averaged, times 4 / (pi L) (the spatial median's variance for L Gaussian fixes in
        the plane, its efficiency pi / 4 against the mean), plus the odometry error of the last pose relative to
        the first (the error model's covariance growth between them). The looks are the latest round's (the
        closing looks once any was taken)."""
        taken = self.looks[self._round_start:] or self.looks
        first = taken[0]
        rot0 = _rotation(first.heading_rad)
        looks = [Look(look.snapshot, rot0.T @ (look.xy_m - first.xy_m), look.heading_rad - first.heading_rad)
                 for look in taken]
        if self._near_fusion is None:
            locator = self.locator
            self._near_fusion = NearFusion(lambda f: locator.nrp_for(f)[0])
        fused = self._near_fusion.estimate(looks)
        position = first.xy_m + rot0 @ fused.array_xy_m
        covs = []
        for look in taken:
            rot = _rotation(look.heading_rad)
            fix = self.locator.location(look.snapshot)
            covs.append(rot @ location_cov_m2(self.locator, look.snapshot, fix) @ rot.T)
        odometry = max(float(np.trace(taken[-1].cov_m2) - np.trace(first.cov_m2)), 0.0) / 2
        cov = np.mean(covs, axis=0) * 4.0 / (np.pi * len(taken)) + odometry * np.eye(2)
        return position, cov

    def _no_reply(self, odo: OdometryPose) -> ApproachCommand:
        """The tag did not answer (out of the reader's reach or shadowed): creep towards the last estimate; with
        only a bearing, the path followed led out of reach: it is passed over from the pose of the last fix (as a
        wall's, `_walled`) and the robot goes back there. During the near looks, measure again where the robot
        stands, and after ``look_misses`` no replies in a row go on to the next look (or fuse those taken)."""
        cfg = self.config
        xy = np.asarray(odo.xy_m, dtype=float)
        if self._look_targets is not None:
            if self._misses >= cfg.look_misses and self._look_targets:
                return self._next_look(xy, "no-reply")
            if self._misses >= cfg.look_misses and self.looks:
                return self._end_round(odo)
            return ApproachCommand(float(odo.heading_rad), 0.0, False, "no-reply", self.near_m, self.near_cov_m2,
                                   None, self.fused)
        rot = _rotation(float(odo.heading_rad))
        target, goal = None, None
        if self.near_m is not None:
            target, goal = self.near_m, self.near_m - rot @ np.array([0.0, cfg.probe_m]) - xy
        elif self.fused is not None and self.fused.observable:
            target, goal = self.fused.position_m, self.fused.position_m - rot @ np.array([0.0, cfg.handover_m]) - xy
        if goal is not None and np.hypot(*goal) > cfg.nrp_consistent_move_m:
            # creep towards where the tag should answer from, never onto the tag itself
            return ApproachCommand(float(np.arctan2(goal[0], goal[1])), min(cfg.min_step_m, float(np.hypot(*goal))),
                                   False, "no-reply", target, None, None, self.fused)
        if target is None and self._answered_xy is not None and self._last_bearing is not None:
            if self._misses == 1:
                # The first time only: a path that led out of reach twice from the same place is the tag's after all.
                self._retreat = not self._walled(self._answered_xy, self._last_bearing)
                if self._retreat:
                    self._walls.append((self._answered_xy.copy(), self._last_bearing))
            back = self._answered_xy - xy
            if self._retreat and np.hypot(*back) > cfg.min_step_m:
                return ApproachCommand(float(np.arctan2(back[0], back[1])), float(np.hypot(*back)), False, "no-reply",
                                       None, None, None, self.fused)
        heading = self._last_bearing if self._last_bearing is not None else float(odo.heading_rad)
        if target is None and not self._retreat:
            return ApproachCommand(heading, cfg.far_step_m, False, "no-reply", None, None, None, self.fused)
        # Where it should answer and silent still (fading, a person in the way): a short step aside.
        self._weave = -self._weave if self._misses % 2 else self._weave
        return ApproachCommand(heading + self._weave * np.pi / 2, cfg.min_step_m, False, "no-reply", target, None,
                               None, self.fused)


# ---- the scenario runner on the emulator (evaluation code: it alone knows where the object is) ----

Progress = Callable[[str], None]


@dataclass(frozen=True)
class TrialResult:
    success: bool
    final_error_m: float
    time_s: float
    path_m: float
    straight_m: float
    steps: int
    single_shot_errors_rad: tuple[float, ...] = field(default=())
    fused_errors_rad: tuple[float, ...] = field(default=())
    fused_steered: tuple[bool, ...] = field(default=())  # whether the controller steered by the fusion there
    rejected: int = 0
    detours: int = 0
    near_looks: int = 0  # looks fused for the final move (0: the trial ended before)


def run_trial(setup: EvaluationSetup, locator: Locator, object_xy_m: np.ndarray, rng: np.random.Generator, *,
              packets: int = 8, max_steps: int = 100, max_time_s: float = 180.0,
              config: ApproachConfig = ApproachConfig(), robot_config: RobotConfig = RobotConfig()) -> TrialResult:
    """One approach from the origin to a tag at ``object_xy_m`` in ``setup``'s scene, at channel level."""
    robot = EmulatedRobot(setup.scene, rng, robot_config, setup.scene.obstacles_for(object_xy_m))
    controller = ApproachController(locator, config)
    meter = channel_meter(setup.physics, setup.scene)
    measure_s = packets / meter.config.read_rate_hz
    obj = np.asarray(object_xy_m, dtype=float)
    wires = setup.physics.structure.segment_centers_m
    t, path = 0.0, 0.0
    single: list[float] = []
    fused: list[float] = []
    steered: list[bool] = []
    done = False
    steps = 0
    while steps < max_steps and t <= max_time_s:
        steps += 1
        rel = obj - robot.true_xy_m
        if np.min(np.linalg.norm(wires - np.r_[rel, 0.0], axis=-1)) < MIN_SOURCE_DISTANCE_M:
            break  # the array ran into the tag without having stopped: a failed trial
        meter = channel_meter(setup.physics, robot.view())
        snap = meter.snapshot(np.r_[rel, 0.0], packets, rng, time_s=t)
        t += measure_s
        fix = locator.locate(snap) if snap.valid else None
        odo = robot.odometry()
        cmd = controller.update(fix, snap if snap.valid else None, odo)
        if cmd.phase == "far" and fix is not None and fix.direction is not None and cmd.fused is not None \
                and cmd.fused.observable and np.hypot(*rel) >= FAR_RANGE_M:
            truth = float(np.arctan2(rel[0], rel[1]))  # true heading is 0: body bearing = world bearing
            single.append(abs(float(wrap_rad(fix.direction.theta_rad - truth))))
            fused.append(abs(float(wrap_rad(cmd.fused.bearing_from(odo.xy_m) - odo.heading_rad - truth))))
            steered.append(controller.fused_usable(odo.xy_m))
        move = robot.drive(cmd.body_direction_rad(odo.heading_rad), cmd.distance_m)
        t += move.duration_s
        path += move.distance_m
        if cmd.done:
            done = True
            break
    rel = obj - robot.true_xy_m
    error = float(np.hypot(*rel))
    rejected = len(controller.fused.rejected) if controller.fused is not None else 0
    return TrialResult(bool(done and error < REACHED_M and rel[1] > 0), error, t, path, float(np.hypot(*obj)), steps,
                       tuple(single), tuple(fused), tuple(steered), rejected, controller.detours,
                       len(controller.looks) if done else 0)


def place_objects(setup: EvaluationSetup, rng: np.random.Generator, count: int, packets: int = 8,
                  config: ApproachConfig = ApproachConfig(), robot_config: RobotConfig = RobotConfig()) -> np.ndarray:
    """Objects (count, 2) 2-6 m from the origin (`place_far_objects`) that the tag answers from the start and
    where the robot can stop in front of them (its footprint's margins from the walls, `RobotConfig.margins_m`,
    leave room for the standoff)."""
    cx, cy = robot_config.margins_m()
    (x0, x1), (y0, y1) = setup.scene.bounds_m
    out: list[np.ndarray] = []
    for _ in range(100 * count):
        theta, dist = place_far_objects(setup.scene, rng, 1)
        xy = np.array([dist[0] * np.sin(theta[0]), dist[0] * np.cos(theta[0])])
        stop = xy - np.array([0.0, config.standoff_m])
        if not (x0 + cx <= stop[0] <= x1 - cx and y0 + cy <= stop[1] <= y1 - cy):
            continue
        if not setup.meter.snapshot(np.r_[xy, 0.0], packets, rng).valid:
            continue
        out.append(xy)
        if len(out) == count:
            return np.array(out)
    raise PoloError(f"scene '{setup.scene.name}' has no reachable objects that answer")


def evaluate_approach(scene: str, trials: int, seed: int, *, array: ArrayDefinition | None = None,
                      calibration: Calibration | None = None, packets: int = 8, max_steps: int = 60,
                      max_time_s: float = 120.0, config: ApproachConfig = ApproachConfig(),
                      progress: Progress | None = None) -> dict:
    """Approach trials in ``scene``: objects at random 2-6 m away, the robot starting at the origin, the
    calibration made once outdoors. Success: the robot stopped by itself with the array centre within
    ``REACHED_M`` of the tag and the tag in front. Times are emulated: driving at the robot's speed plus
    ``packets`` / read rate per snapshot. The far-error figures compare, at the same far poses (those where
    the fusion was observable), the single-shot SSDE bearing and the fused position's bearing from the robot's
    believed pose (both in the robot's frame) with the true direction; means and medians (a few gross
    wrong-path errors set the means)."""
    setup = prepare(array if array is not None else load_array(), scene, seed, calibration=calibration,
                    progress=progress)
    locator = Locator(setup.array, setup.calibration)
    rng = np.random.default_rng([seed, 9])
    objects = place_objects(setup, rng, trials, packets, config)
    if progress:
        progress(f"approach: {trials} trials in '{scene}'")
    results = [run_trial(setup, locator, obj, rng, packets=packets, max_steps=max_steps, max_time_s=max_time_s,
                         config=config) for obj in objects]
    errors = np.array([r.final_error_m for r in results])
    single = np.concatenate([np.array(r.single_shot_errors_rad) for r in results])
    fused = np.concatenate([np.array(r.fused_errors_rad) for r in results])
    steered = np.concatenate([np.array(r.fused_steered, dtype=bool) for r in results])

    def mean_deg(x: np.ndarray) -> float | None:
        return float(np.rad2deg(np.mean(x))) if x.size else None

    def median_deg(x: np.ndarray) -> float | None:
        return float(np.rad2deg(np.median(x))) if x.size else None

    single_deg, fused_deg = mean_deg(single), mean_deg(fused)
    return {
        "n": len(results), "scene": scene, "seed": seed, "array": setup.array.name, "packets": packets,
        "success_rate": float(np.mean([r.success for r in results])),
        "final_error_m": {"mean": float(np.mean(errors)), "median": float(np.median(errors)),
                          "all": [round(float(e), 4) for e in errors]},
        "median_time_s": float(np.median([r.time_s for r in results])),
        "path_ratio": float(np.median([r.path_m / r.straight_m for r in results])),
        "median_steps": float(np.median([r.steps for r in results])),
        "single_shot_far_error_deg": single_deg,
        "fused_far_error_deg": fused_deg,
        "fused_over_single_shot": fused_deg / single_deg if fused_deg is not None and single_deg else None,
        "single_shot_far_error_median_deg": median_deg(single),
        "fused_far_error_median_deg": median_deg(fused),
        "far_poses_compared": int(single.size),
        "steered_single_shot_far_error_deg": mean_deg(single[steered]),
        "steered_fused_far_error_deg": mean_deg(fused[steered]),
        "far_poses_steered": int(np.count_nonzero(steered)),
        "rejected_bearings_last_fusion": int(sum(r.rejected for r in results)),
        "detours_per_trial": float(np.mean([r.detours for r in results])),
        "near_looks_mean": float(np.mean([r.near_looks for r in results])),
        "reached_m": REACHED_M,
    }

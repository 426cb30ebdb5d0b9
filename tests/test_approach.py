"""The emulated robot (motion, walls, odometry drift) and the approach controller on the emulator."""

from __future__ import annotations

import numpy as np
import pytest

from polo.approach import ApproachCommand, ApproachConfig, ApproachController, NearLook, evaluate_approach
from polo.array import load_array
from polo.errors import PoloError
from polo.evaluation import prepare
from polo.localize.locator import Locator
from polo.sdr.emulator.robot import EmulatedRobot, RobotBody, RobotConfig, scene_seen_from
from polo.sdr.emulator.scene import make_scene


def test_robot_moves_at_its_speed_and_stops_short_of_a_wall() -> None:
    scene = make_scene("corridor", seed=0)  # walls at x = +-1.2
    robot = EmulatedRobot(scene, np.random.default_rng(0))
    move = robot.drive(0.0, 2.0)
    cfg = RobotConfig()  # a trapezoidal drive: cruise time plus one speed / acceleration for the ramps
    assert move.distance_m == pytest.approx(2.0)
    assert move.duration_s == pytest.approx(2.0 / cfg.speed_m_s + cfg.speed_m_s / cfg.accel_m_s2)
    assert not move.blocked
    move = robot.drive(np.pi / 2, 3.0)  # sideways into the wall
    assert move.blocked
    # the array's support, 0.9 m wide, keeps its clearance: its centre stops half its width further in
    assert robot.true_xy_m[0] == pytest.approx(1.2 - RobotBody().width_m / 2 - RobotConfig().clearance_m)
    assert robot.drive(np.pi / 2, 1.0).distance_m == pytest.approx(0.0)
    with pytest.raises(PoloError):
        robot.drive(0.0, -1.0)
    # the array sees the world shifted by the true pose
    seen = scene_seen_from(scene, robot.true_xy_m)
    assert seen.bounds_m[0][1] == pytest.approx(RobotConfig().margins_m()[0])


def test_odometry_drift_statistics() -> None:
    """Over 4 m straight ahead the believed position errs by a few percent, as the error model's
    covariance says, and the heading drifts although the robot never turns."""
    scene = make_scene("room", seed=0)
    errors, heading, predicted = [], [], []
    for k in range(300):
        robot = EmulatedRobot(scene, np.random.default_rng([7, k]))
        for _ in range(10):
            robot.drive(0.0, 0.4)
        odo = robot.odometry()
        errors.append(odo.xy_m - robot.true_xy_m)
        heading.append(odo.heading_rad)
        predicted.append(odo.cov_m2)
        assert odo.travelled_m == pytest.approx(4.0)
    err = np.array(errors)
    along, across = np.std(err[:, 1]), np.std(err[:, 0])
    assert 0.01 * 4.0 < along < 0.04 * 4.0  # scale error of 2 % plus the random walk
    assert 0.005 < across < 0.2  # heading drift turns the path
    assert np.abs(np.mean(err, axis=0)).max() < 0.03  # no bias over many runs
    assert np.deg2rad(2.0) < np.std(heading) < np.deg2rad(8.0)
    cov = np.mean(predicted, axis=0)
    assert np.sqrt(cov[1, 1]) == pytest.approx(along, rel=0.35)


def test_command_frames() -> None:
    cmd = ApproachCommand(np.deg2rad(30.0), 0.5, False, "far")
    assert cmd.body_direction_rad(np.deg2rad(10.0)) == pytest.approx(np.deg2rad(20.0))


def test_controller_follows_a_far_fix_without_ground_truth() -> None:
    setup = prepare(load_array(), "room", 2)
    locator = Locator(setup.array, setup.calibration)
    controller = ApproachController(locator)
    robot = EmulatedRobot(setup.scene, np.random.default_rng(3))
    snap = setup.meter.snapshot(np.array([2.0, 3.0, 0.0]), 8, np.random.default_rng(4))
    cmd = controller.update(locator.locate(snap), snap, robot.odometry())
    assert cmd.phase == "far" and not cmd.done and cmd.distance_m > 0
    assert abs(cmd.bearing_rad - np.arctan2(2.0, 3.0)) < np.deg2rad(5.0)
    assert controller.update(None, None, robot.odometry()).phase == "no-reply"


def test_short_approach_in_the_room_reaches_the_objects() -> None:
    report = evaluate_approach("room", 3, 5)
    assert report["n"] == 3
    assert report["success_rate"] == 1.0
    assert report["final_error_m"]["mean"] < 0.10
    assert 1.0 <= report["path_ratio"] < 1.5
    assert report["median_time_s"] > 0


def test_far_step_is_cut_when_the_fused_position_is_close() -> None:
    """A weave step never runs a full far step past a fused position that is observable but too loose to
    steer by: an object the near/far decision missed 0.4 m ahead is not driven through."""
    from polo.localize.doa import DirectionFix
    from polo.localize.fusion import FusedPosition
    from polo.sdr.emulator.robot import Odometry

    controller = ApproachController(None)  # type: ignore[arg-type]  # no locator: the fusion is stubbed below
    theta = np.deg2rad(5.0)
    fix = DirectionFix(theta, np.array([theta]), np.array([1.0 + 0j]), np.zeros(1), np.zeros(1), np.zeros(1))
    odo = Odometry(np.zeros(2), 0.0, np.eye(2) * 1e-4, 0.0, 0.0)
    loose = FusedPosition(np.array([0.03, 0.4]), np.eye(2) * 0.3**2, (0, 1), (), 2, True)
    import polo.approach as approach

    original_fuse, original_std = approach.fuse_bearings, approach.direction_core_std_rad
    try:
        approach.fuse_bearings = lambda bearings, config: loose  # type: ignore[assignment]
        approach.direction_core_std_rad = lambda locator, snapshot, direction: 0.03  # type: ignore[assignment]
        cmd = controller._far(fix, None, odo)  # type: ignore[arg-type]
        assert not controller.fused_usable(odo.xy_m)
        assert cmd.distance_m == pytest.approx(ApproachConfig().min_step_m)
        far = ApproachController(None, ApproachConfig(cap_step_by_fused=False))  # type: ignore[arg-type]
        assert far._far(fix, None, odo).distance_m == pytest.approx(ApproachConfig().far_step_m)  # type: ignore[arg-type]
    finally:
        approach.fuse_bearings, approach.direction_core_std_rad = original_fuse, original_std  # type: ignore[assignment]


def test_low_peak_nrp_fixes_that_agree_from_two_poses_take_the_near_range() -> None:
    """NRP fixes below the clean-peak thresholds (a tag next to a wall) confirm the near range once two agree in
    the world frame from poses 0.2 m apart, and not while they move with the robot (a far tag's estimate)."""
    from polo.localize.nrp import LocationFix
    from polo.sdr.emulator.robot import Odometry

    controller = ApproachController(None)  # type: ignore[arg-type]  # no locator: only the NRP bookkeeping
    tag = np.array([0.1, 1.0])

    def seen_from(xy: np.ndarray, rel: np.ndarray | None = None) -> tuple[LocationFix, Odometry]:
        d = tag - xy if rel is None else rel  # world (x, y) = paper (y, x) at heading 0
        return (LocationFix(float(d[1]), float(d[0]), (0.0, 0.0), 0.88, np.zeros(1), ("low_confidence",)),
                Odometry(xy, 0.0, np.eye(2) * 1e-4, 0.0, 0.0))

    first, second = np.array([0.0, 0.2]), np.array([0.0, 0.4])
    assert not controller._confirmed_near(*seen_from(first))
    assert controller._nrp_candidate is not None  # the far move creeps meanwhile
    assert controller._confirmed_near(*seen_from(second))
    following = ApproachController(None)  # type: ignore[arg-type]
    ahead = np.array([0.1, 0.8])  # the same offset from every pose: the estimate moves with the robot
    assert not following._confirmed_near(*seen_from(first, ahead))
    assert not following._confirmed_near(*seen_from(second, ahead))


def test_a_path_a_wall_stopped_is_not_followed_again_from_there() -> None:
    """Following a reflection ends at its wall (POLO Fig. 24): from there the image's path is passed over
    for the next one, elsewhere it is not."""
    from polo.localize.fusion import PathBearings

    controller = ApproachController(None)  # type: ignore[arg-type]
    spot = np.array([2.0, 0.5])
    image, direct = np.deg2rad(60.0), np.deg2rad(-40.0)
    controller._walls.append((spot, image + np.deg2rad(3.0)))
    controller.path_fixes.append(PathBearings(spot + [0.05, 0.0], np.eye(2) * 1e-4, np.array([image, direct]), 0.04))
    assert controller._open_bearing(image, 0.0) == pytest.approx(direct)
    assert controller._open_bearing(direct, 0.0) == pytest.approx(direct)
    controller.path_fixes.append(PathBearings(spot - [2.0, 0.0], np.eye(2) * 1e-4, np.array([image, direct]), 0.04))
    assert controller._open_bearing(image, 0.0) == pytest.approx(image)


def test_the_final_move_is_made_from_near_looks_fused_over_poses() -> None:
    """Near the tag the controller takes its looks from 9 distinct poses on the way to the probe point, fuses
    their NRP fixes by `NearFusion` with the odometry mapping them, takes 3 closing looks close_m in front of that
    position, fuses them the same way and stops within 10 cm in front of the tag (the truth is only read here)."""
    from polo.evaluation import channel_meter

    setup = prepare(load_array(), "room", 4)
    locator = Locator(setup.array, setup.calibration)
    rng = np.random.default_rng(11)
    tag = np.array([0.35, 1.0])
    robot = EmulatedRobot(setup.scene, rng)
    controller = ApproachController(locator)
    phases, true_xy = [], []
    for _ in range(30):
        true_xy.append(robot.true_xy_m.copy())
        snap = channel_meter(setup.physics, robot.view()).snapshot(np.r_[tag - robot.true_xy_m, 0.0], 8, rng)
        odo = robot.odometry()
        cmd = controller.update(locator.locate(snap) if snap.valid else None, snap if snap.valid else None, odo)
        phases.append(cmd.phase)
        robot.drive(cmd.body_direction_rad(odo.heading_rad), cmd.distance_m)
        if cmd.done:
            break
    assert cmd.done and cmd.phase == "final"
    cfg = ApproachConfig()
    looks = np.array([look.xy_m for look in controller.looks])
    assert len(looks) == cfg.near_looks + cfg.close_looks
    assert np.min(np.linalg.norm(looks[1:] - looks[:-1], axis=1)) > 0.01  # every look from its own pose
    closing = np.array(true_xy[-cfg.close_looks:])  # the last updates took the closing looks
    assert np.all(np.abs(tag[1] - closing[:, 1] - cfg.close_m) < 0.05)  # from close_m in front of the tag
    assert cmd.estimate_cov_m2 is not None and np.all(np.linalg.eigvalsh(cmd.estimate_cov_m2) > 0)
    rel = tag - robot.true_xy_m
    assert np.hypot(*rel) < 0.10 and rel[1] > 0


def test_a_far_move_that_would_run_over_an_nrp_fix_goes_to_the_probe_point_instead() -> None:
    """A far move that would bring the array line within probe_m of a fair NRP fix (peak 0.92, closer than the
    near model's first row and so flagged outside it, as next to a wall) is not made: the robot backs off to the
    probe point in front of the fix instead. A fix ahead of the move, to the side of the array, or with a poor
    peak is not acted on."""
    from types import SimpleNamespace

    from polo.localize.nrp import LocationFix
    from polo.sdr.emulator.robot import Odometry

    controller = ApproachController(SimpleNamespace(array=load_array()))  # type: ignore[arg-type]
    odo = Odometry(np.zeros(2), 0.0, np.eye(2) * 1e-4, 0.0, 0.0)

    def fix(along_m: float, away_m: float, peak: float = 0.92) -> LocationFix:
        return LocationFix(away_m, along_m, (0.1, 0.0), peak, np.zeros(1), ("outside_near_model",))

    forward, sideways = ApproachCommand(0.0, 0.4, False, "far"), ApproachCommand(np.deg2rad(73.0), 0.4, False, "far")
    assert controller._runs_over(fix(-0.02, 0.08), forward, odo)
    assert controller._runs_over(fix(-0.13, 0.09), sideways, odo)  # the move's forward part reaches the tag
    assert controller._runs_over(fix(0.0, 0.6), forward, odo)
    assert not controller._runs_over(fix(0.0, 0.9), forward, odo)  # still probe_m ahead after the move
    assert not controller._runs_over(fix(0.0, 0.2, peak=0.6), forward, odo)
    assert not controller._runs_over(fix(1.5, 0.2), forward, odo)  # beside the array, not in its way
    assert not controller._runs_over(fix(0.0, -0.2), forward, odo)  # behind the array
    probe = controller._probe_move(fix(-0.13, 0.09), sideways, odo)
    end = probe.distance_m * np.array([np.sin(probe.direction_rad), np.cos(probe.direction_rad)])
    assert np.allclose(end, [-0.13, 0.09 - ApproachConfig().probe_m])  # along, away: world x, y at heading 0
    assert controller.near_m is None  # not yet in the near range: the next fix confirms it


def _is_sidestep(cmd: ApproachCommand, bearing: float, cfg: ApproachConfig = ApproachConfig()) -> bool:
    """Whether ``cmd`` is the sidestep from a robot held on ``bearing``: sidestep_m across it, backing off by
    sidestep_back_rad from square to it."""
    move = cmd.distance_m * np.array([np.sin(cmd.direction_rad - bearing), np.cos(cmd.direction_rad - bearing)])
    return bool(abs(move[0]) == pytest.approx(cfg.sidestep_m)
                and move[1] == pytest.approx(-cfg.sidestep_m * np.tan(cfg.sidestep_back_rad)))


def test_moves_an_obstacle_stops_on_the_way_to_the_tag_call_for_a_sidestep() -> None:
    """Two moves in a row towards the tag that an obstacle stopped (an NLOS blocker) give a sideways move of
    sidestep_m across the bearing, backing off a little, dropping a near estimate beyond the obstacle; a sideways
    move a wall beside the robot stopped does not count, and a blocked sidestep turns the next one to the other
    side."""
    from polo.localize.locator import Fix
    from polo.sdr.emulator.robot import Odometry

    cfg = ApproachConfig()
    controller = ApproachController(None)  # type: ignore[arg-type]  # no locator: the sidestep needs no fix
    xy, bearing = np.array([1.0, 1.0]), 0.3
    odo = Odometry(xy, 0.0, np.eye(2) * 1e-4, 0.0, 1.0)
    controller._last_bearing, controller.near_m = bearing, xy + [0.0, 0.5]

    def blocked_move(direction_rad: float) -> None:
        controller._last_move, controller._last_direction = (xy.copy(), 0.4), direction_rad

    blocked_move(bearing + 1.5)  # sideways into a wall beside the robot
    controller._count_stuck(xy)
    assert controller._stuck == 0
    blocked_move(bearing + 0.2)
    controller._count_stuck(xy)
    assert controller._stuck == 1
    blocked_move(bearing - 0.2)
    cmd = controller.update(Fix("tag", False, None, None), object(), odo)  # type: ignore[arg-type]
    assert _is_sidestep(cmd, bearing, cfg) and controller.near_m is None
    side = controller._side
    controller._count_stuck(xy)  # the sidestep did not move: a wall on that side
    assert controller._side == -side and controller._stuck == 0


def test_a_covariance_long_along_the_bearing_calls_for_a_bounded_sideways_detour() -> None:
    from polo.localize.fusion import FusedPosition

    cfg = ApproachConfig()
    controller = ApproachController(None)  # type: ignore[arg-type]  # only the covariance rule
    bearing = np.deg2rad(10.0)
    u = np.array([np.sin(bearing), np.cos(bearing)])
    across = np.array([u[1], -u[0]])
    r = 4.0
    cov = 1.2**2 * np.outer(u, u) + 0.08**2 * np.outer(across, across)  # long along the line of sight
    controller.fused = FusedPosition(r * u, cov, (0, 1, 2), (), 3, False, "range not yet observable")
    move = controller._detour(np.zeros(2), bearing)
    assert move is not None
    direction, length = move
    assert abs(np.sin(direction - bearing)) == pytest.approx(1.0, abs=1e-6)  # square to the bearing
    assert length == pytest.approx(np.clip(0.08 / cfg.detour_relative_std, cfg.detour_min_m, cfg.detour_max_m))
    assert controller._detour(np.array([0.3, 0.0]), bearing) is None  # one detour per detour_spacing_m
    assert controller._detour(np.array([1.5, 0.0]), bearing) is not None
    round_cov = ApproachController(None)  # type: ignore[arg-type]
    round_cov.fused = FusedPosition(r * u, np.eye(2) * 0.5**2, (0, 1, 2), (), 3, False)
    assert round_cov._detour(np.zeros(2), bearing) is None
    across_cov = ApproachController(None)  # type: ignore[arg-type]
    across_cov.fused = FusedPosition(r * u, 1.2**2 * np.outer(across, across) + 0.08**2 * np.outer(u, u), (0, 1, 2),
                                     (), 3, False)
    assert across_cov._detour(np.zeros(2), bearing) is None  # the range is known, the bearing is not



def test_a_path_that_led_out_of_reach_is_passed_over_from_where_the_tag_last_answered() -> None:
    """The tag stops answering after a far move along a path: the robot goes back to the pose of the last fix
    and no longer follows that path from there; if it leads out of reach again it is followed on."""
    from polo.localize.fusion import PathBearings
    from polo.sdr.emulator.robot import Odometry

    controller = ApproachController(None)  # type: ignore[arg-type]  # only the bookkeeping of the replies
    answered, away = np.array([0.5, 1.0]), np.array([0.1, 1.3])
    image, direct = np.deg2rad(-50.0), np.deg2rad(20.0)
    controller._answered_xy, controller._last_bearing = answered.copy(), image
    controller._misses = 1
    cmd = controller._no_reply(Odometry(away, 0.0, np.eye(2) * 1e-4, 0.0, 1.0))
    assert cmd.phase == "no-reply" and cmd.distance_m == pytest.approx(0.5)
    assert np.allclose(away + cmd.distance_m * np.array([np.sin(cmd.direction_rad), np.cos(cmd.direction_rad)]),
                       answered)
    controller.path_fixes.append(PathBearings(answered, np.eye(2) * 1e-4, np.array([image, direct]), 0.04))
    assert controller._open_bearing(image, 0.0) == pytest.approx(direct)
    controller._misses = 1  # silent again along the same path from the same place: go on along it
    cmd = controller._no_reply(Odometry(away, 0.0, np.eye(2) * 1e-4, 0.0, 1.0))
    assert cmd.direction_rad == pytest.approx(image) and cmd.distance_m == pytest.approx(ApproachConfig().far_step_m)


def test_a_recognised_path_far_off_broadside_is_followed_only_without_another() -> None:
    from polo.localize.fusion import PathBearings

    controller = ApproachController(None)  # type: ignore[arg-type]
    side, ahead = np.deg2rad(72.0), np.deg2rad(-15.0)
    controller.path_fixes.append(PathBearings(np.zeros(2), np.eye(2) * 1e-4, np.array([side, ahead]), 0.04))
    assert controller._open_bearing(side, 0.0) == pytest.approx(ahead)
    assert controller._open_bearing(side, np.deg2rad(20.0)) == pytest.approx(side)  # turned: 52 deg off broadside
    controller.path_fixes.append(PathBearings(np.zeros(2), np.eye(2) * 1e-4, np.array([side]), 0.04))
    assert controller._open_bearing(side, 0.0) == pytest.approx(side)


def test_a_sidestep_takes_the_robot_from_a_cupboard_fronts_centre_line_past_it() -> None:
    """sidestep_m comes from the robot's own width (the array's 0.9 m support): from in front of the middle of
    a 1 m wide screen, one sidestep lets the robot drive on past it; 0.7 m, derived for a point robot, did not."""
    from polo.sdr.emulator.scene import Body

    scene = make_scene("room", seed=0)
    screen = Body((0.0, 1.5, 0.975), 0.0, 1.0, 0.0, 1.95)  # a cupboard front 1.5 m ahead, square to the heading
    for sidestep_m, clears in ((ApproachConfig().sidestep_m, True), (0.7, False)):
        robot = EmulatedRobot(scene, np.random.default_rng(0), RobotConfig(), (screen,))
        robot.drive(0.0, 1.2)  # short of the screen's clearance, on its centre line
        assert not robot.drive(np.pi / 2, sidestep_m).blocked
        assert robot.drive(0.0, 1.0).blocked is not clears


def _stuck_controller(xy: np.ndarray, bearing: float) -> ApproachController:
    """A controller (no locator) whose last move, towards ``bearing``, an obstacle stopped, after one such before."""
    controller = ApproachController(None)  # type: ignore[arg-type]  # the rules tested need no fix
    controller._last_bearing, controller._stuck = bearing, 1
    controller._last_move, controller._last_direction = (xy.copy(), 0.4), bearing + 0.1
    return controller


def test_moves_an_obstacle_stops_while_the_tag_does_not_answer_call_for_a_sidestep_too() -> None:
    """A tag the obstacle shadows does not answer: the moves along the last bearing that the obstacle stopped
    still call for the sidestep (the no-reply rules alone kept pushing into it until the steps ran out)."""
    from polo.sdr.emulator.robot import Odometry

    xy, bearing = np.array([1.0, 1.0]), 0.3
    controller = _stuck_controller(xy, bearing)
    cmd = controller.update(None, None, Odometry(xy, 0.0, np.eye(2) * 1e-4, 0.0, 1.0))
    assert _is_sidestep(cmd, bearing)


@pytest.mark.parametrize("closing", [False, True])
def test_looks_whose_fused_position_an_obstacle_kept_the_robot_from_end_in_a_sidestep(closing: bool) -> None:
    """The round's last move stopped short with the looks' fused position still well beyond where the round was
    to end (probe_m, close_m for the closing looks): the position is behind an obstacle, so the looks are dropped
    for a sidestep; stopped nearer than that, the round goes on as usual."""
    from polo.sdr.emulator.robot import Odometry

    cfg = ApproachConfig()
    xy, bearing = np.array([1.0, 1.0]), 0.0
    goal_m = cfg.close_m if closing else cfg.probe_m
    odo = Odometry(xy, 0.0, np.eye(2) * 1e-4, 0.0, 1.0)
    for ahead_m, held in ((goal_m + cfg.nrp_consistent_move_m + 0.05, True), (goal_m + 0.05, False)):
        controller = _stuck_controller(xy, bearing)
        controller.near_m = xy + [0.0, ahead_m]
        controller.looks = [NearLook(None, xy.copy(), 0.0, np.eye(2) * 1e-4)] * 3  # type: ignore[arg-type]
        controller._round_start = 1 if closing else 0
        controller.fused_near = lambda c=controller: (c.near_m, np.eye(2) * 1e-4)  # type: ignore[method-assign]
        cmd = controller._end_round(odo)
        assert (_is_sidestep(cmd, bearing, cfg) and not controller.looks) is held
        assert (cmd.phase == "far") is held


def test_near_moves_an_obstacle_stops_short_of_their_estimate_count_as_stuck() -> None:
    """A move towards a near estimate (NRP fixes behind the nlos screen) heads for that estimate, not for the last
    far bearing: stopped short, it counts towards the sidestep (no rule counted it, and the robot pushed into the
    screen until the steps ran out); the near looks' moves do not (their own rule, `_held_back`)."""
    xy, towards = np.array([1.0, 1.0]), 0.3
    estimate = xy + 0.9 * np.array([np.sin(towards), np.cos(towards)])
    controller = _stuck_controller(xy, -0.7)  # the last far bearing, 58 deg off the near move
    near = ApproachCommand(towards, 0.1, False, "near", estimate)
    assert controller._aim_rad(near, xy) == pytest.approx(towards)
    controller._last_direction, controller._last_aim = towards, controller._aim_rad(near, xy)
    controller._count_stuck(xy)
    assert controller._stuck == 2
    controller._look_targets = [estimate]
    assert controller._aim_rad(near, xy) is None


def test_a_sidestep_then_the_pass_take_the_robot_past_a_turned_screen() -> None:
    """Held in front of a cupboard front turned 15 deg from square to its bearing (the nlos screen faces the
    robot's start, not the robot), the robot sidesteps away from the face (square to the bearing, the sidestep ran
    into it and went nowhere), passes the screen along the bearing, and then drives to the tag behind it unhindered;
    a pass that the obstacle stops calls for the next sidestep on the same side at once."""
    from polo.sdr.emulator.robot import Odometry
    from polo.sdr.emulator.scene import Body, Scene

    screen = Body((0.0, 1.5, 0.975), float(np.deg2rad(195.0)), 1.0, 0.0, 1.95)  # faces the start, turned 15 deg
    tag = np.array([0.0, 1.5]) + 1.5 * np.array([np.sin(np.deg2rad(15.0)), np.cos(np.deg2rad(15.0))])
    exact = RobotConfig(scale_std=0.0, step_noise_m_per_sqrt_m=0.0, heading_rate_std_rad_per_m=0.0,
                        heading_walk_rad_per_sqrt_m=0.0)
    robot = EmulatedRobot(Scene("lab", bounds_m=((-6.0, 6.0), (-2.0, 8.0))), np.random.default_rng(0), exact,
                          (screen,))
    assert robot.drive(0.0, 3.0).blocked
    controller = _stuck_controller(robot.odometry().xy_m, 0.0)
    sidestep = controller.update(None, None, robot.odometry())
    assert _is_sidestep(sidestep, 0.0)
    assert not robot.drive(sidestep.body_direction_rad(0.0), sidestep.distance_m).blocked
    passing = controller.update(None, None, robot.odometry())
    cfg = ApproachConfig()
    assert passing.direction_rad == pytest.approx(0.0)
    assert passing.distance_m == pytest.approx(cfg.pass_m + cfg.sidestep_m * np.tan(cfg.sidestep_back_rad))
    assert not robot.drive(passing.body_direction_rad(0.0), passing.distance_m).blocked
    goal = tag - np.array([0.0, cfg.standoff_m]) - robot.true_xy_m
    assert not robot.drive(float(np.arctan2(goal[0], goal[1])), float(np.hypot(*goal))).blocked

    held = _stuck_controller(np.zeros(2), 0.0)  # the pass, towards bearing 0, went nowhere
    held._pass_rad, held._passed, held._side, held._stuck = 0.0, True, -1.0, 0
    again = held.update(None, None, Odometry(np.zeros(2), 0.0, np.eye(2) * 1e-4, 0.0, 1.0))
    assert _is_sidestep(again, 0.0) and np.sin(again.direction_rad) < 0  # the same side



def test_a_pass_that_would_run_over_a_tag_called_near_is_dropped() -> None:
    """The pass after a sidestep is made blind to the fix; where the near/far rule calls the tag near and NRP puts
    it in the pass's way (measured in the corridor: 0.5 m ahead, and the pass drove 0.98 m past it), the pass is
    dropped and the approach goes on from the fix; a near tag beside the pass's way leaves it due."""
    from types import SimpleNamespace

    from polo.localize.locator import Fix
    from polo.localize.nrp import LocationFix
    from polo.sdr.emulator.robot import Odometry

    odo = Odometry(np.zeros(2), 0.0, np.eye(2) * 1e-4, 0.0, 1.0)

    def near_fix(along_m: float, away_m: float) -> Fix:
        location = LocationFix(x_paper_m=away_m, y_paper_m=along_m, reference_m=(0.0, 0.0), peak=0.95,
                               gamma=np.zeros((1, 1)))
        return Fix("E200", True, None, location)

    def due() -> ApproachController:
        controller = ApproachController(SimpleNamespace(array=load_array()))
        controller._pass_rad, controller._passed = 0.0, False
        return controller

    ahead = due()
    assert ahead._around(odo, near_fix(0.0, 0.5)) is None and ahead._pass_rad is None
    beside = due()
    passing = beside._around(odo, near_fix(1.5, 0.5))
    assert passing is not None and passing.direction_rad == pytest.approx(0.0) and passing.distance_m > 0.9

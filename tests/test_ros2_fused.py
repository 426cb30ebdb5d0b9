"""Far fixes and odometry to fused positions: the object found where it is, from bearings seen along a drive."""

import math

import numpy as np

from polo.ros2.convert import ArrayPose
from polo.ros2.fused import OdometryFusion

OBJECT = np.array([1.5, 3.0])


def _pose(x: float, y: float, heading_deg: float) -> ArrayPose:
    return ArrayPose(np.array([x, y]), math.radians(heading_deg), np.eye(2) * 1e-4, math.radians(0.5), 0.0)


def _far_fix(pose: ArrayPose, error_deg: float = 0.0) -> dict:
    """The fix an array at ``pose`` reports (its direction from broadside, world bearing = heading + theta)."""
    d = OBJECT - pose.xy_m
    world = math.atan2(d[0], d[1])
    return {"epc": "E2000000000000000000000A", "mode": "far", "theta_deg": math.degrees(world - pose.heading_rad)
            + error_deg, "theta_std_deg": 1.0}


def test_bearings_from_a_drive_meet_at_the_object() -> None:
    fusion = OdometryFusion()
    poses = [_pose(0.0, 0.0, 0.0), _pose(0.4, 0.3, 10.0), _pose(0.8, 0.5, 25.0), _pose(0.9, 1.0, 20.0)]
    fused = None
    for k, pose in enumerate(poses):
        fused = fusion.add(_far_fix(pose, error_deg=(-1) ** k * 0.5), pose)
    assert fused is not None and fused.observable
    assert np.hypot(*(fused.position_m - OBJECT)) < 0.1


def test_an_odometry_jump_drops_the_bearings_before_it_and_near_fixes_add_none() -> None:
    fusion = OdometryFusion()
    for pose in (_pose(0.0, 0.0, 0.0), _pose(0.5, 0.2, 15.0)):
        fusion.add(_far_fix(pose), pose)
    assert len(fusion.bearings["E2000000000000000000000A"]) == 2
    pose = _pose(0.7, 0.4, 20.0)
    assert fusion.add(_far_fix(pose), pose, jumps=1) is None  # one bearing left: nothing to triangulate
    assert len(fusion.bearings["E2000000000000000000000A"]) == 1
    assert fusion.add({"epc": "E2000000000000000000000A", "mode": "near", "x_m": 0.1, "y_m": 0.7}, pose, 1) is None


def test_with_the_fixes_paths_the_tag_is_found_behind_a_stronger_reflection() -> None:
    """Fixes whose strongest path is a wall's mirror image (LOS shadowed) still fuse to the tag: the rays of
    every path meet at the tag and at its image, and the tag is the nearer."""
    image = np.array([2 * 3.0 - OBJECT[0], OBJECT[1]])  # the wall x = 3 m
    fusion = OdometryFusion()
    fused = None
    for k in range(8):
        pose = _pose(0.15 * k, 0.12 * k, 0.0)
        seen = [math.degrees(math.atan2(*(s - pose.xy_m))) + (-1) ** k * 0.3 for s in (image, OBJECT)]
        record = _far_fix(pose) | {"theta_deg": seen[0], "paths_deg": seen}
        fused = fusion.add(record, pose)
    assert fused is not None and fused.observable
    assert np.hypot(*(fused.position_m - OBJECT)) < 0.2

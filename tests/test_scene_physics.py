"""Scene physics: finite plates by physical optics, slabs, P.2040 materials, ceiling, diffuse scattering, the robot
body in the MoM model."""

import numpy as np
import pytest

from polo.array import load_array
from polo.sdr.emulator.physics import ArrayPhysics
from polo.sdr.emulator.robot import EmulatedRobot, RobotBody, RobotConfig, scene_seen_from
from polo.sdr.emulator.scene import (
    CONCRETE,
    METAL,
    PLASTERBOARD,
    SPEED_OF_LIGHT_M_S,
    Body,
    Horizontal,
    Scene,
    Wall,
    dipole_ez,
    fresnel_te,
    make_scene,
    slab,
)

F_HZ = 922e6
K = 2 * np.pi * F_HZ / SPEED_OF_LIGHT_M_S
LAMBDA = 2 * np.pi / K
CUPBOARD = Body((0.0, 3.0, 0.0), np.pi, 1.0, 0.0, 1.95)      # a free-standing metal plate in y = 3, facing -y


def plate_field(scene: Scene, src: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """The bodies' part of the field (B, M), without the LOS."""
    return sum(b.field.sum(axis=1) for b in scene.paths(src, pts, K, F_HZ) if b.kind == "body")


def kirchhoff(src: np.ndarray, pt: np.ndarray, width: float, height: float, y_plate: float) -> complex:
    """Brute-force PO (Fresnel-Kirchhoff) integral of the image source over a plate in y = y_plate, Gamma = -1."""
    step = LAMBDA / 24
    xs = np.arange(-width / 2 + step / 2, width / 2, step)
    zs = np.arange(-height / 2 + step / 2, height / 2, step)
    gx, gz = np.meshgrid(xs, zs)
    q = np.column_stack([gx.ravel(), np.full(gx.size, y_plate), gz.ravel()])
    r1 = np.linalg.norm(q - src, axis=1)
    r2 = np.linalg.norm(q - pt, axis=1)
    oblique = (np.abs(q[:, 1] - src[1]) / r1 + np.abs(q[:, 1] - pt[1]) / r2) / 2
    return complex(-1j / LAMBDA * np.sum(np.exp(-1j * K * (r1 + r2)) / (r1 * r2) * oblique) * step * step)


@pytest.mark.parametrize("src, pt", [
    ((0.3, 1.0, 0.0), (-0.2, 0.0, 0.0)),     # near specular, 2-3 m
    ((1.5, 0.5, 0.1), (0.8, 0.0, 0.0)),      # oblique
    ((2.0, 1.0, 0.0), (-2.5, 0.0, 0.0)),     # specular point beyond the plate's edge
])
def test_plate_reflection_is_physical_optics(src, pt):
    scene = Scene("plate", scatterers=(CUPBOARD,))
    s, p = np.array(src), np.array(pt)
    got = plate_field(scene, s[None], p[None])[0, 0]
    ref = kirchhoff(s, p, 1.0, 1.95, 3.0)
    assert abs(got - ref) < 0.2 * abs(ref) + 0.02 * abs(1.0 / np.linalg.norm(p - s))


def test_a_plate_never_returns_more_than_its_specular_image():
    scene = Scene("plate", scatterers=(CUPBOARD,))
    rng = np.random.default_rng(0)
    src = np.column_stack([rng.uniform(-6, 6, 400), rng.uniform(-3, 2.9, 400), rng.uniform(-0.3, 0.3, 400)])
    pt = np.array([[0.0, 0.0, 0.0]])
    got = np.abs(plate_field(scene, src, pt)[:, 0])
    image = src.copy()
    image[:, 1] = 6.0 - image[:, 1]
    bound = 1.0 / np.linalg.norm(image - pt, axis=1)
    assert np.all(got <= 1.4 * bound)          # the Fresnel ripple of two edges, |D| <= 1.17 each
    # an isotropic 1-3 m^2 point scatterer would return sqrt(sigma / 4 pi) / (r1 r2): next to the plate that
    # is several times the LOS; the plate gives at most its image
    near = np.array([[0.0, 2.8, 0.0]])
    los = 1.0 / 2.8
    assert abs(plate_field(scene, near, pt)[0, 0]) < los


def test_far_plate_has_the_physical_optics_rcs():
    small = Body((0.0, 40.0, 0.0), np.pi, 0.3, 0.0, 0.3)
    scene = Scene("plate", scatterers=(small,))
    pt = np.array([[0.0, 0.0, 0.0]])
    got = abs(plate_field(scene, pt + [0.01, 0.0, 0.0], pt)[0, 0])
    sigma = 4 * np.pi * (0.3 * 0.3) ** 2 / LAMBDA**2          # monostatic PO RCS of a flat plate
    assert got == pytest.approx(np.sqrt(sigma / (4 * np.pi)) / 40.0**2, rel=0.03)


def test_plates_reflect_only_to_their_front():
    scene = Scene("plate", scatterers=(CUPBOARD,))
    behind = np.array([[0.0, 4.0, 0.0]])
    assert scene.field(behind, np.array([[0.0, 0.0, 0.0]]), K, F_HZ)[0, 0] == pytest.approx(
        Scene("free").field(behind, np.array([[0.0, 0.0, 0.0]]), K, F_HZ)[0, 0])


def test_p2040_materials_and_slabs():
    eps = CONCRETE.permittivity(1e9)
    assert eps.real == pytest.approx(5.24) and -eps.imag == pytest.approx(17.98 * 0.0462)
    assert PLASTERBOARD.permittivity(1e9).real == pytest.approx(2.73)
    cos_i = np.array([1.0, 0.6, 0.2])
    thick = slab(fresnel_te, cos_i, CONCRETE.permittivity(F_HZ), 5.0, F_HZ)       # a lossy slab, 5 m thick
    assert np.allclose(thick, fresnel_te(cos_i, CONCRETE.permittivity(F_HZ)), atol=1e-6)
    normal, eps = np.array([1.0]), PLASTERBOARD.permittivity(F_HZ)
    film, board = (abs(slab(fresnel_te, normal, eps, d, F_HZ)[0]) for d in (0.001, 0.0125))
    assert film < 0.03 < board < abs(fresnel_te(normal, eps)[0])      # thin boards are weaker than a half-space
    assert np.allclose(fresnel_te(cos_i, METAL.permittivity(F_HZ)), -1.0, atol=1e-3)


def test_metal_ceiling_is_a_positive_image():
    scene = Scene("lid", ceiling=Horizontal(2.0, METAL))
    src, pts = np.array([[0.5, 2.0, 0.0]]), np.array([[0.0, 0.0, 0.1]])
    image = np.array([0.5, 2.0, 4.0])
    d_los, d_img = pts - src[0], pts - image
    expect = dipole_ez(d_los, np.linalg.norm(d_los, axis=1), K) + dipole_ez(d_img, np.linalg.norm(d_img, axis=1), K)
    assert np.allclose(scene.field(src, pts, K, F_HZ)[0], expect, rtol=1e-4)


def test_diffuse_tiles_scatter_s_squared_of_the_incident_power():
    s = 0.4
    wall = Wall((0.0, 5.0, 0.0), (0.0, -1.0, 0.0), METAL, None, s)
    scene = Scene("rough", walls=(wall,), bounds_m=((-0.5, 0.5), (-10.0, 5.0)))
    centres, normals, weight, _ = scene.diffuse_tiles()
    assert np.all(normals[:, 1] == -1.0) and weight.sum() == pytest.approx(s**2 * 1.0 * 5.0)
    # Lambertian: the power through a hemisphere around the wall is S^2 times what its tiles intercept
    src = np.array([[0.0, 1.0, 0.0]])
    th = np.radians(np.linspace(0.5, 89.5, 90))
    ph = np.radians(np.linspace(0.5, 359.5, 180))
    t, p = np.meshgrid(th, ph, indexing="ij")
    far = 200.0
    pts = np.column_stack([(far * np.sin(t) * np.cos(p)).ravel(), (5.0 - far * np.cos(t)).ravel(),
                           (far * np.sin(t) * np.sin(p)).ravel()])
    blocks = {b.kind: b for b in scene.paths(src, pts, K, F_HZ)}
    diffuse = blocks["diffuse"].field
    # E_z only: undo the z-projection of what each tile re-radiates to integrate the total power
    dz = (pts[None, :, 2] - centres[:, None, 2]) / np.linalg.norm(pts[None] - centres[:, None], axis=-1)
    per_tile = np.abs(diffuse[0] / (1 - dz**2)) ** 2 * far**2
    d_omega = np.sin(t).ravel() * np.radians(1.0) * np.radians(2.0)
    scattered = per_tile @ d_omega
    d1 = centres - src[0]
    r1 = np.linalg.norm(d1, axis=1)
    intercepted = weight * (d1[:, 1] / r1) * (1 - (d1[:, 2] / r1) ** 2) ** 2 / r1**2
    assert scattered == pytest.approx(intercepted, rel=0.03)


def test_bodies_keep_objects_out_and_move_with_the_robot():
    room = make_scene("room", seed=2)
    body = room.scatterers[0]
    assert not room.inside(np.array(body.center_m[:2]))
    seen = scene_seen_from(room, np.array([1.0, 0.5]))
    assert seen.scatterers[0].center_m[0] == pytest.approx(body.center_m[0] - 1.0)
    assert seen.field(np.array([[0.0, 2.0, 0.0]]), np.array([[-1.0, -0.5, 0.0]]), K, F_HZ)[0, 0] == pytest.approx(
        room.field(np.array([[1.0, 2.5, 0.0]]), np.array([[0.0, 0.0, 0.0]]), K, F_HZ)[0, 0])


@pytest.fixture(scope="module")
def mounted() -> ArrayPhysics:
    return ArrayPhysics.build(load_array(), seed=0, mount=RobotBody())


def test_robot_body_is_in_the_mom_model_and_shadows_the_back(mounted):
    bare = ArrayPhysics.build(load_array(), seed=0)
    n = bare.array.count
    states = np.vstack([np.zeros(n, dtype=bool), np.eye(n, dtype=bool)])
    free = Scene("free")

    def front_to_back_db(physics: ArrayPhysics) -> float:
        front, back = (physics.received(np.array(p), free, states) for p in ([0.0, 3.0, 0.0], [0.0, -3.0, 0.0]))
        return float(20 * np.log10(np.abs(front[1:] - front[0]).mean() / np.abs(back[1:] - back[0]).mean()))

    assert front_to_back_db(mounted) > 12.0 > 3.0 > front_to_back_db(bare)
    # the reduction still equals a direct NEC solve of the whole structure, body included
    structure = mounted.structure
    v = mounted.applied_field(np.array([[1.0, 2.5, 0.0]]), make_scene("room").without_drift())[0]
    v = v * structure.segment_lengths_m
    loads = mounted.port_loads_ohm(states[:2])[1]
    direct = structure.direct_solve(v, loads)[structure.port_segments]
    reduced = mounted.nport.port_currents(mounted.nport.open_circuit_voltages(v), loads)
    assert np.abs(reduced - direct).max() < 1e-6 * np.abs(direct).max()


def test_the_robot_stops_short_of_furniture():
    cupboard = Body((0.0, 2.0, 0.0), np.pi, 1.0, 0.5, 1.95)
    robot = EmulatedRobot(Scene("lab", scatterers=(cupboard,), bounds_m=((-5.0, 5.0), (-5.0, 5.0))),
                          np.random.default_rng(0))
    clearance = RobotConfig().clearance_m
    assert robot.reach_m(0.0) == pytest.approx(1.75 - clearance)          # its front face is at y = 1.75
    # beside it: only the wall, which the array's support keeps its clearance from with its end
    assert robot.reach_m(np.pi / 2) == pytest.approx(5.0 - RobotConfig().half_width_m - clearance)
    assert robot.reach_m(-np.pi / 2) == pytest.approx(5.0 - RobotConfig().half_width_m - clearance)
    move = robot.drive(0.0, 3.0)
    assert move.blocked and robot.true_xy_m[1] == pytest.approx(1.75 - clearance)
    # 0.8 m off its centre line the array centre would clear it; the support's end, 0.45 m further out, does not
    beside = EmulatedRobot(Scene("lab", scatterers=(cupboard,), bounds_m=((-5.0, 5.0), (-5.0, 5.0))),
                           np.random.default_rng(0), true_xy_m=np.array([0.8, 0.0]))
    assert beside.reach_m(0.0) == pytest.approx(1.75 - clearance)


def test_a_robot_an_obstacle_stopped_stays_stopped():
    """Stopped on the boundary of the space it keeps clear, the robot is not let through by rounding: its next move
    towards the body, straight or after a step aside, goes nowhere; along the body and away from it it is free."""
    screen = Body((0.0, 1.5, 0.975), 0.0, 1.0, 0.0, 1.95)
    robot = EmulatedRobot(make_scene("room", seed=0), np.random.default_rng(0), obstacles=(screen,))
    assert robot.drive(0.0, 2.0).blocked
    assert robot.drive(0.0, 1.0).distance_m == pytest.approx(0.0)
    robot.drive(np.pi / 2, 0.05)
    assert robot.drive(0.0, 1.0).distance_m == pytest.approx(0.0)
    assert robot.drive(np.pi / 2, 0.3).distance_m == pytest.approx(0.3)
    assert robot.drive(np.pi, 0.3).distance_m == pytest.approx(0.3)


@pytest.mark.parametrize("facing_deg", [0.0, 28.0, 45.0, 69.0])
def test_the_robot_is_stopped_where_its_footprint_meets_a_turned_screen(facing_deg):
    """The robot (its footprint the array's support grown by its clearance, `RobotConfig.margins_m`) drives past
    and into a cupboard front turned by ``facing_deg``: it stops where its footprint first touches the screen,
    found here by brute force (points along the screen against the footprint's rectangle at each pose), not up to
    0.45 m before, as the screen's own slabs alone held it off the corners of a turned screen."""
    screen = Body((0.0, 1.5, 0.975), float(np.deg2rad(facing_deg)), 1.0, 0.0, 1.95)
    side = np.array([np.cos(np.deg2rad(facing_deg)), -np.sin(np.deg2rad(facing_deg))])
    plate = np.array([0.0, 1.5]) + np.linspace(-0.5, 0.5, 501)[:, None] * side
    margins = RobotConfig().margins_m()
    for start_x in (-1.6, -1.0, 0.0, 0.9, 1.4):
        for direction in (0.0, np.deg2rad(30.0), np.deg2rad(-30.0)):
            u = np.array([np.sin(direction), np.cos(direction)])
            poses = np.array([start_x, 0.0]) + np.arange(0.0, 3.0, 0.002)[:, None] * u
            touch = np.all(np.abs(plate[None] - poses[:, None]) <= margins, axis=-1).any(axis=1)
            truth = 0.002 * int(np.argmax(touch)) if touch.any() else np.inf
            robot = EmulatedRobot(Scene("lab", bounds_m=((-20.0, 20.0), (-20.0, 20.0))), np.random.default_rng(0),
                                  obstacles=(screen,), true_xy_m=np.array([start_x, 0.0]))
            reach = robot.reach_m(direction)
            assert reach > 3.0 if np.isinf(truth) else reach == pytest.approx(truth, abs=0.003)

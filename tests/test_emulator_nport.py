"""The N-port reduction against direct NEC solves, and the physics built on it."""

import numpy as np
import pytest

from polo.array import load_array
from polo.errors import PoloError
from polo.sdr.emulator.physics import RECEIVER_LOAD_OHM, ArrayPhysics
from polo.sdr.emulator.scene import make_scene


@pytest.fixture(scope="module")
def physics():
    return ArrayPhysics.build(load_array(), seed=3)


SOURCES_M = np.array([[0.0, 0.4, 0.0], [-0.35, 0.6, 0.02], [3.0, 4.0, 0.0], [-4.5, 1.7, 0.1]])


def some_states(n: int) -> np.ndarray:
    states = np.vstack([np.zeros(n, dtype=bool), np.eye(n, dtype=bool)[[0, 5, n - 1]]])
    mixed = np.zeros(n, dtype=bool)
    mixed[::3] = True
    return np.vstack([states, mixed])


@pytest.mark.parametrize("scene_name", ["outdoor", "room"])
def test_port_currents_match_direct_nec_solves(physics, scene_name):
    scene = make_scene(scene_name).without_drift()
    structure = physics.structure
    v_seg = physics.applied_field(SOURCES_M, scene) * structure.segment_lengths_m
    for loads in physics.port_loads_ohm(some_states(physics.array.count)):
        for v in v_seg:
            direct = structure.direct_solve(v, loads)[structure.port_segments]
            reduced = physics.nport.port_currents(physics.nport.open_circuit_voltages(v), loads)
            assert np.abs(reduced - direct).max() < 1e-6 * np.abs(direct).max()


def test_received_is_the_receiver_load_voltage_of_a_direct_solve(physics):
    scene = make_scene("room").without_drift()
    states = some_states(physics.array.count)
    structure = physics.structure
    for src in SOURCES_M:
        got = physics.received(src, scene, states)
        v = physics.applied_field(src[None, :], scene)[0] * structure.segment_lengths_m
        for s, loads in enumerate(physics.port_loads_ohm(states)):
            rx = structure.direct_solve(v, loads)[structure.port_segments[-1]]
            assert got[s] == pytest.approx(RECEIVER_LOAD_OHM * rx, rel=1e-6)


def test_switching_one_element_changes_every_port_current(physics):
    # coupling: opening element 1 alone moves the currents on all other elements too
    scene = make_scene("outdoor").without_multipath().without_drift()
    v = physics.applied_field(SOURCES_M[2:3], scene)[0] * physics.structure.segment_lengths_m
    v_oc = physics.nport.open_circuit_voltages(v)
    states = some_states(physics.array.count)[:2]
    base, one_open = physics.nport.port_currents(v_oc, physics.port_loads_ohm(states))
    change = np.abs(one_open - base) / np.abs(base)
    assert np.all(change[1:] > 1e-3)


def test_build_is_memoised_and_seeded():
    array = load_array()
    assert ArrayPhysics.build(array, seed=1) is ArrayPhysics.build(array, seed=1)
    a, b = ArrayPhysics.build(array, seed=1), ArrayPhysics.build(array, seed=2)
    assert not np.allclose(a.element_lengths_m, b.element_lengths_m)
    spread = np.std(a.element_lengths_m / array.dipole_length_m - 1)
    assert 0.3 * array.length_spread_rel < spread < 3 * array.length_spread_rel
    flat = ArrayPhysics.build(array, seed=1, spread=False)
    assert np.allclose(flat.element_lengths_m, array.dipole_length_m)


def test_works_for_another_array_definition():
    array = load_array("strong-coupling")
    physics = ArrayPhysics.build(array)
    out = physics.received(np.array([1.0, 3.0, 0.0]), make_scene("corridor"), some_states(array.count), 0.5)
    assert out.shape == (5,) and np.all(np.isfinite(out))


def test_reader_carrier_steps_with_the_switch_state(physics):
    cw = physics.reader_cw(np.array([0.0, -0.15, 0.3]), make_scene("room"), some_states(physics.array.count))
    steps = np.abs(cw[1:] - cw[0]) / np.abs(cw[0])
    assert np.all(steps > 1e-4) and np.all(steps < 0.5)


def test_received_rounds_follow_the_exact_drift(physics):
    scene = make_scene("room")
    states = some_states(physics.array.count)
    offsets = np.arange(len(states)) * 50e-6
    src = SOURCES_M[2:4]
    t0 = np.array([[0.3], [1.7]])
    exact = physics.received_batch(src, scene, states, t0 + offsets)
    rounds = physics.received_rounds(src, scene, states, t0, offsets)[:, 0, :]
    drift = exact - physics.received_batch(src, scene.without_drift(), states, t0 + offsets)
    assert np.abs(rounds - exact).max() < 1e-3 * np.abs(drift).max()


@pytest.mark.parametrize("bad", [[np.nan, 1.0, 0.0], [0.0, 0.01, 0.0]])
def test_bad_source_positions_are_refused(physics, bad):
    with pytest.raises(PoloError):
        physics.received(np.array(bad), make_scene("outdoor"), some_states(physics.array.count))


def test_memo_tells_replaced_definitions_apart():
    import dataclasses

    array = load_array()
    longer = dataclasses.replace(array, dipole_length_m=0.14)       # same source text, other physics
    assert ArrayPhysics.build(longer).element_lengths_m.mean() > ArrayPhysics.build(array).element_lengths_m.mean()

"""The tag array as a physical scatterer: NEC model, N-port reduction and scene propagation together.

Model (EMULATOR.md, "The tag array: coupling from physics"):

- N thin-wire z-dipoles at the array's element positions, lengths L (1 + spread * n_i) with n_i ~ N(0, 1)
  drawn from ``seed`` (manufacturing spread), each loaded at its feed by the switch state.
- The receiver's pigtail antenna is a 0.47-lambda (resonant) z-dipole with a 50 ohm load at
  ``receiver.position_m``: the USRP's 50 ohm input behind a quarter-wave-class whip. It is port N+1 of
  the MoM model, so the fixed T-R paths (array to receiver) and the direct pickup come out of the solve.
- Support wires: the two 7 cm wires of each element run in the dipoles' symmetry plane (side by side
  at z = +-gap, along -y). The sources are z-dipoles in (about) the horizontal plane, so the solution
  is odd under z -> -z and the two wires carry equal and opposite currents: a transmission line, which
  does not radiate. They are therefore not meshed: the switch and chip sit at the feed and the wires
  are their (RF-decoupled) bias lines. Were they RF-connected to the feed, they would add an open stub
  (Z0 ~ 380 ohm, 0.22 lambda: -j85 ohm) in parallel with the load; that leaves the shorted base state
  almost unchanged (25 + j7 -> 27 - j1 ohm), and the base state is what sets the coupling CCC cannot
  remove (EMULATOR.md), while the open state only changes gamma_i, which CCC divides out (checked with
  NEC: d_v(theta) spread 0.68 instead of 0.75 cm, peak phase deviation 0.62 instead of 0.66 rad).
- Sources (object tag, reader) are z-dipoles; their field on every segment, with every image and
  scatterer of the scene (`polo.sdr.emulator.scene`), is the applied field of the MoM problem.
- Output: the voltage over the receiver's 50 ohm load, V = 50 * I_rx, for each switch state.

After `build` only small linear algebra runs: per switch state, one weight row g_s over the segments
(`NPortModel.port_weights`), then V_s = 50 * g_s . (E_z * dl) for any source.
"""

from __future__ import annotations

import numpy as np

from polo.array import ArrayDefinition
from polo.errors import PoloError
from polo.sdr.emulator.nec import WireDipole, WireStructure
from polo.sdr.emulator.nport import NPortModel
from polo.sdr.emulator.robot import RobotBody
from polo.sdr.emulator.scene import Scene

RECEIVER_LENGTH_WAVELENGTHS = 0.47
RECEIVER_RADIUS_M = 0.0005
RECEIVER_SEGMENTS = 11
RECEIVER_LOAD_OHM = 50.0
MIN_SOURCE_DISTANCE_M = 0.05

_BUILT: dict[tuple[str, int, bool, RobotBody | None], ArrayPhysics] = {}


# The emulated physical array unit (the seed of its manufacturing spread) that calibration, evaluations and
# recordings all measure, so that a calibration fits every emulated measurement.
UNIT_SEED = 0


class ArrayPhysics:
    """The physical array (one manufacturing draw) and its receiver, ready for fast per-state solves."""

    def __init__(self, array: ArrayDefinition, element_lengths_m: np.ndarray, structure: WireStructure,
                 nport: NPortModel) -> None:
        self.array = array
        self.element_lengths_m = element_lengths_m
        self.structure = structure
        self.nport = nport
        self._weights_cache: dict[bytes, np.ndarray] = {}
        # The static field on the wires per (source, scene): a stream renders the same scene block after block.
        self._field_cache: dict[tuple[bytes, Scene], np.ndarray] = {}

    @classmethod
    def build(cls, array: ArrayDefinition, *, seed: int = 0, spread: bool = True,
              mount: RobotBody | None = None) -> ArrayPhysics:
        """Model ``array`` with the length spread drawn from ``seed``, bare or on the robot body ``mount`` (in the
        MoM structure, so it is in every channel and in the calibration); memoised per (array, seed, spread,
        mount)."""
        # keyed on the physical fields too, so a dataclasses.replace'd definition is never confused
        key = (array.sha256 + repr((array.frequency_hz, array.count, array.spacing_m, array.dipole_length_m,
                                    array.wire_radius_m, array.segments, array.length_spread_rel,
                                    array.shorted_ohm, array.open_ohm, array.receiver_position_m)),
               int(seed), bool(spread), mount)
        if key not in _BUILT:
            rng = np.random.default_rng(seed)
            rel = array.length_spread_rel * rng.standard_normal(array.count) if spread else np.zeros(array.count)
            lengths = array.dipole_length_m * (1.0 + rel)
            dipoles = [WireDipole(tuple(map(float, p)), float(length), array.wire_radius_m, array.segments)
                       for p, length in zip(array.element_positions_m, lengths, strict=True)]
            dipoles.append(WireDipole(tuple(float(v) for v in array.receiver_position_m),
                                      RECEIVER_LENGTH_WAVELENGTHS * array.wavelength_m,
                                      RECEIVER_RADIUS_M, RECEIVER_SEGMENTS))
            structure = WireStructure(tuple(dipoles), array.frequency_hz, mount.wires() if mount is not None else ())
            _BUILT[key] = cls(array, lengths, structure, NPortModel.from_structure(structure))
        return _BUILT[key]

    @property
    def receiver_port(self) -> int:
        return self.array.count

    def port_loads_ohm(self, open_states: np.ndarray) -> np.ndarray:
        """Port loads (S, N+1) for switch states (S, N): open or shorted per element, 50 ohm receiver."""
        states = np.atleast_2d(np.asarray(open_states, dtype=bool))
        if states.shape[-1] != self.array.count:
            raise PoloError(f"open_states must have {self.array.count} columns, got {states.shape[-1]}")
        loads = np.where(states, self.array.open_ohm, self.array.shorted_ohm).astype(complex)
        return np.concatenate([loads, np.full((states.shape[0], 1), RECEIVER_LOAD_OHM, dtype=complex)], axis=1)

    def state_weights(self, open_states: np.ndarray) -> np.ndarray:
        """Rows (S, M): receiver-load voltage = row . (E_z * dl) on the M segments, for each state.

        Cached per distinct state (at most 2^N, in practice the N + 1 TCE states and a few more).
        """
        states = np.atleast_2d(np.asarray(open_states, dtype=bool))
        unique, inverse = np.unique(states, axis=0, return_inverse=True)
        missing = [row for row in unique if row.tobytes() not in self._weights_cache]
        if missing:
            g = self.nport.port_weights(self.port_loads_ohm(np.array(missing)), self.receiver_port)
            for row, weights in zip(missing, RECEIVER_LOAD_OHM * g * self.structure.segment_lengths_m, strict=True):
                self._weights_cache[row.tobytes()] = weights
        rows = np.array([self._weights_cache[row.tobytes()] for row in unique])
        return rows[np.asarray(inverse).ravel()]

    def applied_field(self, source_m: np.ndarray, scene: Scene) -> np.ndarray:
        """Static E_z (B, M) on every segment from z-dipole sources (B, 3) in ``scene``."""
        self._check_sources(source_m)
        return scene.field(source_m, self.structure.segment_centers_m, self.array.wavenumber_rad_m,
                           self.array.frequency_hz)

    def _check_sources(self, source_m: np.ndarray) -> None:
        src = np.atleast_2d(np.asarray(source_m, dtype=float))
        if src.shape[-1] != 3 or not np.all(np.isfinite(src)):
            raise PoloError("source positions must be finite (x, y, z) in metres in the array frame")
        gap = np.linalg.norm(src[:, None, :] - self.structure.segment_centers_m[None, :, :], axis=-1).min()
        if gap < MIN_SOURCE_DISTANCE_M:
            raise PoloError(f"a source is {gap:.3f} m from the array's wires; the point-source model needs "
                            f">= {MIN_SOURCE_DISTANCE_M} m (the near range starts at 0.4 m)")

    def received_batch(self, source_m: np.ndarray, scene: Scene, open_states: np.ndarray,
                       time_s: np.ndarray) -> np.ndarray:
        """Receiver voltage (B, S) for sources (B, 3), states (S, N), times (B, S) (exact drift)."""
        src = np.atleast_2d(np.asarray(source_m, dtype=float))
        g = self.state_weights(open_states)                                   # (S, M)
        out = self.applied_field(src, scene) @ g.T                           # (B, S)
        if scene.people:
            t = np.broadcast_to(np.asarray(time_s, dtype=float), out.shape)
            fields, _ = scene.drift_field(src, self.structure.segment_centers_m, self.array.wavenumber_rad_m, t)
            out = out + np.einsum("bsm,sm->bs", fields.sum(axis=2), g)
        return out

    def received_rounds(self, source_m: np.ndarray, scene: Scene, open_states: np.ndarray,
                        packet_times_s: np.ndarray, offsets_s: np.ndarray) -> np.ndarray:
        """Receiver voltage (B, P, S) for state s at time packet_times_s[b, p] + offsets_s[s].

        The people's paths are evaluated at each packet time and continued over the short offsets
        (one TCE round, < 1 ms: they move < 1 mm) with their Doppler, which keeps the batch cheap.
        """
        src = np.atleast_2d(np.asarray(source_m, dtype=float))
        g = self.state_weights(open_states)                                   # (S, M)
        static = self.applied_field(src, scene) @ g.T                        # (B, S)
        tp = np.asarray(packet_times_s, dtype=float).reshape(src.shape[0], -1)
        out = np.broadcast_to(static[:, None, :], tp.shape + (g.shape[0],)).copy()
        if scene.people:
            fields, omega = scene.drift_field(src, self.structure.segment_centers_m,
                                              self.array.wavenumber_rad_m, tp)   # (B, P, Q, M), (B, P, Q)
            per_person = fields @ g.T                                         # (B, P, Q, S)
            phase = np.exp(1j * omega[..., None] * np.asarray(offsets_s, dtype=float))
            out += np.sum(per_person * phase, axis=2)
        return out

    def received_grid(self, source_m: np.ndarray, scene: Scene, open_states: np.ndarray,
                      times_s: np.ndarray) -> np.ndarray:
        """Receiver voltage (T, S) from one source (3,) for every state (S, N) at every time (T,): the people's
        paths are evaluated once per time and shared by the states (the static field is kept per scene)."""
        src = np.asarray(source_m, dtype=float).reshape(1, 3)
        g = self.state_weights(open_states)                                   # (S, M)
        key = (src.tobytes(), scene)
        static = self._field_cache.get(key)
        if static is None:
            if len(self._field_cache) > 64:
                self._field_cache.clear()
            static = self._field_cache[key] = self.applied_field(src, scene)[0]
        t = np.atleast_1d(np.asarray(times_s, dtype=float))
        out = np.broadcast_to(static @ g.T, (t.size, g.shape[0])).copy()
        if scene.people:
            fields, _ = scene.drift_field(src, self.structure.segment_centers_m, self.array.wavenumber_rad_m,
                                          t[None, :])                         # (1, T, Q, M)
            out += fields[0].sum(axis=1) @ g.T
        return out

    def received(self, tag_position_m: np.ndarray, scene: Scene, open_states: np.ndarray,
                 time_s: float | np.ndarray = 0.0) -> np.ndarray:
        """Tag backscatter at the receiver port per switch state (S,), per unit tag modulation amplitude.

        Includes every path: through the array (LOS and images, coupled, T-R paths) and the background
        (tag to receiver antenna directly, via images and via the drifting people at ``time_s``).
        """
        pos = np.asarray(tag_position_m, dtype=float).ravel()
        if pos.shape == (2,):
            pos = np.append(pos, 0.0)
        if pos.shape != (3,):
            raise PoloError(f"a position must be (x, y, z) in metres, got shape {np.shape(tag_position_m)}")
        pos = pos[None, :]
        states = np.atleast_2d(np.asarray(open_states, dtype=bool))
        t = np.broadcast_to(np.asarray(time_s, dtype=float), (states.shape[0],))[None, :]
        return self.received_batch(pos, scene, states, t)[0]

    def reader_cw(self, reader_position_m: np.ndarray, scene: Scene, open_states: np.ndarray,
                  time_s: float | np.ndarray = 0.0) -> np.ndarray:
        """The reader's carrier at the receiver per state (S,), per unit reader source amplitude.

        Direct leakage into the receiver antenna plus the array's reflection (which steps with the
        switch state) plus the scene's reflections; same normalisation as `received`.
        """
        return self.received(reader_position_m, scene, open_states, time_s)

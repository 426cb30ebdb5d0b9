"""Reduction of the NEC model to a P-port network (the N array ports plus the receiver port).

With G the inverse MoM matrix and the ports' segments selected by P, the loaded structure obeys
I = G (V_inc - P Z_L I_p). Its port currents are therefore exactly

    I_p = (Z + diag(Z_L))^-1 V_oc,   Z = (P^T G P)^-1,   V_oc = Z P^T G V_inc,

and P^T G (P x S) comes from S unit-voltage NEC excitations that share one matrix factorisation.
So one NEC set-up per geometry gives Z and the coupling of any applied field to the ports; every switch
state and every source is then a P x P solve (EMULATOR.md, "The tag array: coupling from physics").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from polo.sdr.emulator.nec import WireStructure


@dataclass(frozen=True)
class NPortModel:
    """Port impedance matrix and the field-to-port coupling of one wire structure."""

    z_ohm: np.ndarray               # (P, P) open-circuit port impedance matrix
    segment_response: np.ndarray    # (S, P) shorted-port currents for 1 V on each segment: (P^T G)^T

    @classmethod
    def from_structure(cls, structure: WireStructure) -> NPortModel:
        response = structure.port_solves()
        y_siemens = response[structure.port_segments, :].T
        return cls(z_ohm=np.linalg.inv(y_siemens), segment_response=response)

    @property
    def ports(self) -> int:
        return self.z_ohm.shape[0]

    def open_circuit_voltages(self, segment_voltages: np.ndarray) -> np.ndarray:
        """V_oc (..., P) for applied segment voltages (..., S) (V_s = E_tan * dl)."""
        return (np.asarray(segment_voltages) @ self.segment_response) @ self.z_ohm.T

    def port_currents(self, open_circuit_v: np.ndarray, loads_ohm: np.ndarray) -> np.ndarray:
        """I_p = (Z + diag(Z_L))^-1 V_oc; ``loads_ohm`` (..., P) broadcasts against V_oc (..., P)."""
        loads = np.asarray(loads_ohm, dtype=complex)
        v = np.asarray(open_circuit_v, dtype=complex)
        shape = np.broadcast_shapes(loads.shape, v.shape)
        loads = np.broadcast_to(loads, shape)
        system = np.broadcast_to(self.z_ohm, shape + (self.ports,)).copy()
        idx = np.arange(self.ports)
        system[..., idx, idx] += loads
        return np.linalg.solve(system, np.broadcast_to(v, shape)[..., None])[..., 0]

    def port_weights(self, loads_ohm: np.ndarray, port: int) -> np.ndarray:
        """Rows g (K, S) with I_port = g . V_seg for each of K load states (K, P).

        Precomputing them turns every later source position into one dot product per state.
        """
        loads = np.atleast_2d(np.asarray(loads_ohm, dtype=complex))
        system = np.broadcast_to(self.z_ohm, (loads.shape[0],) + self.z_ohm.shape).copy()
        idx = np.arange(self.ports)
        system[:, idx, idx] += loads
        unit = np.zeros((loads.shape[0], self.ports, 1), dtype=complex)
        unit[:, port, 0] = 1.0
        # (Z + Z_L) is symmetric, so the row e_port^T (Z + Z_L)^-1 is the solve against e_port.
        rows = np.linalg.solve(np.transpose(system, (0, 2, 1)), unit)[..., 0]
        return (rows @ self.z_ohm) @ self.segment_response.T

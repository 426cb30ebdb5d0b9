"""Method-of-moments model of the tag array and the receiver antenna with PyNEC (NEC-2).

The structure is a set of parallel thin-wire dipoles along z, each with one port at its centre segment, and
optionally passive wires along z without a port (the robot body behind the array, `polo.sdr.emulator.robot`).
NEC is called only here: `port_solves` gives how every segment's applied voltage drives the shorted
ports (used once per geometry by `polo.sdr.emulator.nport`), and `direct_solve` is the brute-force reference the N-port
reduction is checked against: an arbitrary applied field and arbitrary port loads in one NEC run.

An applied (incident) field enters NEC as a delta-gap voltage on every segment, V_s = E_tan(r_s) * dl_s;
NEC's own plane-wave excitation (EX type 1) is exactly this field applied at the match points, so the
two agree to machine precision. NEC's convention is e^{+j omega t}, i.e. e^{-jkr} propagation, the
convention used throughout the emulator.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import PyNEC

from polo.errors import PoloError


@dataclass(frozen=True)
class WireDipole:
    """A straight, centre-fed thin-wire dipole parallel to z."""

    center_m: tuple[float, float, float]
    length_m: float
    radius_m: float
    segments: int


@dataclass(frozen=True)
class WireStructure:
    """Parallel z-dipoles, port p = the centre segment of dipole p, then the ``passive`` wires (no port)."""

    dipoles: tuple[WireDipole, ...]
    frequency_hz: float
    passive: tuple[WireDipole, ...] = ()

    def __post_init__(self) -> None:
        for d in self.dipoles:
            if d.segments % 2 == 0 or d.segments < 3:
                raise PoloError("every NEC dipole needs an odd segment count >= 3 so it has a centre port")
        for d in self.wires:
            if d.length_m / d.segments < 4 * d.radius_m:
                raise PoloError("NEC thin-wire limit: segments must be >= 4 wire radii long; use fewer segments")

    @property
    def wires(self) -> tuple[WireDipole, ...]:
        """Every wire in NEC's order: the ported dipoles, then the passive wires."""
        return self.dipoles + self.passive

    @property
    def ports(self) -> int:
        return len(self.dipoles)

    @cached_property
    def segment_count(self) -> int:
        return sum(d.segments for d in self.wires)

    @cached_property
    def segment_centers_m(self) -> np.ndarray:
        """Centres of all segments, shape (S, 3), dipole by dipole from -z to +z (NEC's numbering)."""
        rows = []
        for d in self.wires:
            dl = d.length_m / d.segments
            z = -d.length_m / 2 + dl * (np.arange(d.segments) + 0.5)
            rows.append(np.column_stack([np.full(d.segments, d.center_m[0]),
                                         np.full(d.segments, d.center_m[1]), d.center_m[2] + z]))
        return np.concatenate(rows)

    @cached_property
    def segment_lengths_m(self) -> np.ndarray:
        """Length of every segment, shape (S,); all segments point along +z."""
        return np.concatenate([np.full(d.segments, d.length_m / d.segments) for d in self.wires])

    @cached_property
    def port_segments(self) -> np.ndarray:
        """Global (0-based) index of each port's segment, shape (P,)."""
        starts = np.cumsum([0] + [d.segments for d in self.dipoles[:-1]])
        return starts + np.array([d.segments // 2 for d in self.dipoles])

    def _context(self) -> PyNEC.nec_context:
        ctx = PyNEC.nec_context()
        geo = ctx.get_geometry()
        for tag, d in enumerate(self.wires, start=1):
            x, y, z = d.center_m
            geo.wire(tag, d.segments, x, y, z - d.length_m / 2, x, y, z + d.length_m / 2, d.radius_m, 1.0, 1.0)
        ctx.geometry_complete(0)
        ctx.fr_card(0, 1, self.frequency_hz / 1e6, 0.0)
        return ctx

    def _segment_tags(self) -> tuple[np.ndarray, np.ndarray]:
        """NEC tag and 1-based segment number of every segment, in the order of `segment_centers_m`."""
        tags = np.concatenate([np.full(d.segments, t) for t, d in enumerate(self.wires, start=1)])
        local = np.concatenate([np.arange(1, d.segments + 1) for d in self.wires])
        return tags, local

    def _load_ports(self, ctx: PyNEC.nec_context, loads_ohm: np.ndarray) -> None:
        for tag, (d, z) in enumerate(zip(self.dipoles, loads_ohm, strict=True), start=1):
            if z != 0:
                centre = d.segments // 2 + 1
                ctx.ld_card(4, tag, centre, centre, float(np.real(z)), float(np.imag(z)), 0.0)

    def port_solves(self) -> np.ndarray:
        """Port short-circuit currents for 1 V on each segment, every port shorted: shape (S, P).

        Row s is how an applied voltage on segment s drives the P port currents; its rows at the port
        segments form the port admittance matrix Y. Reciprocity would give the same from P solves, but
        NEC's point-matched matrix is reciprocal only to ~1e-3, so all S excitations are solved (on one
        context, NEC factors the matrix once: ~1 ms each) to keep the reduction exact.
        """
        ctx = self._context()
        tags, local = self._segment_tags()
        out = np.empty((self.segment_count, self.ports), dtype=complex)
        for s, (tag, seg) in enumerate(zip(tags, local, strict=True)):
            ctx.ex_card(0, int(tag), int(seg), 0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            ctx.xq_card(0)
            out[s] = np.asarray(ctx.get_structure_currents(s).get_current())[self.port_segments]
        return out

    def direct_solve(self, segment_voltages: np.ndarray, port_loads_ohm: np.ndarray) -> np.ndarray:
        """All segment currents (S,) for applied segment voltages (S,) and a load at every port (P,)."""
        ctx = self._context()
        self._load_ports(ctx, np.asarray(port_loads_ohm, dtype=complex))
        tags, local = self._segment_tags()
        for tag, seg, v in zip(tags, local, np.asarray(segment_voltages, dtype=complex), strict=True):
            ctx.ex_card(0, int(tag), int(seg), 0, float(v.real), float(v.imag), 0.0, 0.0, 0.0, 0.0)
        ctx.xq_card(0)
        return np.asarray(ctx.get_structure_currents(0).get_current())

"""One tag's synthetic aperture: its reads along the path, their relative phases, and the search zone.

Relative phase (PEC eq. 12): the first read on each channel is that channel's reference, so the frequency-
dependent reader and tag offsets cancel. A read alone on its channel has no reference to differ from and
carries no position information; it is dropped. The path frame: ``direction`` is the robot's motion (the
principal axis of the antenna positions), ``normal`` points from the path towards the tags (the antenna's
boresight side); lateral is along ``direction``, radial along ``normal``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from polo.array import SPEED_OF_LIGHT_M_S
from polo.errors import EstimationError
from polo.protocol.phase_reports import PhaseReports

MIN_READS = 4


@dataclass(frozen=True)
class Aperture:
    """Reads m = 0..M-1 of one tag: antenna positions (M, 2) from odometry, wavenumbers k (M,) rad/m,
    reported phases (M,) rad, ``reference`` (M,) index of each read's channel reference, pose covariances
    (M, 2, 2) (NaN if unknown), and the path frame."""

    epc: str
    positions_m: np.ndarray
    wavenumber_rad_m: np.ndarray
    phase_rad: np.ndarray
    reference: np.ndarray
    covariances_m2: np.ndarray
    direction: np.ndarray
    normal: np.ndarray
    dropped_reads: int

    @property
    def size(self) -> int:
        return int(self.phase_rad.size)

    @property
    def length_m(self) -> float:
        along = self.positions_m @ self.direction
        return float(along.max() - along.min())

    @property
    def wavelength_m(self) -> float:
        return float(2.0 * np.pi / self.wavenumber_rad_m.mean())

    @property
    def channels(self) -> int:
        return int(np.unique(self.wavenumber_rad_m).size)

    @property
    def relative_signal(self) -> np.ndarray:
        """s(m) = exp(-j (phi_m - phi_ref(m))) (PEC eq. 12)."""
        return np.exp(-1j * (self.phase_rad - self.phase_rad[self.reference]))

    def to_path_frame(self, points_m: np.ndarray) -> np.ndarray:
        """(lateral, radial) of points (..., 2) relative to the first antenna position."""
        rel = np.asarray(points_m, dtype=float) - self.positions_m[0]
        return np.stack([rel @ self.direction, rel @ self.normal], axis=-1)

    def from_path_frame(self, lateral_radial_m: np.ndarray) -> np.ndarray:
        lr = np.asarray(lateral_radial_m, dtype=float)
        return self.positions_m[0] + lr[..., :1] * self.direction + lr[..., 1:2] * self.normal


def path_frame(positions_m: np.ndarray, heading_rad: np.ndarray, side: str | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Unit motion direction (principal axis, oriented first -> last read) and the normal towards the tags:
    the boresight side from the antenna heading when known, else ``side`` ('left' or 'right' of motion)."""
    centred = positions_m - positions_m.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    direction = vt[0]
    if (positions_m[-1] - positions_m[0]) @ direction < 0:
        direction = -direction
    left = np.array([-direction[1], direction[0]])
    heading = heading_rad[np.isfinite(heading_rad)]
    if side is None and heading.size:
        boresight = np.array([np.cos(heading).mean(), np.sin(heading).mean()])
        return direction, (left if boresight @ left >= 0 else -left)
    return direction, (-left if side == "right" else left)


def build_aperture(reports: PhaseReports, epc: str, *, side: str | None = None) -> Aperture:
    """The aperture of tag ``epc`` (its reads in time order); EstimationError when too few reads remain."""
    tag = reports.tag(epc)
    if len(tag) < 2:
        raise EstimationError(f"tag {epc} was read {len(tag)} time(s); a synthetic aperture needs at least "
                              f"{MIN_READS} reads on channels it was read on twice or more")
    channel = np.round(tag.channel_hz).astype(np.int64)
    values, first, inverse, counts = np.unique(channel, return_index=True, return_inverse=True,
                                               return_counts=True)
    keep = counts[inverse] >= 2
    if keep.sum() < MIN_READS:
        raise EstimationError(f"tag {epc}: only {int(keep.sum())} read(s) share a channel with another read; a "
                              f"synthetic aperture needs at least {MIN_READS} (drive slower or read longer)")
    index = np.flatnonzero(keep)
    position_of = np.full(len(tag), -1)
    position_of[index] = np.arange(index.size)
    reference = position_of[first[inverse[index]]]
    positions = tag.positions_m[index]
    direction, normal = path_frame(positions, tag.heading_rad[index], side)
    return Aperture(epc=epc, positions_m=positions,
                    wavenumber_rad_m=2.0 * np.pi * tag.channel_hz[index] / SPEED_OF_LIGHT_M_S,
                    phase_rad=tag.phase_rad[index], reference=reference,
                    covariances_m2=tag.covariances_m2[index], direction=direction, normal=normal,
                    dropped_reads=len(tag) - index.size)


@dataclass(frozen=True)
class Zone:
    """The search zone D in the path frame: lateral (Q,) and radial (P,) grid axes (m), PQ cells."""

    lateral_m: np.ndarray
    radial_m: np.ndarray

    @classmethod
    def around(cls, aperture: Aperture, *, radial_m: tuple[float, float] = (0.1, 1.5), margin_m: float = 0.3,
               spacing_m: float = 0.01, shape: tuple[int, int] | None = None) -> Zone:
        """Cells beside the path: lateral over the aperture +- ``margin_m``, radial over ``radial_m``; a grid
        ``spacing_m`` apart, or ``shape`` = (P radial, Q lateral) cells."""
        along = aperture.to_path_frame(aperture.positions_m)[:, 0]
        lo, hi = along.min() - margin_m, along.max() + margin_m
        if shape is None:
            return cls(np.arange(lo, hi + spacing_m / 2, spacing_m),
                       np.arange(radial_m[0], radial_m[1] + spacing_m / 2, spacing_m))
        return cls(np.linspace(lo, hi, shape[1]), np.linspace(radial_m[0], radial_m[1], shape[0]))

    @property
    def shape(self) -> tuple[int, int]:
        return self.radial_m.size, self.lateral_m.size

    def cells(self) -> np.ndarray:
        """(PQ, 2) lateral, radial of each cell, row-major over (radial, lateral) (PEC eq. 2)."""
        lat, rad = np.meshgrid(self.lateral_m, self.radial_m)
        return np.stack([lat.ravel(), rad.ravel()], axis=-1)


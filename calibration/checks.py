"""Quality checks of the calibration: per placement as it is measured (packets, decode rate, per-element SNR,
agreement with the neighbour already measured), and of the finished models (coverage, smoothness, CCC).

Neighbours are compared on the coupling alone: the CCC-calibrated channel divided by the known spherical
wavefront of its position (POLO eq. 10 and the ideal phase 2 pi L_OT / lambda of Fig. 10), so that the 1-degree
or 5 cm step between two placements does not count as disagreement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from polo.array import ArrayDefinition
from polo.calibration.meter import Measurement, Meter
from polo.calibration.model import Calibration, plane_wave, wavefront
from polo.errors import CalibrationError
from polo.sdr.snapshot import ChannelSnapshot


@dataclass(frozen=True)
class QualityLimits:
    """When a placement is measured again. ``max_neighbour_rad``: the largest per-element phase difference of
    the coupling between adjacent placements (common phase removed); on the emulated default array it stays
    below 0.25 rad on the far arc and 0.3 rad on the near grid (measured at 32-200 packets, channel level and
    signal chain), so 1 rad only catches a tag in the wrong place or a reflection that moved. A strongly coupled
    array's coupling can really change that fast next to it (1.2 rad on the `strong-coupling` array's closest
    row): a disagreement that a re-placed, re-measured tag repeats within ``max_repeat_rad`` is accepted as the
    array's own. ``min_model_correlation``: the finished models' smallest normalised correlation |<a, b>| / (|a| |b|)
between the couplings of adjacent points (amplitude-weighted, so a nearly silent element's phase does not count);
measured 0.96 on the default array and 0.91 on `strong-coupling`.
    ``min_snr_db``: 10 dB per element is 13 deg of phase noise; the emulated far arc stays above 16 dB at 32
    packets."""

    min_packet_fraction: float = 0.5
    min_decode_rate: float = 0.5
    min_snr_db: float = 10.0
    max_neighbour_rad: float = 1.0
    max_repeat_rad: float = 0.3
    min_model_correlation: float = 0.7
    max_attempts: int = 3


def correlation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Normalised correlation |<a, b>| / (|a| |b|) of coupling vectors (..., N)."""
    num = np.abs(np.sum(a * np.conj(b), axis=-1))
    return num / np.sqrt(np.sum(np.abs(a) ** 2, axis=-1) * np.sum(np.abs(b) ** 2, axis=-1))


def phase_disagreement_rad(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Largest per-element phase difference between coupling vectors a and b (..., N), common phase removed."""
    d = np.asarray(a) * np.conj(np.asarray(b))
    common = np.sum(d / np.maximum(np.abs(d), 1e-300), axis=-1, keepdims=True)
    return np.max(np.abs(np.angle(d * np.conj(common))), axis=-1)


@dataclass(frozen=True)
class Quality:
    """A placement's live check: ``problems`` is empty when it is accepted."""

    problems: tuple[str, ...]
    packets: int
    asked: int
    decode_rate: float | None
    min_snr_db: float | None
    neighbour_rad: float | None

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def only_neighbour(self) -> bool:
        """The one problem is the disagreement with the neighbour (what a repeat can confirm)."""
        return len(self.problems) == 1 and self.problems[0].startswith("disagrees")

    def as_dict(self) -> dict:
        return {"packets": self.packets, "asked": self.asked, "decode_rate": self.decode_rate,
                "min_snr_db": self.min_snr_db, "neighbour_rad": self.neighbour_rad, "problems": list(self.problems)}


def assess(measurement: Measurement, asked: int, limits: QualityLimits, *, check_snr: bool,
           coupling: np.ndarray | None = None, neighbour: np.ndarray | None = None) -> Quality:
    """The live check of one placement; ``coupling`` and ``neighbour`` are the geometry-free couplings of this
    placement and of the adjacent one already accepted (None: no neighbour yet)."""
    s: ChannelSnapshot = measurement.snapshot
    problems: list[str] = []
    if not s.valid:
        problems.append("no reply (" + (", ".join(s.flags) or "invalid") + ")")
    if s.packets < limits.min_packet_fraction * asked:
        problems.append(f"{s.packets} of {asked} packets received")
    rate = measurement.decode_rate
    if rate is not None and rate < limits.min_decode_rate:
        problems.append(f"decode rate {rate:.0%}")
    snr: float | None = None
    if s.valid and np.all(np.isfinite(s.noise_std)):
        snr = float(np.min(s.snr_db))
        if check_snr and snr < limits.min_snr_db:
            element = int(np.argmin(s.snr_db)) + 1
            problems.append(f"element {element} SNR {snr:.1f} dB < {limits.min_snr_db:g} dB")
    elif s.valid and check_snr:
        problems.append("no noise estimate")
    jump: float | None = None
    if s.valid and coupling is not None and neighbour is not None:
        jump = float(phase_disagreement_rad(coupling, neighbour))
        if jump > limits.max_neighbour_rad:
            problems.append(f"disagrees with its neighbour by {np.rad2deg(jump):.0f} deg")
    return Quality(tuple(problems), int(s.packets), int(asked), rate, snr, jump)


def residuals(array: ArrayDefinition, calibration: Calibration, meter: Meter, points: int,
              rng: np.random.Generator) -> dict:
    """Re-measure ``points`` far directions (at 3 m and 5 m) and ``points`` near reference points and compare
    their geometry-free coupling with the calibration's models: per-element phase residual (degrees, common
    phase removed) and complex misfit 1 - |<model, measured>|^2 / (|model|^2 |measured|^2)."""
    from polo.calibration.plan import far_position_m, near_position_m

    ccc, far, near = calibration.ccc, calibration.cim_far, calibration.cim_near
    if np.isfinite(far.distance_m):
        raise CalibrationError("this calibration's far model holds a wavefront; check files of this version only")
    out: dict[str, float | int] = {}
    picks = np.linspace(0, far.theta_rad.size - 1, points).round().astype(int)
    for distance in (3.0, 5.0):
        phase, misfit = [], []
        for k in picks:
            pos = far_position_m(far.theta_rad[k], distance)
            s = meter.measure(pos, 64, rng).snapshot
            if not s.valid:
                continue
            ref = wavefront(array, np.array([0.0, ccc.distance_m, 0.0]))
            g = ccc.apply(s.h) / wavefront(array, pos) * ref * plane_wave(array, far.theta_rad[k])
            phase.append(float(phase_disagreement_rad(g, far.h[k])))
            misfit.append(_misfit(g, far.h[k]))
        out.update(_summary(f"far_{distance:g}m", phase, misfit))
    cells = np.argwhere(near.valid & (near.x_m[:, None] >= 0.3))
    phase, misfit = [], []
    for ix, iy in cells[np.linspace(0, len(cells) - 1, points).round().astype(int)]:
        pos = near_position_m(near.x_m[ix], near.y_m[iy])
        s = meter.measure(pos, 64, rng).snapshot
        if s.valid:
            phase.append(float(phase_disagreement_rad(ccc.apply(s.h), near.h[ix, iy])))
            misfit.append(_misfit(ccc.apply(s.h), near.h[ix, iy]))
    out.update(_summary("near", phase, misfit))
    return out


def _misfit(a: np.ndarray, b: np.ndarray) -> float:
    return float(1.0 - np.abs(np.vdot(b, a)) ** 2 / (np.vdot(a, a).real * np.vdot(b, b).real))


def _summary(prefix: str, phase: list[float], misfit: list[float]) -> dict[str, float | int]:
    if not phase:
        return {f"{prefix}_answered": 0}
    return {f"{prefix}_answered": len(phase), f"{prefix}_mean_phase_residual_deg": float(np.rad2deg(np.mean(phase))),
            f"{prefix}_max_phase_residual_deg": float(np.rad2deg(np.max(phase))),
            f"{prefix}_mean_misfit": float(np.mean(misfit))}

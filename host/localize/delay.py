"""The line of sight chosen by its delay over a hopping reader's channels (beyond the paper).

In an aisle the first-order wall images arrive 2-5 dB below the line of sight (LOS) and 20-45 deg off it; the
incoherent sum of the looks' spectra (:class:`~polo.localize.diversity.DiversityFusion`) resolves them but
cannot tell which is the LOS, and a 1.2-1.5 m excess path turns by only ~0.8 rad across the FCC band, so it does
not average out. The LOS is the shortest path from the tag to the array: its delay is the least. A hopping
reader visits many carriers, and the phase of each path moves with the carrier by -2 pi f tau; hop-stitching the
channels into a band wide enough to measure delays is the idea of Chronos (Vasisht, Kumar & Katabi, NSDI 2016).

The absolute phase of each dwell is unknown (the reader's carrier and the receiver's LO retune at every hop), so
only the phase of one path against another within a dwell is used:

1. Directions: K paths fitted jointly to all looks, each look with its own complex path amplitudes, on each
   look's calibrated manifold (its channel's): the deterministic maximum-likelihood criterion
   sum_l h_l^H P_{A_l(theta)} h_l, maximised one direction at a time with the others fixed (alternating
   projection, Ziskind & Wax, IEEE T-ASSP 36(10), 1988). Each look is normalised to unit energy, so that a
   strong dwell does not outweigh the others.
2. Amplitudes: per look, g_l = A_l^+ h_l (least squares on the fitted directions, so that the beams' leakage
   into one another is undone, not left to bias the phases).
3. Delays: z_l = g_{l,k} conj(g_{l,ref}) = |.| exp(-j 2 pi f_l (tau_k - tau_ref) + j c) against the strongest
   path ``ref``; the per-dwell phase cancels. Delta tau_k maximises the periodogram |sum_l z_l exp(j 2 pi f_l
   tau)| (the ML estimate of a single frequency, here a delay over carrier, Rife & Boorstyn, IEEE T-IT 20(5),
   1974), with its standard deviation from the phase residuals (the Cramer-Rao bound of a line's slope in white
   phase noise, sigma_phi / (2 pi sqrt(sum_l (f_l - f_bar)^2)), Kay, Fundamentals of Statistical Signal
   Processing I, 1993, eq. 3.17's linear model).
4. Choice: among paths within ``power_floor_db`` of the strongest, the earliest whose lead over the strongest
   exceeds ``significance`` standard deviations; else the strongest. When no path's delay differs from the
   strongest's by that much (``PathDelays.resolved`` false: a narrow band such as China's 3.75 MHz, where the
   delay's deviation is tens of ns), the channels say nothing about which path is the LOS.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from polo.array import SPEED_OF_LIGHT_M_S
from polo.errors import EstimationError
from polo.peaks import parabolic_offset


@dataclass(frozen=True)
class DelayConfig:
    """Paths fitted, alternating-projection sweeps, and the choice's power floor and significance."""

    paths: int = 3                  # the LOS and the aisle's two first-order wall images (issue 11's diagnosis)
    sweeps: int = 3                 # alternating projection settles in 2-3 sweeps (Ziskind & Wax, section IV)
    min_separation_deg: float = 10.0  # paths fitted at least this far apart (about half the 11 x 8 cm beamwidth)
    power_floor_db: float = -10.0   # a path this far below the strongest is not taken for the LOS
    significance: float = 3.0       # the lead over the strongest, in standard deviations of the delay
    max_delay_s: float = 60e-9      # delays searched, +-: 18 m of excess path, beyond any first-order image
    delay_step_s: float = 0.1e-9


@dataclass(frozen=True)
class PathDelays:
    """The fitted paths (K,): grid index and sub-grid direction, whether it lies at the grid's end, mean power over
    the looks, delay relative to the strongest and its standard deviation; ``chosen``: the index of the path taken
    for the LOS."""

    index: np.ndarray
    at_edge: np.ndarray
    theta_rad: np.ndarray
    power: np.ndarray
    delay_s: np.ndarray
    delay_std_s: np.ndarray
    chosen: int
    significance: float

    @property
    def resolved(self) -> bool:
        """Whether the channels told any path's delay from the strongest's (by ``significance`` deviations)."""
        return bool(np.any(np.abs(self.delay_s) > self.significance * self.delay_std_s))


def unit_looks(h: np.ndarray) -> np.ndarray:
    """Each look's channel (L, N) scaled to unit energy."""
    return h / np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-30)


def orthonormal_columns(columns: np.ndarray) -> np.ndarray:
    """An orthonormal basis (L, N, J) of each look's columns (L, N, J), by QR."""
    q, _ = np.linalg.qr(columns)
    return q


def projected_criterion(tables: np.ndarray, table_power: np.ndarray, h: np.ndarray,
                        others: np.ndarray | None) -> np.ndarray:
    """sum_l |b_l^H P_l h_l|^2 / (b_l^H P_l b_l) over the grid (G,): b_l(theta) the look's manifold (L, G, N) of
    energy ``table_power`` (L, G), P_l the projector away from the other paths' columns (L, N, J): the drop in the
    looks' residual energy a path at theta explains. b^H P h = b^H (P h) and b^H P b = |b|^2 - |Q^H b|^2, so the
    manifold itself is never projected."""
    r = h
    power = table_power
    if others is not None:
        q = orthonormal_columns(others)                                                 # (L, N, J)
        r = h - (q @ (q.conj().transpose(0, 2, 1) @ h[..., None]))[..., 0]
        power = power - np.sum(np.abs(tables @ q.conj()) ** 2, axis=-1)
    return (np.abs((tables @ r.conj()[..., None])[..., 0]) ** 2 / np.maximum(power, 1e-30)).sum(axis=0)


def _best_apart(criterion: np.ndarray, grid_theta_rad: np.ndarray, taken: np.ndarray, apart_rad: float) -> int:
    """The criterion's maximum at least ``apart_rad`` from the directions already ``taken`` (grid indices): two
    columns closer than that make the least-squares amplitudes ill-conditioned (large and cancelling)."""
    near = (np.abs(grid_theta_rad[:, None] - grid_theta_rad[taken][None, :]) < apart_rad).any(axis=1)
    return int(np.argmax(np.where(near, -np.inf, criterion)))


def fit_directions(tables: np.ndarray, h: np.ndarray, grid_theta_rad: np.ndarray, paths: int,
                   config: DelayConfig) -> tuple[np.ndarray, np.ndarray]:
    """Grid indices (K,) of ``paths`` directions by alternating projection over the looks, and each one's
    criterion on the grid (K, G) in the last sweep (for sub-grid interpolation)."""
    apart = np.deg2rad(config.min_separation_deg)
    table_power = np.sum(np.abs(tables) ** 2, axis=-1)
    index = np.zeros(0, dtype=int)
    for _ in range(paths):  # greedy start: each path where it explains most of what the others leave
        crit = projected_criterion(tables, table_power, h,
                                   tables[:, index].transpose(0, 2, 1) if index.size else None)
        index = np.append(index, _best_apart(crit, grid_theta_rad, index, apart))
    criteria = np.zeros((paths, tables.shape[1]))
    for _ in range(config.sweeps if paths > 1 else 1):
        for k in range(paths):
            rest = np.delete(index, k)
            criteria[k] = projected_criterion(tables, table_power, h,
                                              tables[:, rest].transpose(0, 2, 1) if rest.size else None)
            index[k] = _best_apart(criteria[k], grid_theta_rad, rest, apart)
    return index, criteria


def path_amplitudes(columns: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Least-squares amplitudes (L, K) of each look's paths, columns (L, N, K), channel (L, N)."""
    gram = np.einsum("lnk,lnj->lkj", columns.conj(), columns)
    rhs = np.einsum("lnk,ln->lk", columns.conj(), h)
    return np.linalg.solve(gram, rhs[..., None])[..., 0]


def relative_delay_s(z: np.ndarray, frequency_hz: np.ndarray, config: DelayConfig) -> tuple[float, float]:
    """The delay (s) and its standard deviation of the phase products z_l (L,) over carriers f_l (L,): the
    periodogram's peak, the deviation from the residual phases and the carriers' spread (module docstring, 3)."""
    f = frequency_hz - frequency_hz.mean()
    spread = float(np.sqrt(np.sum(f**2)))
    if spread == 0.0:
        return 0.0, np.inf
    tau = np.arange(-config.max_delay_s, config.max_delay_s + 0.5 * config.delay_step_s, config.delay_step_s)
    periodogram = np.abs(np.exp(2j * np.pi * np.outer(tau, f)) @ z)
    best = int(np.argmax(periodogram))
    delay = float(tau[best])
    if 0 < best < tau.size - 1:
        delay += config.delay_step_s * float(parabolic_offset(*periodogram[best - 1:best + 2]))
    aligned = z * np.exp(2j * np.pi * f * delay)
    residual = np.angle(aligned * np.exp(-1j * np.angle(aligned.sum())))
    sigma_phi = float(np.sqrt(np.mean(residual**2)))
    return delay, sigma_phi / (2.0 * np.pi * spread)


def earliest_path(power: np.ndarray, delay_s: np.ndarray, delay_std_s: np.ndarray, config: DelayConfig) -> int:
    """The path taken for the LOS: the earliest of those strong enough whose lead over the strongest is
    significant, else the strongest (module docstring, 4)."""
    strongest = int(np.argmax(power))
    strong = power >= power[strongest] * 10.0 ** (config.power_floor_db / 10.0)
    leads = strong & (delay_s + config.significance * delay_std_s < 0.0)
    if not leads.any():
        return strongest
    return int(np.flatnonzero(leads)[np.argmin(delay_s[leads])])


def moved_phase(theta_rad: np.ndarray, frequency_hz: np.ndarray, displacement_m: np.ndarray) -> np.ndarray:
    """exp(j k_l u(theta_k) . p_l) (L, K): the phase a path from theta_k gains when the array moves by p_l (L, 2)
    in the first look's frame (its length shortens by u . p; a plane wave across the motion, whose curvature over
    0.5 m is a few mm for sources 4 m or more away)."""
    u = np.stack([np.sin(theta_rad), np.cos(theta_rad)], axis=-1)                      # (K, 2)
    k = 2.0 * np.pi * frequency_hz / SPEED_OF_LIGHT_M_S
    return np.exp(1j * k[:, None] * (displacement_m @ u.T))


def delay_choice(tables: np.ndarray, h: np.ndarray, frequency_hz: np.ndarray, grid_theta_rad: np.ndarray,
                 config: DelayConfig = DelayConfig(), displacement_m: np.ndarray | None = None) -> PathDelays:
    """The looks' paths and the one taken for the LOS, from each look's calibrated channel h (L, N) on carrier
    f_l (L,) and its manifold on the grid (L, G, N). Looks taken as the robot moved by ``displacement_m`` (L, 2)
    (odometry, first look's frame) have each path's phase change with the motion taken out of its amplitudes
    before the delays are measured (:func:`moved_phase`); the paths' directions are fitted as if they held
    still across the looks (they turn by s sin(alpha) / r, a few degrees for an image source over 0.5 m)."""
    if h.shape[0] == 0:
        raise EstimationError("no snapshot of the object to fuse; measure it again")
    h = unit_looks(h)
    paths = min(config.paths, h.shape[1] - 1)
    index, criteria = fit_directions(tables, h, grid_theta_rad, paths, config)
    step = float(grid_theta_rad[1] - grid_theta_rad[0])
    inner = (index > 0) & (index < grid_theta_rad.size - 1)
    offsets = np.zeros(paths)
    rows = np.flatnonzero(inner)
    offsets[rows] = parabolic_offset(criteria[rows, index[rows] - 1], criteria[rows, index[rows]],
                                     criteria[rows, index[rows] + 1])
    theta = grid_theta_rad[index] + step * offsets
    gains = path_amplitudes(tables[:, index].transpose(0, 2, 1), h)                       # (L, K)
    power = np.mean(np.abs(gains) ** 2, axis=0)
    if displacement_m is not None:
        gains = gains * moved_phase(theta, frequency_hz, displacement_m).conj()
    ref = int(np.argmax(power))
    fits = [relative_delay_s(gains[:, k] * gains[:, ref].conj(), frequency_hz, config) if k != ref else (0.0, 0.0)
            for k in range(paths)]
    delay = np.array([d for d, _ in fits])
    std = np.array([s for _, s in fits])
    return PathDelays(index, ~inner, theta, power, delay, std, earliest_path(power, delay, std, config),
                      config.significance)

"""Channel statistics of a scene at the array, against published indoor measurements.

For a tag at each far-range position (2-6 m, |theta| <= 70 deg, where the scene has room) every static path
of the scene (`Scene.paths`: LOS, wall/floor/ceiling images, bodies) is taken at the array centre as a
vertical-dipole receiver sees it, as in the measurement campaigns the numbers come from:

- Rician K: power of the LOS path over the power of all others (3GPP TR 38.901, section 7.5, K in dB);
- RMS delay spread: the power-weighted standard deviation of the path delays (Rappaport, Wireless
  Communications, eq. 5.38-5.39);
- azimuth spread of arrival: the circular spread sqrt(-2 ln |sum P e^{j phi} / sum P|) (3GPP TR 38.901,
  Annex A), phi the bearing of each path's arrival at the array.

The walking people are left out (they are the slow background drift, not the static channel).

Published ranges, centre +- one standard deviation of the distributions (38.901 Table 7.5-6, version 16;
InH parameters at fc = 6 GHz, as the table prescribes below 6 GHz; InF at 0.922 GHz):

- InH-Office LOS (office, room, corridor): K 7 +- 4 dB; lg DS = -7.70 +- 0.18 (13-30 ns, median 20 ns);
  lg ASA = 1.62 +- 0.22 (25-69 deg, median 42 deg).
- InH-Office NLOS (nlos): no LOS in the model (Rayleigh), so K below the LOS range (< 3 dB);
  lg DS = -7.41 +- 0.14 (28-54 ns); lg ASA = 1.77 +- 0.16 (41-85 deg).
- InF LOS (warehouse): K 7 +- 8 dB; lg DS = log10(26 V/S + 14) - 9.35 +- 0.15 with the hall of a warehouse
  40 x 20 x 8 m (V/S = 2.5 m): 25-50 ns; lg ASA = 1.73 +- 0.23 (32-92 deg).

Measurements agree at UHF: Saleh and Valenzuela (IEEE JSAC 5(2), 1987, 1.5 GHz, a medium-size office
building) found RMS delay spreads up to about 50 ns; Hashemi's survey (Proc. IEEE 81(7), 1993) reports
office medians of 20-50 ns at 0.9-1.5 GHz; Rappaport (IEEE TAP 37(8), 1989) measured 30-300 ns in factory
buildings at 1.3 GHz, the larger figures in halls far bigger than one aisle.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from polo.errors import PoloError
from polo.sdr.emulator.scene import SCENE_NAMES, SPEED_OF_LIGHT_M_S, Scene, make_scene

FAR_RANGE_M = (2.0, 6.0)
FAR_THETA_DEG = 70.0


@dataclass(frozen=True)
class Range:
    """A published interval for one statistic, with where it comes from."""

    low: float
    high: float
    source: str

    def holds(self, value: float) -> bool:
        return bool(self.low <= value <= self.high)


def _lognormal(mu: float, sigma: float, scale: float) -> tuple[float, float]:
    return scale * 10.0 ** (mu - sigma), scale * 10.0 ** (mu + sigma)


_INH_LOS = {
    "k_factor_db": Range(3.0, 11.0, "3GPP TR 38.901 Table 7.5-6 InH-Office LOS: K = 7 +- 4 dB"),
    "delay_spread_ns": Range(*_lognormal(-7.70, 0.18, 1e9), "38.901 InH-Office LOS: lg DS = -7.70 +- 0.18"),
    "azimuth_spread_deg": Range(*_lognormal(1.62, 0.22, 1.0), "38.901 InH-Office LOS: lg ASA = 1.62 +- 0.22"),
}
_INH_NLOS = {
    "k_factor_db": Range(-np.inf, 3.0, "38.901 InH-Office NLOS: no LOS component, K below the LOS range"),
    "delay_spread_ns": Range(*_lognormal(-7.41, 0.14, 1e9), "38.901 InH-Office NLOS: lg DS = -7.41 +- 0.14"),
    "azimuth_spread_deg": Range(*_lognormal(1.77, 0.16, 1.0), "38.901 InH-Office NLOS: lg ASA = 1.77 +- 0.16"),
}
_INF_LOS = {
    "k_factor_db": Range(-1.0, 15.0, "38.901 Table 7.5-6 InF LOS: K = 7 +- 8 dB"),
    "delay_spread_ns": Range(*_lognormal(np.log10(26 * 2.5 + 14) - 9.35, 0.15, 1e9),
                             "38.901 InF LOS: lg DS = log10(26 V/S + 14) - 9.35 +- 0.15, V/S = 2.5 m"),
    "azimuth_spread_deg": Range(*_lognormal(1.73, 0.23, 1.0), "38.901 InF LOS: lg ASA = 1.73 +- 0.23 at 0.92 GHz"),
}
PUBLISHED: dict[str, dict[str, Range]] = {
    "office": _INH_LOS, "room": _INH_LOS, "corridor": _INH_LOS, "nlos": _INH_NLOS, "warehouse": _INF_LOS,
}


@dataclass(frozen=True)
class ChannelStats:
    """Per-position statistics (B,) of one scene at the array."""

    k_factor_db: np.ndarray
    delay_spread_ns: np.ndarray
    azimuth_spread_deg: np.ndarray


def channel_stats(scene: Scene, tag_positions_m: np.ndarray, frequency_hz: float,
                  array_centre_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> ChannelStats:
    """K, RMS delay spread and azimuth spread at ``array_centre_m`` for tags at (B, 3) in ``scene``."""
    src = np.atleast_2d(np.asarray(tag_positions_m, dtype=float))
    centre = np.asarray(array_centre_m, dtype=float)[None, :]
    k = 2.0 * np.pi * frequency_hz / SPEED_OF_LIGHT_M_S
    blocks = list(scene.without_drift().paths(src, centre, k, frequency_hz))
    power = np.concatenate([np.abs(b.field[..., 0]) ** 2 for b in blocks], axis=1)        # (B, K)
    delay_s = np.concatenate([b.length_m[..., 0] for b in blocks], axis=1) / SPEED_OF_LIGHT_M_S
    arrival = np.concatenate([b.arrival[..., 0, :] for b in blocks], axis=1)
    total = power.sum(axis=1)
    k_factor = power[:, 0] / np.maximum(total - power[:, 0], 1e-300)      # path 0 is the LOS (`Scene.paths`)
    mean_delay = (power * delay_s).sum(axis=1) / total
    spread_s = np.sqrt(np.maximum((power * delay_s**2).sum(axis=1) / total - mean_delay**2, 0.0))
    phi = np.arctan2(arrival[..., 0], arrival[..., 1])
    resultant = np.abs((power * np.exp(1j * phi)).sum(axis=1)) / total
    return ChannelStats(10.0 * np.log10(k_factor), spread_s * 1e9,
                        np.degrees(np.sqrt(-2.0 * np.log(np.clip(resultant, 1e-12, 1.0)))))


def far_positions(scene: Scene, rng: np.random.Generator, count: int) -> np.ndarray:
    """``count`` tag positions (count, 3) at 2-6 m, |theta| <= 70 deg, where the scene has room."""
    out = np.empty((0, 3))
    for _ in range(1000):
        theta = np.radians(rng.uniform(-FAR_THETA_DEG, FAR_THETA_DEG, 4 * count))
        d = rng.uniform(*FAR_RANGE_M, 4 * count)
        cand = np.column_stack([d * np.sin(theta), d * np.cos(theta), np.zeros(d.size)])
        out = np.vstack([out, cand[scene.inside(cand)]])
        if len(out) >= count:
            return out[:count]
    raise PoloError(f"scene '{scene.name}' has no room for far-range tags")


def evaluate_channel(scene_name: str, seeds: int, first_seed: int, points: int, frequency_hz: float,
                     wall_order: int | None = None) -> dict:
    """Medians over ``seeds`` scene draws of ``points`` far-range tags each, with the published ranges;
    ``wall_order`` replaces the scene's image order (the box's image set is infinite: how the statistics move
    with its truncation)."""
    if scene_name not in SCENE_NAMES:
        raise PoloError(f"unknown scene '{scene_name}'; choose one of {', '.join(SCENE_NAMES)}")
    if seeds < 1 or points < 1 or (wall_order is not None and wall_order < 0):
        raise PoloError("--seeds and --points must be at least 1, --wall-order at least 0")
    per_seed = []
    for seed in range(first_seed, first_seed + seeds):
        scene = make_scene(scene_name, seed=seed)
        if wall_order is not None:
            scene = replace(scene, wall_order=wall_order)
        pos = far_positions(scene, np.random.default_rng([seed, 7]), points)
        per_seed.append(channel_stats(scene, pos, frequency_hz))
    out: dict = {"scene": scene_name, "seeds": seeds, "seed": first_seed, "points": points,
                 "frequency_hz": frequency_hz, "wall_order": scene.wall_order}
    published = PUBLISHED.get(scene_name, {})
    checks = {}
    for key in ("k_factor_db", "delay_spread_ns", "azimuth_spread_deg"):
        values = np.concatenate([getattr(s, key) for s in per_seed])
        median = float(np.median(values))
        out[f"{key}_median"] = median
        out[f"{key}_p10_p90"] = [float(np.percentile(values, 10)), float(np.percentile(values, 90))]
        out[f"{key}_room_medians"] = [float(np.median(getattr(s, key))) for s in per_seed]
        if key in published:
            r = published[key]
            out[f"{key}_published"] = {"low": r.low if np.isfinite(r.low) else None, "high": r.high,
                                       "source": r.source}
            checks[key] = bool(r.holds(median))
    out["inside_published"] = checks
    return out

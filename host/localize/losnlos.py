"""LOS/NLOS path recognition from direction stability while the robot moves (POLO III-E3, after ArrayTrack).

As the robot advances a short distance along the estimated direction, the bearing of the direct path stays
put, while every reflected path (it arrives from an image source or a scatterer off the line of motion)
swings. Paths are followed from fix to fix in the world frame, using the robot's odometry, and the track with
the smallest bearing spread among those seen at most positions is taken as LOS.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from polo.errors import EstimationError
from polo.localize.doa import DirectionFix

GATE_RAD = np.deg2rad(6.0)


@dataclass(frozen=True)
class PathTrack:
    """One path followed over the positions: world bearings (NaN where it was not seen)."""

    bearings_rad: np.ndarray
    beam_rank: np.ndarray  # rank of the path in each fix (0 = strongest), -1 where unseen

    @property
    def seen(self) -> int:
        return int(np.count_nonzero(np.isfinite(self.bearings_rad)))

    @property
    def spread_rad(self) -> float:
        b = self.bearings_rad[np.isfinite(self.bearings_rad)]
        return float(np.std(b)) if b.size > 1 else np.inf

    @property
    def bearing_rad(self) -> float:
        """The most recent bearing."""
        return float(self.bearings_rad[np.isfinite(self.bearings_rad)][-1])


@dataclass(frozen=True)
class LosDecision:
    tracks: tuple[PathTrack, ...]
    los: int  # index into tracks

    @property
    def los_bearing_rad(self) -> float:
        return self.tracks[self.los].bearing_rad


def recognise_los(fixes: list[DirectionFix], headings_rad: np.ndarray | None = None,
                  min_share: float = 0.75) -> LosDecision:
    """Follow every path of successive fixes and pick the most stable one as LOS.

    ``headings_rad``: the robot's heading at each fix from odometry (world bearing of the array's broadside);
    zero if the robot does not turn. A path is continued by the nearest unclaimed path of the next fix within
    ``GATE_RAD`` of its last bearing, otherwise it starts a new track.
    """
    if len(fixes) < 2:
        raise EstimationError("LOS/NLOS recognition needs fixes from at least two robot positions")
    heading = np.zeros(len(fixes)) if headings_rad is None else np.asarray(headings_rad, dtype=float)
    bearings: list[list[float]] = []
    ranks: list[list[int]] = []
    for k, fix in enumerate(fixes):
        world = fix.paths_theta_rad + heading[k]
        claimed: set[int] = set()
        for rank, b in enumerate(world):
            last = np.array([next((v for v in reversed(t) if np.isfinite(v)), np.nan) for t in bearings])
            gaps = np.abs(last - b) if last.size else np.empty(0)
            candidates = [i for i in np.argsort(gaps) if np.isfinite(gaps[i]) and gaps[i] < GATE_RAD
                          and i not in claimed and len(bearings[i]) == k]
            if candidates:
                i = int(candidates[0])
                bearings[i].append(float(b))
                ranks[i].append(rank)
                claimed.add(i)
            else:
                bearings.append([np.nan] * k + [float(b)])
                ranks.append([-1] * k + [rank])
                claimed.add(len(bearings) - 1)
        for t, r in zip(bearings, ranks, strict=True):
            if len(t) == k:
                t.append(np.nan)
                r.append(-1)
    tracks = tuple(PathTrack(np.array(t), np.array(r)) for t, r in zip(bearings, ranks, strict=True))
    # Among the paths seen at most positions the steadiest is LOS; when estimates jump so much that no path
    # persists that long, the most persistent ones are compared instead.
    need = min(max(2, int(np.ceil(min_share * len(fixes)))), max(t.seen for t in tracks))
    eligible = [i for i, t in enumerate(tracks) if t.seen >= need]
    los = min(eligible, key=lambda i: tracks[i].spread_rad)
    return LosDecision(tracks, los)

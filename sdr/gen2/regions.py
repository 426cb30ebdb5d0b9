"""Regional UHF RFID channel plans (``hw/regions.toml``): the channel centres a reader may hop over."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import cache

import numpy as np

from polo.errors import PoloError
from polo.hw import data_path


@dataclass(frozen=True)
class ChannelPlan:
    """One region's channels: centres ``first_hz + k * spacing_hz``, k < count; hopping rules."""

    key: str
    name: str
    first_hz: float
    spacing_hz: float
    count: int
    width_hz: float
    hopping: bool
    max_dwell_s: float

    @property
    def centres_hz(self) -> np.ndarray:
        return self.first_hz + self.spacing_hz * np.arange(self.count)

    @property
    def span_hz(self) -> tuple[float, float]:
        """Lowest and highest occupied frequency (channel edges included)."""
        c = self.centres_hz
        return float(c[0] - self.width_hz / 2), float(c[-1] + self.width_hz / 2)

    def channel_of(self, freq_hz: float) -> int | None:
        """Index of the channel whose centre is nearest ``freq_hz``, if within half a spacing."""
        k = int(round((freq_hz - self.first_hz) / self.spacing_hz))
        if 0 <= k < self.count and abs(freq_hz - (self.first_hz + k * self.spacing_hz)) <= self.spacing_hz / 2:
            return k
        return None


@cache
def channel_plans() -> dict[str, ChannelPlan]:
    """Every shipped plan by key (``fcc``, ``china``, ``etsi``)."""
    doc = tomllib.loads(data_path("regions.toml").read_text())
    return {
        key: ChannelPlan(key=key, name=str(t["name"]), first_hz=float(t["first_mhz"]) * 1e6,
                         spacing_hz=float(t["spacing_khz"]) * 1e3, count=int(t["count"]),
                         width_hz=float(t["width_khz"]) * 1e3, hopping=bool(t["hopping"]),
                         max_dwell_s=float(t["max_dwell_s"]))
        for key, t in doc.items() if isinstance(t, dict)
    }


def channel_plan(key: str) -> ChannelPlan:
    """The plan named ``key``, or a one-line error listing the known ones."""
    plans = channel_plans()
    if key not in plans:
        raise PoloError(f"unknown channel plan '{key}': use one of {', '.join(sorted(plans))}")
    return plans[key]

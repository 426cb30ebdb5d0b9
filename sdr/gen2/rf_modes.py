"""Reader RF modes (``hw/reader_modes.toml``): the Gen2 link settings a reader offers by mode number."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import cache

from polo.errors import PoloError
from polo.hw import data_path
from polo.sdr.gen2.pie import PieTiming


@dataclass(frozen=True)
class RfMode:
    """One mode: reply coding (m: 1 = FM0, 2/4/8 Miller) and BLF, the reader's Tari, PIE ratio and DR."""

    mode_id: int
    name: str
    m: int
    blf_hz: float
    tari_s: float
    pie: float
    dr: float

    @property
    def rtcal_s(self) -> float:
        """RTcal = data-0 + data-1 = (1 + PIE) Tari (Gen2 6.3.1.2.4)."""
        return (1.0 + self.pie) * self.tari_s

    @property
    def timing(self) -> PieTiming:
        """The Query's PIE timing, with TRcal = DR / BLF."""
        return PieTiming(tari_s=self.tari_s, rtcal_s=self.rtcal_s, trcal_s=self.dr / self.blf_hz)


@cache
def reader_modes() -> tuple[RfMode, ...]:
    """The shipped mode table, in file order."""
    doc = tomllib.loads(data_path("reader_modes.toml").read_text())
    return tuple(
        RfMode(mode_id=int(t["id"]), name=str(t["name"]), m=int(t["m"]), blf_hz=float(t["blf_khz"]) * 1e3,
               tari_s=float(t["tari_us"]) * 1e-6, pie=float(t["pie"]), dr=float(t["dr"]))
        for t in doc["mode"]
    )


def reader_mode(mode_id: int) -> RfMode:
    """The mode numbered ``mode_id``, or a one-line error listing the known ones."""
    for mode in reader_modes():
        if mode.mode_id == mode_id:
            return mode
    known = ", ".join(f"{m.mode_id} ({m.name})" for m in reader_modes())
    raise PoloError(f"unknown reader RF mode {mode_id}: use one of {known}")
